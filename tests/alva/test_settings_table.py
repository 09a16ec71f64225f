"""README.md's configuration table and `alva.settings.Settings` describe the same settings.

Every field of `Settings` is one row `| `ALVA_<FIELD>` | default | meaning |` of the table under
README's "## Configuration", and every row is a field, with the same default. To add a setting: add
the field (with its description) to alva/settings.py, then its row to the README table; this test
names each row that is missing, extra or has another default.

Defaults are compared as values: `unset` is None, `true`/`false` are booleans, numbers compare by
value (`60` matches 60.0); anything else must equal the field's default as a string.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from pydantic import SecretStr

from alva.settings import Settings

README = Path(__file__).resolve().parents[2] / "README.md"
ROW = re.compile(r"^\|\s*`(ALVA_[A-Z0-9_]+)`\s*\|\s*([^|]*?)\s*\|")


def readme_rows() -> dict[str, str]:
    """The settings table of README's "## Configuration": env name -> default cell (backticks stripped)."""
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Configuration\n", 1)
    assert len(section) == 2, "README.md has no '## Configuration' section"
    body = section[1].split("\n## ", 1)[0]
    rows: dict[str, str] = {}
    for line in body.splitlines():
        m = ROW.match(line)
        if m:
            assert m.group(1) not in rows, f"README.md lists {m.group(1)} twice"
            rows[m.group(1)] = m.group(2).strip("` ")
    assert rows, "README.md's '## Configuration' section has no table of ALVA_* settings"
    return rows


def settings_fields() -> dict[str, object]:
    """Every Settings field: env name -> default."""
    prefix = Settings.model_config["env_prefix"]
    out: dict[str, object] = {}
    for name, field in Settings.model_fields.items():
        default = field.default
        if isinstance(default, SecretStr):
            default = default.get_secret_value()
        out[f"{prefix}{name}".upper()] = default
    return out


def parse_default(cell: str) -> object:
    if cell == "unset":
        return None
    if cell in ("true", "false"):
        return cell == "true"
    try:
        return float(cell)
    except ValueError:
        return cell


def same_default(cell: str, default: object) -> bool:
    value = parse_default(cell)
    if value is None or isinstance(value, bool) or isinstance(default, bool):
        return value is default
    if isinstance(value, float):
        return isinstance(default, int | float) and float(default) == value
    return str(default) == value


def test_readme_table_has_exactly_the_settings_fields():
    rows, fields = readme_rows(), settings_fields()
    missing = sorted(set(fields) - set(rows))
    extra = sorted(set(rows) - set(fields))
    assert not missing, f"README.md's settings table lacks rows for {missing}: add one per field of alva/settings.py"
    assert not extra, f"README.md's settings table has rows for {extra}, which are not fields of alva/settings.py"


def test_readme_defaults_match_the_settings_defaults():
    rows, fields = readme_rows(), settings_fields()
    wrong = [
        f"{env}: README says {rows[env]!r}, Settings says {fields[env]!r}"
        for env in sorted(set(rows) & set(fields))
        if not same_default(rows[env], fields[env])
    ]
    assert not wrong, "README.md's settings table has other defaults than alva/settings.py:\n" + "\n".join(wrong)


@pytest.mark.parametrize(
    ("cell", "default", "same"),
    [
        ("unset", None, True),
        ("unset", "", False),
        ("60", 60.0, True),
        ("1.0", 1, True),
        ("604800", 7 * 24 * 3600, True),
        ("600", 60, False),
        ("false", False, True),
        ("false", 0, False),
        ("json", "json", True),
        ("text", "json", False),
    ],
)
def test_default_comparison(cell, default, same):
    # The comparison itself can fail: a different number, None against "", a bool against 0.
    assert same_default(cell, default) is same

"""The Dockerfile and its build context, read without an engine (fast; not marked `docker`).

The compose test (test_compose.py) checks the same in the built image; this one fails at once
when a package of pyproject.toml would be left out of the image."""

from __future__ import annotations

import fnmatch
import re
import tomllib

from support import ROOT


def stages() -> dict[str, str]:
    """The Dockerfile's stages by name: the text from each `FROM ... AS name` to the next FROM."""
    parts = re.split(r"^(?=FROM )", (ROOT / "Dockerfile").read_text(), flags=re.MULTILINE)
    return {re.match(r"FROM \S+ AS (\S+)", part).group(1): part for part in parts if part.startswith("FROM ")}


def dockerignore() -> list[str]:
    return [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]


def ignored(path: str, patterns: list[str]) -> bool:
    """.dockerignore's rule for a path and its parents (no `!` exceptions are used there)."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    return any(
        fnmatch.fnmatchcase(p, pat.removeprefix("**/")) or fnmatch.fnmatchcase(p, pat)
        for pat in patterns
        for p in prefixes
    )


def test_every_package_of_pyproject_goes_into_the_image():
    assert not any(p.startswith("!") for p in dockerignore()), "ignored() does not handle exceptions"
    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = sorted({pattern.rstrip("*") for pattern in include})
    assert packages, include
    for target in ("base", "trainer", "hf"):
        assert re.search(r"^COPY \. \.$", stages()[target], re.MULTILINE), (
            f"target {target} must copy the whole (filtered) tree"
        )
    for package in packages:
        assert (ROOT / package).is_dir(), package
        assert not ignored(package, dockerignore()), f".dockerignore leaves {package}/ out of the image"
    for needed in ("pyproject.toml", "README.md", "prompts/stage2_score.txt"):
        assert (ROOT / needed).exists() and not ignored(needed, dockerignore()), needed


def test_what_must_stay_out_of_the_image_is_ignored():
    for path in (
        ".git",
        ".venv",
        ".venv-ci",
        ".env",
        "runs",
        "bench/results",
        ".alva",
        "service/__pycache__",
        "alva.egg-info",
        ".pytest_cache",
    ):
        assert ignored(path, dockerignore()), f"{path} would be copied into the image"


def test_base_image_is_an_argument_and_runs_belong_to_alva():
    text = (ROOT / "Dockerfile").read_text()
    assert text.index("ARG BASE_IMAGE=python:3.11-slim") < text.index("FROM ${BASE_IMAGE} AS system")
    # A new named volume takes the ownership of the image's directory: /runs must be alva's.
    assert re.search(r"mkdir /runs && chown alva:alva /runs", text)

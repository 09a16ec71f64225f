"""One module owns the assessment record: outside alva/records.py no code touches a Redis hash's
fields, runs a Lua script, or names a raw field as bytes.

The check parses the source (so docstrings and comments that describe the record are not
mistaken for code that uses it) and looks for:
- calls of a Redis hash command (`.hget(`, `.hset(`, `.hgetall(`, `.hmget(`, ...),
- calls of `.eval(` / `.evalsha(` / `.register_script(` / `.fcall(` with arguments (Lua state
  changes; torch's argument-less `module.eval()` is not one), and string constants that hold Lua
  (`redis.call(`),
- bytes constants spelling a record field (`record[b"meta"]`: how a raw hash is read).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OWNER = "alva/records.py"
SCANNED = ("alva", "service", "worker", "trainer", "evaluation", "prompts", "bench")
# Redis data that is not the record, each with its own owner module (their keys are their own).
OTHER_HASH_OWNERS = {
    "worker/cache.py": "the VLM answer cache",
    "alva/shared_metrics.py": "the metric sums the workers share",
}
OTHER_SCRIPT_OWNERS = {
    "worker/limits.py": "the VLM concurrency and rate limits (sorted sets of leases)",
}
HASH_COMMANDS = {
    "hget",
    "hset",
    "hgetall",
    "hmget",
    "hmset",
    "hdel",
    "hincrby",
    "hincrbyfloat",
    "hsetnx",
    "hexists",
    "hkeys",
    "hvals",
    "hlen",
    "hscan",
    "hscan_iter",
    "hstrlen",
    "hrandfield",
}
SCRIPT_COMMANDS = {"eval", "evalsha", "eval_ro", "evalsha_ro", "register_script", "fcall", "fcall_ro"}
# The raw fields of the assessment, segment and comparison hashes.
RECORD_FIELDS = {
    "meta",
    "status",
    "result",
    "provider",
    "model",
    "prompt_version",
    "expired",
    "summary",
    "latency_s",
    "error",
    "image_format",
    "cached",
    "started_at",
    "finished_at",
}


def violations(source: str, path: str) -> list[str]:
    """Every use of the record's raw form in `source` (a module at `path`, relative to the root)."""
    tree = ast.parse(source, filename=path)
    # A string standing alone as a statement is a docstring (or a comment in disguise), not code.
    prose = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    found = []
    for node in ast.walk(tree):
        if id(node) in prose:
            continue
        where = f"{path}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            name = node.func.attr
            if name in HASH_COMMANDS and path not in OTHER_HASH_OWNERS:
                found.append(f"{where}: .{name}( on a Redis hash")
            if name in SCRIPT_COMMANDS and (node.args or node.keywords) and path not in OTHER_SCRIPT_OWNERS:
                found.append(f"{where}: .{name}( runs a Lua script")
        elif isinstance(node, ast.Constant):
            if isinstance(node.value, bytes) and node.value.decode(errors="replace") in RECORD_FIELDS:
                found.append(f"{where}: raw field {node.value!r}")
            if isinstance(node.value, str) and "redis.call(" in node.value and path not in OTHER_SCRIPT_OWNERS:
                found.append(f"{where}: a Lua script")
    return found


def sources() -> list[Path]:
    return sorted(p for top in SCANNED for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts)


def test_only_the_owner_module_touches_the_record():
    scanned = [p.relative_to(ROOT).as_posix() for p in sources()]
    assert OWNER in scanned and "service/routes/compare.py" in scanned and "worker/jobs.py" in scanned
    found = [v for path in scanned if path != OWNER for v in violations((ROOT / path).read_text(), path)]
    assert found == [], "route these through alva/records.py:\n" + "\n".join(found)


def test_the_owner_module_is_where_the_fields_are_written():
    owner = (ROOT / OWNER).read_text()
    literals = {n.value for n in ast.walk(ast.parse(owner)) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    in_lua = " ".join(v for v in literals if "redis.call(" in v)
    missing = {f for f in RECORD_FIELDS if f not in literals and f"'{f}'" not in in_lua}
    assert not missing, f"fields listed here but not used in {OWNER}: {missing}"
    assert violations(owner, OWNER), "the owner module itself must show up as touching the record"


def test_the_check_sees_code_and_not_docstrings():
    described = '''
"""The record: `redis.hget(key, "meta")`, b"status", and redis.call('HSET', k, 'status', 'x')."""
def f(model):
    """hgetall(key) returns the raw hash."""
    # redis.hset(key, "status", "done")
    model.eval()
    return {"status": "done", "meta": 1}
'''
    assert violations(described, "service/x.py") == []
    used = """
def f(redis, keys, aid, record):
    redis.hget(keys.assessment(aid), "meta")
    redis.eval(SCRIPT, 1, keys.assessment(aid))
    return record[b"status"]
LUA = "return redis.call('HGET', KEYS[1], 'status')"
"""
    found = violations(used, "service/x.py")
    assert len(found) == 4 and any(".hget(" in v for v in found) and any("b'status'" in v for v in found), found
    assert violations("r.hset(key, 'answer', 'x')", "worker/cache.py") == []  # another hash, with its own owner

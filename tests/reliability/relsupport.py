"""Helpers of the reliability tests: stacks on a Redis of their own choosing, submitting, and
counting every assessment a stack's key prefix holds.

Imported as `from relsupport import ...` (pytest puts this folder on sys.path; the name is
unique so that it collides with no other folder's helpers).
"""

from __future__ import annotations

import json
import time

import httpx
from redis import Redis
from support import action_names, make_frames, npz_bytes

from alva.store import FINAL_STATUSES
from alva.testing import ALVA, Stack, auth, base_env, start_api, wait_ready  # noqa: F401 (re-exported)
from alva.testing import start_stack as start_any_stack


def start_stack(
    redis_url: str,
    fake,
    workers: int = 1,
    env: dict | None = None,
    log=None,
    separate_workers: bool = False,
    ready_timeout_s: float = 60,
) -> Stack:
    """`alva serve` and `alva worker -n N` (or N single `alva worker` processes when
    `separate_workers`, so one can be killed alone) with the tests' environment; the caller
    stops `stack.supervisor`."""
    return start_any_stack(
        base_env(redis_url, fake) | (env or {}),
        workers=workers,
        log=log,
        separate_workers=separate_workers,
        ready_timeout_s=ready_timeout_s,
    )


def trajectory(num_frames: int = 12, instruction: str = "pick up the ball", seed: int = 0) -> bytes:
    return npz_bytes(make_frames(num_frames, seed=seed), action_names(num_frames - 1), instruction)


def submit(client: httpx.Client, npz: bytes, options: dict | None = None) -> str:
    """POST a trajectory; the answer cache is bypassed unless `options` say otherwise, so that
    every assessment really calls the (faulty) VLM."""
    data = {"options": json.dumps({"cache": False} | (options or {}))}
    r = client.post("/assess", files={"trajectory": ("t.npz", npz)}, data=data)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def wait_final(client: httpx.Client, aid: str, timeout_s: float) -> dict:
    """The assessment once final; fails the test if it is not final within timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            result = client.get(f"/assess/{aid}", params={"wait": max(0.0, min(left, 10))}).json()
        except httpx.TransportError:
            result = {"status": "unreachable"}
        if result.get("status") in FINAL_STATUSES:
            return result
        if left <= 0:
            raise AssertionError(f"assessment {aid} still {result.get('status')} after {timeout_s} s: {result}")
        time.sleep(0.05)


def statuses_in_redis(redis_url: str, prefix: str) -> dict[str, str]:
    """id -> status of every assessment record under `prefix`, read from Redis itself."""
    r = Redis.from_url(redis_url)
    out = {}
    for key in r.scan_iter(match=f"{prefix}:a:*", count=1000):
        parts = key.decode().split(":")
        if len(parts) == 3:  # {p}:a:{id}, not its frames, segments or images
            out[parts[2]] = (r.hget(key, "status") or b"?").decode()
    return out


def final_stats(redis_url: str, prefix: str) -> dict[str, int]:
    raw = Redis.from_url(redis_url).hgetall(f"{prefix}:stats:final")
    return {k.decode(): int(v) for k, v in raw.items()}

"""Fixtures of the evaluation tests (only fixtures: shared helpers are in eval_helpers.py)."""

from __future__ import annotations

import sys

import httpx
import pytest

from alva.processes import Supervisor
from alva.redis_server import free_port
from support import Stack, base_env, wait_until


@pytest.fixture(scope="module")
def eval_stack(redis_url, fake_vlm_server) -> Stack:
    """One API + two workers on the fake VLM for a whole test module (starting one costs seconds)."""
    env = base_env(redis_url, fake_vlm_server)
    port = free_port()
    supervisor = Supervisor(grace_s=10)
    me = [sys.executable, "-m", "alva"]
    supervisor.start("api", me + ["serve", "--port", str(port), "--log-level", "warning"], env)
    supervisor.start("workers", me + ["worker", "-n", "2"], env)
    stack = Stack(f"http://127.0.0.1:{port}", env["ALVA_KEY_PREFIX"], env, supervisor)

    def ready():
        for name, process in supervisor.children:
            if process.poll() is not None:
                raise AssertionError(f"{name} exited with {process.returncode} while starting")
        try:
            r = httpx.get(stack.url + "/readyz", timeout=1)
            return r.status_code == 200 and r.json()["workers"] >= 2
        except httpx.HTTPError:
            return False

    try:
        wait_until(ready, 60, 0.1, "the evaluation stack to be ready")
        yield stack
    finally:
        supervisor.stop()

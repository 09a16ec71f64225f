"""`options.progress` under a worker SIGKILLed in the middle of Stage 2, while it scores a prefix:
the re-run (same job id) takes its own claim back at once instead of waiting for the lease, a
prefix already stored is not asked again, and the result is the fault-free one."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
from redis import Redis
from relsupport import start_stack, submit, trajectory, wait_final
from support import wait_until
from test_worker_kill import FAST_RECOVERY, RECOVERY_BOUND_S, pid_running

from alva import records
from alva.settings import Settings
from alva.store import Keys
from alva.testing.fakevlm import summaries_in
from worker.stage2_options import lease_s


@pytest.fixture
def stack(redis_url, fake_vlm):
    s = start_stack(redis_url, fake_vlm, workers=2, env=FAST_RECOVERY, separate_workers=True)
    yield s
    s.supervisor.stop()


def test_stage2_killed_while_scoring_a_prefix(stack, fake_vlm):
    gate = threading.Event()

    def held_prefix_two(body):  # prefix 1..2 waits for the gate (at most 30 s); the rest answer at once
        found = len(summaries_in(body))
        if found == 2:
            gate.wait(30)
        return str(found)

    fake_vlm.stage2_reply = held_prefix_two
    redis, keys = Redis.from_url(stack.env["ALVA_REDIS_URL"]), Keys(stack.prefix)
    with stack.client() as client:
        aid = submit(client, trajectory(28), {"progress": True})  # 3 segments
        victim = pid_running(stack, f"{aid}-s2")
        wait_until(lambda: 1 in records.read_prefix_scores(redis, keys, aid), 30, what="prefix 1 stored")
        wait_until(
            lambda: any(len(summaries_in(c.body)) == 2 for c in fake_vlm.calls), 30, what="the prefix-2 call in flight"
        )
        os.kill(victim, signal.SIGKILL)
        killed_at = time.monotonic()
        fake_vlm.stage2_reply = lambda body: str(len(summaries_in(body)))
        gate.set()
        result = wait_final(client, aid, timeout_s=60)
        recovered_in = time.monotonic() - killed_at
    redis.close()
    assert result["status"] == "done" and result["score"] == 3 and result["progress"] == [1, 2, 3]
    asked = sorted(len(summaries_in(c.body)) for c in fake_vlm.stage_calls(2))
    # prefix 1 once (stored before the kill); prefix 2 by the killed run and the re-run; the full
    # score by the re-run, and by the killed run if it got there first
    assert asked.count(1) == 1 and asked.count(2) == 2 and asked.count(3) in (1, 2)
    # 5 s x 3 attempts + 30 (base_env's VLM settings): a re-run that waited for its own claim would take that long
    lease = lease_s(Settings(vlm_timeout_s=5, vlm_max_attempts=3))
    assert recovered_in < min(RECOVERY_BOUND_S, lease), f"{recovered_in:.1f} s to recover (lease {lease} s)"

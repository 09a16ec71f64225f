"""A worker SIGKILLed in the middle of a Stage-1 or a Stage-2 job: the job runs again on the
other worker within the configured bound, and the result is the one a run without the fault
gives (same summaries, same composites, same Stage-2 prompt, same score).

tests/worker/test_worker_shutdown.py covers warm and cold stops and a killed Stage-1 worker's recovery
time; this adds Stage 2 and the comparison with a fault-free run.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
from redis import Redis
from relsupport import start_stack, submit, trajectory, wait_final
from rq.job import Job
from rq.serializers import JSONSerializer
from support import wait_until

from alva.testing.fakevlm import default_summary

HEARTBEAT_S, MAINTENANCE_S = 1, 2
FAST_RECOVERY = {"ALVA_JOB_HEARTBEAT_S": str(HEARTBEAT_S), "ALVA_MAINTENANCE_INTERVAL_S": str(MAINTENANCE_S)}
# Noticed within 3 heartbeats + one maintenance interval; slack for the loaded 2-core machine.
RECOVERY_BOUND_S = 3 * HEARTBEAT_S + MAINTENANCE_S + 8


@pytest.fixture
def stack(redis_url, fake_vlm):
    s = start_stack(redis_url, fake_vlm, workers=2, env=FAST_RECOVERY, separate_workers=True)
    yield s
    s.supervisor.stop()


def gated(reply):
    """A reply that waits for the gate (at most 30 s) before answering: holds a call in flight."""
    gate = threading.Event()

    def held(body):
        gate.wait(30)
        return reply(body) if callable(reply) else reply

    return gate, held


def pid_running(stack, job_id: str) -> int:
    """The pid of the worker process running job `job_id` (worker names end in -{pid}-{hex})."""
    redis = Redis.from_url(stack.env["ALVA_REDIS_URL"])

    def holder():
        job = Job.fetch(job_id, connection=redis, serializer=JSONSerializer)
        return job.worker_name if job.get_status() == "started" else None

    name = wait_until(holder, 30, 0.05, f"job {job_id} to start")
    return int(name.split("-")[-2])


def comparable(client, result: dict) -> dict:
    """What must not depend on the fault: everything but ids, times and latencies."""
    images = [client.get(f"/assess/{result['id']}/segments/{s['index']}/image").content for s in result["segments"]]
    return {
        "status": result["status"],
        "score": result["score"],
        "error": result["error"],
        "stage2": result["stage2"]["response"],
        "segments": [(s["frame_start"], s["frame_end"], s["status"], s["summary"]) for s in result["segments"]],
        "images": images,
        "model": result["model"],
        "prompt_version": result["prompt_version"],
    }


def stage2_prompt_of(fake, instruction: str) -> list[str]:
    return [c.prompt for c in fake.stage_calls(2) if instruction in c.prompt]


def killed_run(stack, fake, stage: int, instruction: str) -> tuple[dict, float, list]:
    """Submit, hold the chosen stage's VLM call, SIGKILL the worker running it, let go."""
    gate, held = gated(default_summary if stage == 1 else "3")
    if stage == 1:
        fake.stage1_reply = held
    else:
        fake.stage2_reply = held
    with stack.client() as client:
        aid = submit(client, trajectory(19, instruction=instruction))  # 2 segments
        job_id = f"{aid}-s1-0" if stage == 1 else f"{aid}-s2"
        victim = pid_running(stack, job_id)
        wait_until(
            lambda: any(instruction in c.prompt and c.stage == stage for c in fake.calls), 30, what="the VLM call"
        )
        os.kill(victim, signal.SIGKILL)
        killed_at = time.monotonic()
        fake.stage1_reply, fake.stage2_reply = default_summary, "3"
        gate.set()  # the dead worker's call ends; the re-run answers at once
        result = wait_final(client, aid, timeout_s=60)
        recovered_in = time.monotonic() - killed_at
        return comparable(client, result), recovered_in, [p for _, p in stack.supervisor.children if p.pid == victim]


@pytest.mark.parametrize("stage", [1, 2])
def test_worker_killed_mid_job_result_is_the_same(stack, fake_vlm, stage):
    instruction = f"put the ball next to the box (stage {stage} kill)"
    with stack.client() as client:
        baseline = comparable(client, wait_final(client, submit(client, trajectory(19, instruction=instruction)), 30))
    baseline_prompts = stage2_prompt_of(fake_vlm, instruction)
    fake_vlm.reset()

    after_kill, recovered_in, (victim,) = killed_run(stack, fake_vlm, stage, instruction)

    assert victim.wait(5) == -signal.SIGKILL
    assert after_kill == baseline
    assert after_kill["status"] == "done" and after_kill["score"] == 3
    assert recovered_in < RECOVERY_BOUND_S, f"{recovered_in:.1f} s to recover, bound {RECOVERY_BOUND_S} s"
    calls = [c for c in fake_vlm.calls if instruction in c.prompt]
    if stage == 1:
        # Segment 0 asked twice (the killed call, the re-run), segment 1 once; one Stage 2.
        assert len([c for c in calls if c.stage == 1]) == 3
        assert stage2_prompt_of(fake_vlm, instruction) == baseline_prompts
    else:
        assert len([c for c in calls if c.stage == 1]) == 2
        assert stage2_prompt_of(fake_vlm, instruction) == baseline_prompts * 2  # the killed call and the re-run
    redis = Redis.from_url(stack.env["ALVA_REDIS_URL"])
    assert redis.hget(f"{stack.prefix}:stats:final", "done") == b"2"  # counted once per assessment

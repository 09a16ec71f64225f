"""Stopping workers loses nothing: a warm stop finishes the job, a cold stop hands it back, a
killed worker's job is found abandoned and runs again elsewhere, within the configured bound."""

import os
import signal
import subprocess
import sys
import time

from support import action_names, make_frames, npz_bytes, wait_until

from alva.processes import Supervisor

FAST_RECOVERY = {"ALVA_JOB_HEARTBEAT_S": "1", "ALVA_MAINTENANCE_INTERVAL_S": "2"}


def start_worker(stack, supervisor: Supervisor) -> subprocess.Popen:
    return supervisor.start("extra worker", [sys.executable, "-m", "alva", "worker", "-n", "1"], stack.env)


def submit_one_segment(client, instruction: str = "pick up the ball") -> str:
    r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(4), action_names(3), instruction))})
    assert r.status_code == 202
    return r.json()["id"]


def segment_status(client, aid) -> str:
    return client.get(f"/assess/{aid}").json()["segments"][0]["status"]


def test_warm_stop_finishes_the_running_job(alva_stack, fake_vlm):
    stack = alva_stack(workers=0)
    supervisor = Supervisor(grace_s=20)
    fake_vlm.stage1_latency_s = 2.0
    try:
        worker = start_worker(stack, supervisor)
        with stack.client() as client:
            aid = submit_one_segment(client)
            wait_until(lambda: segment_status(client, aid) == "running", 30, what="the segment to start")
            began = time.monotonic()
            worker.send_signal(signal.SIGTERM)
            worker.wait(timeout=15)
            assert time.monotonic() - began < 4  # the 2 s call, then out
            assert segment_status(client, aid) == "done"  # finished, not dropped
            start_worker(stack, supervisor)  # Stage 2 waits in the queue for the next worker
            assert client.get(f"/assess/{aid}", params={"wait": 30}).json()["status"] == "done"
    finally:
        supervisor.stop()


def test_cold_stop_hands_the_job_back(alva_stack, fake_vlm):
    stack = alva_stack(workers=0)
    supervisor = Supervisor(grace_s=20)
    fake_vlm.stage1_latency_s = 3.0
    try:
        worker = start_worker(stack, supervisor)
        with stack.client() as client:
            aid = submit_one_segment(client, instruction="hand this one back")
            wait_until(lambda: segment_status(client, aid) == "running", 30, what="the segment to start")
            worker.send_signal(signal.SIGTERM)
            time.sleep(1.2)  # RQ ignores a second signal within a second of the first
            worker.send_signal(signal.SIGTERM)
            worker.wait(timeout=10)
            assert segment_status(client, aid) == "queued"  # handed back, not failed
            fake_vlm.stage1_latency_s = 0.0
            start_worker(stack, supervisor)
            result = client.get(f"/assess/{aid}", params={"wait": 30}).json()
        assert result["status"] == "done" and result["score"] == 3
        ours = [c for c in fake_vlm.calls if c.stage == 1 and "hand this one back" in c.prompt]
        assert len(ours) == 2, ours  # the interrupted call, and the one that finished
    finally:
        supervisor.stop()


def test_killed_worker_job_runs_again_within_the_bound(alva_stack, fake_vlm):
    stack = alva_stack(workers=1, env=FAST_RECOVERY)
    supervisor = Supervisor(grace_s=20)
    fake_vlm.stage1_latency_s = 30.0
    try:
        with stack.client() as client:
            aid = submit_one_segment(client)
            wait_until(lambda: fake_vlm.calls, 30, what="the first VLM call")
            victim = supervisor.start(
                "victim", [sys.executable, "-m", "alva", "worker", "-n", "1"], stack.env | FAST_RECOVERY
            )
            # The stack's own worker holds the job; kill its whole process group hard.
            stack_workers = [p for name, p in stack.supervisor.children if name == "workers"][0]
            os.killpg(stack_workers.pid, signal.SIGKILL)
            killed_at = time.monotonic()
            fake_vlm.stage1_latency_s = 0.0
            result = client.get(f"/assess/{aid}", params={"wait": 60}).json()
            recovered_in = time.monotonic() - killed_at
        assert result["status"] == "done" and result["score"] == 3
        # Bound: heartbeat TTL (3 x 1 s) + maintenance interval (2 s) + the victim's start, with slack.
        assert recovered_in < 15, recovered_in
        assert victim.poll() is None
    finally:
        supervisor.stop()


def test_thread_workers_run_concurrently_and_hand_back_on_cold_stop(alva_stack, fake_vlm):
    stack = alva_stack(workers=0)
    supervisor = Supervisor(grace_s=20)
    fake_vlm.stage1_latency_s = 1.5
    try:
        worker = supervisor.start(
            "threads", [sys.executable, "-m", "alva", "worker", "-n", "1", "--threads", "3"], stack.env
        )
        with stack.client() as client:
            wait_until(lambda: client.get("/readyz").json()["workers"] == 3, 30, what="three worker threads")
            r = client.post(
                "/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(28), action_names(27), "threaded"))}
            )
            aid = r.json()["id"]
            wait_until(lambda: [c.stage for c in fake_vlm.calls].count(1) == 3, 30, what="three calls in flight")
            starts = [c.started for c in fake_vlm.calls]
            assert max(starts) - min(starts) < 1.0  # all three in flight together
            worker.send_signal(signal.SIGTERM)
            time.sleep(0.3)
            worker.send_signal(signal.SIGTERM)  # cold: the three running jobs go back to the queue
            worker.wait(timeout=10)
            assert {s["status"] for s in client.get(f"/assess/{aid}").json()["segments"]} == {"running"}
            fake_vlm.stage1_latency_s = 0.0
            start_worker(stack, supervisor)
            result = client.get(f"/assess/{aid}", params={"wait": 30}).json()
            assert client.get("/readyz").json()["workers"] == 1  # the stopped threads deregistered
        assert result["status"] == "done" and [s["status"] for s in result["segments"]] == ["done"] * 3
    finally:
        supervisor.stop()

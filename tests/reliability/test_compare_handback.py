"""A comparison interrupted by a cold stop of its worker is handed back and runs again, as an
assessment's jobs are (worker/classes.py): it ends `done`, not `failed`."""

import signal
import sys
import time

from support import action_names, make_frames, npz_bytes, wait_until

from alva.processes import Supervisor


def test_cold_stop_during_a_comparison_hands_it_back(alva_stack, fake_vlm):
    stack = alva_stack(workers=0)
    supervisor = Supervisor(grace_s=20)

    def start_worker():
        return supervisor.start("extra worker", [sys.executable, "-m", "alva", "worker", "-n", "1"], stack.env)

    try:
        worker = start_worker()
        with stack.client() as client:
            ids = []
            for _ in range(2):
                files = {"trajectory": ("t.npz", npz_bytes(make_frames(4), action_names(3), "compare these two"))}
                r = client.post("/assess", files=files)
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
            for aid in ids:
                assert client.get(f"/assess/{aid}", params={"wait": 30}).json()["status"] == "done"

            fake_vlm.stage2_reply = "A"
            fake_vlm.stage2_latency_s = 3.0
            r = client.post("/compare", json={"a": ids[0], "b": ids[1]})
            assert r.status_code == 202, r.text
            cid = r.json()["id"]
            wait_until(
                lambda: client.get(f"/compare/{cid}").json()["status"] == "running", 30, what="the comparison to start"
            )
            worker.send_signal(signal.SIGTERM)
            time.sleep(1.2)  # RQ ignores a second signal within a second of the first
            worker.send_signal(signal.SIGTERM)  # cold: the running comparison goes back to the queue
            worker.wait(timeout=10)
            assert client.get(f"/compare/{cid}").json()["status"] == "queued"  # handed back, not failed

            fake_vlm.stage2_latency_s = 0.0
            start_worker()
            result = client.get(f"/compare/{cid}", params={"wait": 30}).json()
        assert result["status"] == "done" and result["preferred"] == "a" and result["error"] is None, result
        ours = [c for c in fake_vlm.calls if c.stage == 2 and "Agent A" in c.prompt]
        assert len(ours) == 2, ours  # the interrupted call, and the one that finished
    finally:
        supervisor.stop()

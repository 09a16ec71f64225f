"""The API process SIGKILLed and started again under load: clients see transport errors only
for the requests in flight or sent while it was down (never a 5xx), and every assessment it
accepted, including any whose 202 was lost in flight, reaches a final status."""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
from relsupport import final_stats, start_api, start_stack, statuses_in_redis, trajectory, wait_final
from support import wait_until

from alva.store import FINAL_STATUSES

CLIENTS, MAX_POSTS_PER_CLIENT = 8, 200


def test_api_killed_and_restarted_under_load(redis_url, fake_vlm):
    stack = start_stack(redis_url, fake_vlm, workers=2)
    port = int(stack.url.rsplit(":", 1)[1])
    npz = trajectory(3)
    outcomes: list[tuple[float, str, str | None]] = []  # (time, outcome, id)
    lock, stop = threading.Lock(), threading.Event()

    def client_loop():
        with httpx.Client(base_url=stack.url, timeout=10) as client:
            for _ in range(MAX_POSTS_PER_CLIENT):
                if stop.is_set():
                    return
                try:
                    r = client.post("/assess", files={"trajectory": ("t.npz", npz)})
                    outcome = (
                        time.monotonic(),
                        str(r.status_code),
                        r.json().get("id") if r.status_code == 202 else None,
                    )
                except httpx.TransportError as exc:
                    outcome = (time.monotonic(), type(exc).__name__, None)
                    time.sleep(0.05)
                with lock:
                    outcomes.append(outcome)

    threads = [threading.Thread(target=client_loop) for _ in range(CLIENTS)]
    try:
        for t in threads:
            t.start()
        wait_until(lambda: len(outcomes) >= 20, 30, what="load")
        (api,) = [p for name, p in stack.supervisor.children if name == "api"]
        os.kill(api.pid, signal.SIGKILL)
        killed_at = time.monotonic()
        api.wait(5)
        time.sleep(1.0)  # down for a second: connections refused
        start_api(stack.supervisor, stack.env, port)
        wait_until(lambda: _healthy(stack.url), 30, 0.05, "the restarted API")
        back_at = time.monotonic()
        wait_until(
            lambda: sum(1 for t, o, _ in outcomes if t > back_at and o == "202") >= 20,
            30,
            what="load after the restart",
        )
    finally:
        stop.set()
        for t in threads:
            t.join(30)

    try:
        errors = [(t, o) for t, o, _ in outcomes if o != "202"]
        accepted = [aid for _, o, aid in outcomes if o == "202"]
        assert errors, "the kill produced no client error: it did not land under load"
        # Only transport errors (connection refused or cut), never an HTTP error status.
        assert {o for _, o in errors} <= {
            "ConnectError",
            "ReadError",
            "RemoteProtocolError",
            "WriteError",
            "ReadTimeout",
        }, errors
        # ... and only while the API was down: from the kill (less a request's time) to its return.
        assert all(killed_at - 2 <= t <= back_at + 2 for t, _ in errors), (killed_at, back_at, errors)

        with stack.client() as client:
            results = {aid: wait_final(client, aid, timeout_s=120) for aid in accepted}
        assert {r["status"] for r in results.values()} == {"done"}
        # Every record the API wrote, acknowledged or not (a 202 lost in flight), ends final.
        records = wait_until(lambda: _all_final(redis_url, stack.prefix), 60, 0.2, "every record to be final")
        assert set(accepted) <= set(records)
        orphans = set(records) - set(accepted)
        in_flight_errors = sum(1 for _, o in errors if o != "ConnectError")
        assert len(orphans) <= in_flight_errors
        assert sum(final_stats(redis_url, stack.prefix).values()) == len(records)
        print(
            f"{len(accepted)} accepted, {len(errors)} client errors ({in_flight_errors} in flight), "
            f"{len(orphans)} accepted with the 202 lost; all {len(records)} final"
        )
    finally:
        stack.supervisor.stop()


def _healthy(url: str) -> bool:
    try:
        return httpx.get(url + "/healthz", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


def _all_final(redis_url: str, prefix: str):
    records = statuses_in_redis(redis_url, prefix)
    return records if all(s in FINAL_STATUSES for s in records.values()) else None

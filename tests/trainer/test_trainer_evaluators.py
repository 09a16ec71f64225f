"""The evaluators: the oracle, and the alva client against a scripted HTTP service."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest

from trainer.buffer import Episode
from trainer.evaluators import AlvaEvaluator, EvaluatorError, OracleEvaluator


def episode(uid=0, T=3, success=True):
    return Episode(
        uid=uid,
        mission="pick up the key, then open the door",
        feats=np.zeros((T + 1, 7, 7, 3), np.uint8),
        direction=np.zeros(T + 1, np.int8),
        actions=np.zeros(T, np.int64),
        action_names=["MoveAhead"] * T,
        frames=[np.full((8, 8, 3), t, np.uint8) for t in range(T + 1)],
        success=success,
    )


def wait_results(ev, n, timeout=10.0):
    out, deadline = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        out += ev.poll()
        time.sleep(0.01)
    return out


class FakeService:
    """A scripted ALVA API: POST replies from `post_script` (then 202), GET from `states`."""

    def __init__(self, post_script=(), final=("done", 2)):
        self.post_script = list(post_script)
        self.final = final
        self.posted: list[dict] = []
        self.gets = 0
        self.headers: list[dict] = []
        self.lock = threading.Lock()

    def __call__(self, request: httpx.Request) -> httpx.Response:
        with self.lock:
            self.headers.append(dict(request.headers))
            if request.method == "POST":
                if self.post_script:
                    step = self.post_script.pop(0)
                    if isinstance(step, Exception):
                        raise step
                    return httpx.Response(step, json={"detail": "scripted"})
                body = request.read()
                self.posted.append({"size": len(body), "body": body})
                rid = f"id{len(self.posted)}"
                return httpx.Response(202, json={"id": rid, "status": "queued"}, headers={"Location": f"/assess/{rid}"})
            self.gets += 1
            rid = request.url.path.rsplit("/", 1)[-1]
            if self.gets % 2:  # every other GET is still running
                return httpx.Response(200, json={"id": rid, "status": "running"})
            status, score = self.final
            body = {"id": rid, "status": status, "stage2": {"response": "maybe" if status == "invalid" else str(score)}}
            if status == "done":
                body["score"] = score
            return httpx.Response(200, json=body)


def alva(service, **kw):
    kw.setdefault("backoff_s", 0.01)
    kw.setdefault("backoff_max_s", 0.05)
    kw.setdefault("poll_wait_s", 0.0)
    kw.setdefault("poll_interval_s", 0.01)
    return AlvaEvaluator("http://alva.test", transport=httpx.MockTransport(service), **kw)


def test_oracle_scores_ground_truth():
    ev = OracleEvaluator()
    ev.submit(episode(0, success=True))
    ev.submit(episode(1, success=False))
    res = ev.poll()
    assert [(r.reward, r.status) for r in res] == [(3.0, "done"), (0.0, "done")]
    assert not ev.needs_frames and ev.poll() == []


def test_alva_posts_one_npz_with_the_bearer_key_and_returns_the_score():
    svc = FakeService(final=("done", 2))
    ev = alva(svc, api_key="sekret", options={"segment_length": 5})
    ep = episode(7)
    ev.submit(ep)
    res = wait_results(ev, 1)
    ev.close()
    assert ep.frames is None  # released once encoded: only the npz lived on until it was accepted
    assert [(r.reward, r.status, r.episode.uid) for r in res] == [(2.0, "done", 7)]
    body = svc.posted[0]["body"]
    assert b'name="trajectory"' in body and b'name="options"' in body and b"PK" in body  # a zip (.npz)
    assert any(h.get("authorization") == "Bearer sekret" for h in svc.headers)
    opts = json.loads(body.split(b'name="options"\r\n\r\n')[1].split(b"\r\n--")[0])
    assert opts["segment_length"] == 5 and opts["metadata"]["uid"] == 7


def test_npz_follows_the_contract():
    import io

    data = np.load(io.BytesIO(episode(T=4).to_npz()))
    assert data["frames"].shape == (5, 8, 8, 3) and data["frames"].dtype == np.uint8
    assert data["actions"].tolist() == ["MoveAhead"] * 4
    assert str(data["instruction"]) == "pick up the key, then open the door"


def test_unavailable_service_delays_but_loses_nothing():
    svc = FakeService(post_script=[503, httpx.ConnectError("refused"), 502, 429], final=("done", 3))
    ev = alva(svc)
    for i in range(3):
        ev.submit(episode(i))
    res = wait_results(ev, 3)
    ev.close()
    assert sorted(r.episode.uid for r in res) == [0, 1, 2]
    assert all(r.status == "done" and r.reward == 3.0 for r in res)
    assert len(svc.posted) == 3


def test_get_errors_keep_the_id_pending():
    svc = FakeService(final=("done", 1))
    calls = {"n": 0}

    def flaky(request):
        if request.method == "GET":
            calls["n"] += 1
            if calls["n"] <= 3:
                raise httpx.ReadTimeout("slow")
        return svc(request)

    ev = AlvaEvaluator(
        "http://alva.test",
        transport=httpx.MockTransport(flaky),
        backoff_s=0.01,
        backoff_max_s=0.02,
        poll_wait_s=0,
        poll_interval_s=0.01,
    )
    ev.submit(episode(0))
    res = wait_results(ev, 1)
    ev.close()
    assert [(r.status, r.reward) for r in res] == [("done", 1.0)]
    assert ev.stats()["poll_errors"] >= 3


def test_invalid_and_failed_carry_no_reward():
    for status in ("invalid", "failed"):
        ev = alva(FakeService(final=(status, None)))
        ev.submit(episode(0))
        res = wait_results(ev, 1)
        ev.close()
        assert [(r.status, r.reward) for r in res] == [(status, None)]
    ev = alva(FakeService(post_script=[422]))
    ev.submit(episode(0))
    res = wait_results(ev, 1)
    ev.close()
    assert [(r.status, r.reward) for r in res] == [("rejected", None)]


def test_wrong_key_stops_the_trainer():
    ev = alva(FakeService(post_script=[401]))
    ev.submit(episode(0))
    with pytest.raises(EvaluatorError, match="API key"):
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            ev.poll()
            time.sleep(0.01)
    ev.close()


def test_bounded_in_flight_and_state_round_trip():
    gate = threading.Event()

    def slow(request):
        if request.method == "POST":
            return httpx.Response(202, json={"id": f"id-{time.monotonic_ns()}", "status": "queued"})
        if not gate.is_set():
            return httpx.Response(200, json={"status": "running"})
        return httpx.Response(200, json={"status": "done", "score": 3})

    ev = AlvaEvaluator(
        "http://alva.test", transport=httpx.MockTransport(slow), max_in_flight=2, poll_wait_s=0, poll_interval_s=0.01
    )
    ev.submit(episode(0))
    assert ev.can_submit()
    ev.submit(episode(1))
    assert not ev.can_submit() and ev.pending() == 2
    time.sleep(0.1)
    state = ev.state()
    ev.close()
    assert len(state["accepted"]) == 2  # accepted ids survive into the checkpoint
    again = AlvaEvaluator("http://alva.test", transport=httpx.MockTransport(slow), poll_wait_s=0, poll_interval_s=0.01)
    again.load_state(state)
    gate.set()
    res = wait_results(again, 2)
    again.close()
    assert sorted(r.episode.uid for r in res) == [0, 1] and all(r.reward == 3.0 for r in res)

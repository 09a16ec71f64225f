"""What keeps the VLM busy: segment-sized stream appends, the bound on segments in flight, the
spread update schedule and staggered episode starts (bench/closed_loop.py measures the effect)."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
from test_trainer_evaluators import episode

from trainer.config import build_config
from trainer.evaluators import AlvaEvaluator
from trainer.loop import Trainer


class StreamingService:
    """A scripted streaming API: records each append's frame and action counts; GET reports
    `done_segments` segments finished (set by the test) of those queued."""

    def __init__(self):
        self.appends: list[tuple[int, int]] = []  # (frames, actions) per POST /steps
        self.done_segments = 0
        self.gets = 0
        self.lock = threading.Lock()

    def sent(self) -> int:
        """Actions appended so far."""
        with self.lock:
            return sum(actions for _, actions in self.appends)

    def __call__(self, request: httpx.Request) -> httpx.Response:
        path = request.url.path
        with self.lock:
            if path == "/assess/stream":
                return httpx.Response(201, json={"id": "s1", "status": "open"})
            if path.endswith("/steps"):
                body = request.read()
                frames = body.count(b'name="frames"')
                actions = json.loads(body.split(b'name="actions"\r\n\r\n')[1].split(b"\r\n--")[0])
                self.appends.append((frames, len(actions)))
                return httpx.Response(200, json={"id": "s1", "status": "open"})
            if path.endswith("/close"):
                return httpx.Response(202, json={"id": "s1", "status": "running"})
            self.gets += 1
            segments = [{"index": k, "status": "done"} for k in range(self.done_segments)]
            return httpx.Response(200, json={"id": "s1", "status": "running", "segments": segments})


def wait_for(condition, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


def streaming_evaluator(service, **kw):
    return AlvaEvaluator(
        "http://alva.test",
        transport=httpx.MockTransport(service),
        stream=True,
        segment_length=10,
        poll_wait_s=0,
        poll_interval_s=0.01,
        progress_poll_s=0.01,
        **kw,
    )


def test_steps_go_one_segment_at_a_time_when_the_next_segment_can_start():
    svc = StreamingService()
    ev = streaming_evaluator(svc)
    frame = np.zeros((8, 8, 3), np.uint8)
    token = ev.stream_start("go to the key", frame)
    try:
        assert wait_for(lambda: ev._streams[token].id is not None)
        for _ in range(25):
            ev.stream_step(token, "MoveAhead", frame)
            time.sleep(0.003)
        # the service queues segment k (frames 9k..9k+9) once frame 9k+10 is there: the first
        # append carries I_0 and 10 actions, the next 9 more; the 6 left wait for the end
        assert wait_for(lambda: len(svc.appends) == 2)
        time.sleep(0.05)
        assert svc.appends == [(11, 10), (9, 9)]
    finally:
        ev.close()


def test_segments_wait_here_while_the_service_holds_the_bound_and_an_ended_episode_never_does():
    svc = StreamingService()
    ev = streaming_evaluator(svc, max_segments_in_flight=2)
    frame = np.zeros((8, 8, 3), np.uint8)
    token = ev.stream_start("go to the key", frame)
    try:
        assert wait_for(lambda: ev._streams[token].id is not None)
        for _ in range(19):  # frames 0..19: segments 0 and 1 queued at the service (the bound)
            ev.stream_step(token, "MoveAhead", frame)
        assert wait_for(lambda: ev.stats()["segments_in_flight"] == 2)
        for _ in range(9):  # segment 2 is ready here and waits: the service holds the bound
            ev.stream_step(token, "MoveAhead", frame)
        time.sleep(0.1)
        assert svc.sent() == 19 and ev.stats()["segments_held"] == 1 and ev.can_submit()
        for _ in range(9):  # as much again waits here: then the collector pauses
            ev.stream_step(token, "MoveAhead", frame)
        assert ev.stats()["segments_held"] == 2 and not ev.can_submit()
        assert wait_for(lambda: svc.gets >= 1)  # the progress thread asks what finished
        svc.done_segments = 1  # one finished: one more segment goes, the collector goes on
        assert wait_for(lambda: svc.sent() == 28)
        assert wait_for(ev.can_submit) and ev.stats()["segments_in_flight"] == 2
        assert ev.stats()["progress_gets"] >= 1

        ended = episode(0, T=40)  # the episode ends: its rest and the close go despite the bound
        ended.stream = token
        ev.submit(ended)
        assert wait_for(lambda: token not in ev._streams)
        assert svc.sent() == 37
    finally:
        ev.close()


def test_an_upload_waits_while_the_service_holds_the_bound():
    gate = threading.Event()
    posts = []

    def service(request):
        if request.method == "POST":
            posts.append(1)
            return httpx.Response(202, json={"id": f"u{len(posts)}", "status": "queued"})
        if gate.is_set():
            return httpx.Response(200, json={"status": "done", "score": 2, "segments": []})
        return httpx.Response(200, json={"status": "running", "segments": []})

    ev = AlvaEvaluator(
        "http://alva.test",
        transport=httpx.MockTransport(service),
        segment_length=10,
        max_segments_in_flight=5,
        poll_wait_s=0,
        poll_interval_s=0.01,
        progress_poll_s=0.01,
    )
    try:
        ev.submit(episode(0, T=40))  # frames 0..40: 5 segments of 10 frames
        assert wait_for(lambda: ev.stats()["segments_in_flight"] == 5)
        ev.submit(episode(1, T=40))
        time.sleep(0.1)
        assert len(posts) == 1 and ev.stats()["segments_held"] == 5 and not ev.can_submit()
        gate.set()
        assert wait_for(lambda: len(posts) == 2)
        results = []
        assert wait_for(lambda: len(results.__iadd__(ev.poll()) or results) == 2)
        assert ev.stats()["segments_in_flight"] == 0 and ev.can_submit()
    finally:
        ev.close()


def small_trainer(tmp_path, *settings):
    cfg = build_config(
        None,
        [
            "num_envs=8",
            "demos_per_task=1",
            "learning_starts=10",
            "iteration_env_steps=64",
            "update_period=8",
            "batch_size=8",
            "progress=false",
            *settings,
        ],
        workspace="KeyUnlock",
    )
    return Trainer(cfg, run_dir=tmp_path / "run")


def test_spread_updates_one_per_vector_step_and_exactly_update_period_per_iteration(tmp_path):
    trainer = small_trainer(tmp_path)
    try:
        trainer.collect_demos()
        trainer._ingest()
        recs = trainer._start_episodes()
        trainer.start_delay = [0] * 8
        counts = []
        for _ in range(16):  # two iterations of 64 env steps
            trainer._collect_step(recs)
            trainer._scheduled_updates()
            counts.append(trainer.updates)
        assert counts == list(range(1, 17))  # one gradient step after each vector step of 8 env steps
        # while collection waits, the next vector step's step is taken ahead: once, not twice
        trainer._wait_for_room()
        trainer._wait_for_room()
        assert (trainer.updates, trainer.prepaid, trainer.updates_prepaid) == (17, 1, 1)
        trainer._collect_step(recs)
        trainer._scheduled_updates()
        assert (trainer.updates, trainer.prepaid) == (17, 0)  # that step owed it and found it paid
        trainer._collect_step(recs)
        trainer._scheduled_updates()
        assert trainer.updates == 18 and trainer.since_update == 8 * 18 - 128
    finally:
        trainer.close()


def test_batched_updates_at_the_iteration_end(tmp_path):
    trainer = small_trainer(tmp_path, "update_schedule=batched")
    try:
        trainer.collect_demos()
        trainer._ingest()
        recs = trainer._start_episodes()
        trainer.start_delay = [0] * 8
        counts = []
        for _ in range(16):
            trainer._collect_step(recs)
            trainer._scheduled_updates()
            counts.append(trainer.updates)
        assert counts == [0] * 7 + [8] * 8 + [16]
    finally:
        trainer.close()


def test_staggered_starts_spread_the_episode_ends(tmp_path):
    trainer = small_trainer(tmp_path, "demos_per_task=0", "stagger_starts=true")  # (the alva evaluator's default)
    try:
        recs = trainer._start_episodes()
        assert trainer.start_delay == [0, 6, 12, 18, 24, 30, 36, 42]  # KeyUnlock's limit is 48 steps
        ends: list[int] = []
        for step in range(48 + 42):
            before = trainer.episodes
            trainer._collect_step(recs)
            ends += [step] * (trainer.episodes - before)
        # env i's first episode ends at the limit, i * 6 vector steps after env 0's unless it succeeded first
        assert len(set(ends)) >= 5
        assert trainer.env_steps == sum(48 + 42 - d for d in [0, 6, 12, 18, 24, 30, 36, 42])
    finally:
        trainer.close()
    unstaggered = small_trainer(tmp_path / "b", "demos_per_task=0")  # the oracle's default: no stagger
    try:
        unstaggered._start_episodes()
        assert unstaggered.start_delay == [0] * 8
    finally:
        unstaggered.close()

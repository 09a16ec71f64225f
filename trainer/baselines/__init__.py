"""The paper's three baseline evaluators (Table 2): `clip`, `r3m`, `roboclip`.

Each scores a finished episode with a pretrained model's similarity between what it saw and the
instruction, and that similarity is the terminal reward as it is (no scaling; docs/trainer.md,
"Baselines"). The models are in `scorers.py`; this module runs them off the trainer's hot path:

    submit(episode)  keeps only the frames the model reads, queues the episode, returns at once
    a background thread  takes every queued episode (up to `max_in_flight`) as one batch, runs
                         the model on the CPU in inference mode, and files the results
    poll()           hands the finished results back

Like the `alva` evaluator, at most `max_in_flight` episodes wait at once (`can_submit()`), so a
model slower than collection bounds the memory the queued frames take. `write_tiny_models`
builds tiny random models offline for the tests and the smoke run.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..buffer import Episode
from ..evaluators import Result
from .scorers import DEFAULT_MODELS, load_scorer
from .tiny import write_tiny_models

__all__ = ["BASELINES", "DEFAULT_MODELS", "BaselineEvaluator", "make_baseline", "write_tiny_models"]

BASELINES = ("clip", "r3m", "roboclip")
log = logging.getLogger("alva.trainer")


@dataclass
class _Job:
    episode: Episode
    frames: list[np.ndarray]  # the frames the model reads, picked at submit
    submitted_at: float


class BaselineEvaluator:
    """A scorer (`scorers.py`) as an evaluator: batched, in a background thread, never waiting on the model."""

    needs_frames = True

    def __init__(self, scorer, max_in_flight: int = 8):
        self.scorer = scorer
        self.name = scorer.name
        self.max_in_flight = max(1, int(max_in_flight))
        self._cond = threading.Condition()
        self._queue: collections.deque[_Job] = collections.deque()
        self._running: list[_Job] = []
        self._results: list[Result] = []
        self._counts: collections.Counter = collections.Counter()
        self._model_s = 0.0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-evaluator", daemon=True)
        self._thread.start()

    # -- the interface ----------------------------------------------------------------------
    def can_submit(self) -> bool:
        with self._cond:
            return len(self._queue) + len(self._running) < self.max_in_flight

    def submit(self, episode: Episode) -> str:
        if episode.frames is None:
            raise ValueError(f"the {self.name} evaluator needs the episode's RGB frames")
        frames = [episode.frames[i] for i in self.scorer.frame_indices(len(episode.frames))]
        episode.frames = None  # only the frames the model reads live on
        with self._cond:
            self._queue.append(_Job(episode, frames, time.monotonic()))
            self._counts["submitted"] += 1
            self._cond.notify()
        return str(episode.uid)

    def poll(self) -> list[Result]:
        with self._cond:
            out, self._results = self._results, []
        return out

    def pending(self) -> int:
        with self._cond:
            return len(self._queue) + len(self._running) + len(self._results)

    def stats(self) -> dict:
        with self._cond:
            return {
                "scored": self._counts["done"],
                "model_failed": self._counts["failed"],
                "batches": self._counts["batches"],
                "model_s": round(self._model_s, 3),
                "tiny_random": self.scorer.tiny_random,
            }

    def state(self) -> dict:
        """Episodes not yet scored (with their picked frames) and results not yet polled."""
        with self._cond:
            return {
                "queue": [(j.episode.compact(), np.stack(j.frames)) for j in [*self._running, *self._queue]],
                "results": [(r.episode.compact(), r.reward, r.status, r.detail) for r in self._results],
            }

    def load_state(self, state: dict) -> None:
        now = time.monotonic()
        with self._cond:
            for c, frames in state.get("queue", []):
                self._queue.append(_Job(Episode.from_compact(c), list(frames), now))
            for c, reward, status, detail in state.get("results", []):
                self._results.append(Result(Episode.from_compact(c), reward, status, detail))
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=60)

    # -- the model thread ---------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                batch = [self._queue.popleft() for _ in range(min(self.max_in_flight, len(self._queue)))]
                self._running = batch
            t0 = time.monotonic()
            try:
                rewards: list = self.scorer.score([j.episode.mission for j in batch], [j.frames for j in batch])
                if len(rewards) != len(batch):  # a scorer bug: fail the batch rather than drop episodes
                    raise ValueError(f"the scorer returned {len(rewards)} rewards for {len(batch)} episodes")
                problem = None
            except Exception as exc:
                log.exception("%s evaluator: the model failed on a batch of %d", self.name, len(batch))
                rewards, problem = [None] * len(batch), f"{type(exc).__name__}: {exc}"
            now = time.monotonic()
            results = []
            for job, r in zip(batch, rewards, strict=True):
                if r is None or not math.isfinite(r):
                    results.append(
                        Result(
                            job.episode, None, "failed", problem or f"non-finite similarity {r}", now - job.submitted_at
                        )
                    )
                else:
                    results.append(Result(job.episode, float(r), "done", None, now - job.submitted_at))
            with self._cond:
                self._results.extend(results)
                self._running = []
                self._model_s += now - t0
                self._counts["batches"] += 1
                for res in results:
                    self._counts[res.status] += 1


def make_baseline(cfg) -> BaselineEvaluator:
    """The baseline a TrainConfig names, its weights from `evaluator_model` (or the default hub name)."""
    return BaselineEvaluator(load_scorer(cfg.evaluator, cfg.evaluator_model), max_in_flight=cfg.max_in_flight)

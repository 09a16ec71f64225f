"""Evaluators: who turns a finished episode into its terminal reward.

The interface is small so further baselines plug in beside these:

    ev.needs_frames          # does it read the RGB frames? (the collector renders them only then)
    ev.needs_ground_truth    # optional, default False: only then do episodes carry the env's success
    ev.can_submit() -> bool  # room for one more episode (a bounded number in flight)
    ev.submit(episode) -> str            # a handle; never blocks on the network
    ev.poll() -> list[Result]            # finished ones: (episode, reward | None, status, detail)
    ev.pending() -> int                  # submitted, not yet returned by poll()
    ev.stats() -> dict                   # counters for the metrics CSV
    ev.state() / ev.load_state(state)    # pending episodes, for checkpoints and resuming
    ev.close()

`status` is `done` (reward set) or `invalid` / `failed` / `rejected` (reward None: the
trainer stores nothing and counts it).

- `oracle`: the env's ground truth, `score_max` (3) when both sub-tasks are done, else 0.
- `alva`: the assessment service (docs/design.md) through `alva.client.Client`: POST /assess with one `.npz`,
  long-poll GET /assess/{id}?wait=S. Background threads do the network (one sender, one watcher
  per accepted assessment); a service that is down
  or slow (connection errors, timeouts, 429, 5xx) only delays rewards: the post is retried with
  the client's back-off (scheduled here, one try per pass, so one slow episode never holds up
  the others) under the same Idempotency-Key, and accepted ids are kept and polled until they
  reach a final status.
- `clip`, `r3m`, `roboclip`: the paper's baselines (trainer/baselines/), a pretrained model's
  similarity between the episode and the instruction, computed in a background thread.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from alva.client import (
    FINAL_STATUSES,
    AuthError,
    BadInput,
    Client,
    Refused,
    Unreachable,
)

from .buffer import Episode
from .rewards import reward_from_result, service_options

log = logging.getLogger("alva.trainer")


def _png(frame) -> bytes:
    """An RGB frame as the PNG bytes a stream append sends (as alva.client encodes an array)."""
    import cv2

    ok, encoded = cv2.imencode(".png", cv2.cvtColor(np.asarray(frame, dtype=np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise BadInput("a frame could not be encoded as PNG: frames are uint8 [H,W,3] RGB arrays")
    return encoded.tobytes()


@dataclass
class Result:
    episode: Episode
    reward: float | None
    status: str  # done | invalid | failed | rejected
    detail: str | None = None
    latency_s: float = 0.0  # from submit to result
    progress: list[int | None] | None = None  # --reward progress: the per-prefix scores (trainer/rewards.py)
    segment_ends: list[int] | None = None  # --reward progress: each segment's last frame


class EvaluatorError(RuntimeError):
    """A configuration error no retry can fix (e.g. a wrong API key): the trainer stops."""


class Evaluator(Protocol):
    name: str
    needs_frames: bool

    def can_submit(self) -> bool: ...
    def submit(self, episode: Episode) -> str: ...
    def poll(self) -> list[Result]: ...
    def pending(self) -> int: ...
    def stats(self) -> dict: ...
    def state(self) -> dict: ...
    def load_state(self, state: dict) -> None: ...
    def close(self) -> None: ...


class OracleEvaluator:
    """Ground-truth completion: `score_max` when the env reports success, else 0."""

    name = "oracle"
    needs_frames = False
    needs_ground_truth = True  # the only evaluator whose episodes keep `success` (trainer/loop.py)

    def __init__(self, score_max: float = 3.0):
        self.score_max = score_max
        self._done: list[Result] = []

    def can_submit(self) -> bool:
        return True

    def submit(self, episode: Episode) -> str:
        if episode.success is None:
            raise ValueError("the oracle evaluator needs an env that reports info['success']")
        self._done.append(Result(episode, self.score_max if episode.success else 0.0, "done"))
        return str(episode.uid)

    def poll(self) -> list[Result]:
        out, self._done = self._done, []
        return out

    def pending(self) -> int:
        return len(self._done)

    def stats(self) -> dict:
        return {}

    def state(self) -> dict:
        return {"done": [(r.episode.compact(), r.reward) for r in self._done]}

    def load_state(self, state: dict) -> None:
        self._done = [Result(Episode.from_compact(c), r, "done") for c, r in state.get("done", [])]

    def close(self) -> None:
        pass


@dataclass
class _Item:
    episode: Episode
    npz: bytes | None
    submitted_at: float
    id: str | None = None  # set once the service accepted it (202)
    attempts: int = 0
    next_try: float = 0.0
    key: str = field(default_factory=lambda: uuid.uuid4().hex)  # its Idempotency-Key, the same on every retry
    segments: int = 0  # Stage-1 segments of its assessment (the segment rule on its length)
    done_segments: int = 0  # of them, known to be finished (from a progress GET)
    checked_at: float = 0.0  # when a progress GET last looked
    queued_at: list[float] = field(default_factory=list)  # when each segment was queued at the service


@dataclass
class _Stream:
    """An episode streamed while it runs: steps are appended as they come, closed at submit."""

    mission: str
    steps: list  # (action name or None for I_0, RGB frame) not yet sent
    id: str | None = None
    episode: Episode | None = None  # set by submit(): close once every step is sent
    failed: bool = False  # the service refused the stream: the episode goes as one upload
    attempts: int = 0
    next_try: float = 0.0
    key: str = field(default_factory=lambda: uuid.uuid4().hex)  # Idempotency-Key of its opening
    sent_actions: int = 0  # actions appended so far (frames 0..sent_actions are at the service)
    done_segments: int = 0  # segments known to be finished (from a progress GET)
    checked_at: float = 0.0
    queued_at: list[float] = field(default_factory=list)  # when each segment was queued at the service


class AlvaEvaluator:
    """The ALVA service as the evaluator (HTTP only, see module docstring).

    Two kinds of thread do the network, so that nothing the trainer hands over waits behind a
    slow request: one *sender* posts episodes (and streams' steps), and each accepted
    assessment gets a *watcher* that long-polls it (`?wait=poll_wait_s`; the service answers as
    soon as it is final), so a reward is seen the moment it exists and a long poll never holds up
    a post.

    With `stream=True`, each episode is opened as a streaming assessment when it starts and its
    steps are appended while it runs (`POST /assess/stream`, `/steps`, `/close`), so Stage 1 is
    mostly done when it ends and the reward comes about one VLM call after the last step. Steps
    go one segment's worth at a time: the service queues a segment's Stage 1 once the frame
    after its last one arrives, so a request is sent exactly when it lets one more segment start
    (smaller batches would only cost requests). A stream the service refuses falls back to the
    one-shot upload.

    `max_segments_in_flight` (None: no bound) bounds the Stage-1 segments at the service and not
    known to be finished: a running stream's next segment and an upload wait here while it is
    reached, so the service's queue stays short (a long queue only delays every reward), and
    what an *ended* episode still needs (its last segment, the close) always goes at once, so
    it never queues behind work whose reward nobody waits for yet. As much again may wait here,
    ready to go; beyond that `can_submit()` is False, which pauses the collector. W (the worker
    slots) keeps them busy with no queue. While the bound is reached, a *progress* thread GETs
    (no wait) the assessment whose oldest
    unfinished segment was queued first (the next to finish, first come first served), at most
    one GET per assessment per `progress_poll_s`, to learn which segments finished.

    `reward_mode` (trainer/rewards.py) says what of a `done` result becomes the reward.
    """

    name = "alva"
    needs_frames = True

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        max_in_flight: int = 8,
        options: dict | None = None,
        poll_wait_s: float = 2.0,
        poll_interval_s: float = 0.2,
        request_timeout_s: float = 60.0,
        backoff_s: float = 1.0,
        backoff_max_s: float = 30.0,
        transport=None,
        stream: bool = False,
        reward_mode: str = "terminal",
        segment_length: int = 10,
        max_segments_in_flight: int | None = None,
        progress_poll_s: float = 0.03,
    ):
        self.stream = stream
        self._streams: dict[int, _Stream] = {}
        self._next_token = 0
        self.segment_length = segment_length  # the service's segment rule (alva/segments.py), for counting
        self.max_segments_in_flight = max_segments_in_flight
        self.progress_poll_s = progress_poll_s
        self.reward_mode = reward_mode

        self.url = url.rstrip("/")
        self.max_in_flight = max_in_flight
        self.options = dict(options or {})
        self.poll_wait_s = poll_wait_s
        self.poll_interval_s = poll_interval_s
        # One try per request: the threads schedule the retries themselves (`next_try`).
        self._client = Client(
            self.url,
            api_key,
            attempts=1,
            backoff_s=backoff_s,
            backoff_max_s=backoff_max_s,
            request_timeout_s=request_timeout_s + poll_wait_s,
            transport=transport,
        )
        self._lock = threading.Lock()
        self._to_post: collections.deque[_Item] = collections.deque()
        self._accepted: collections.OrderedDict[str, _Item] = collections.OrderedDict()
        self._watchers: dict[str, threading.Thread] = {}
        self._results: list[Result] = []
        self._fatal: str | None = None
        self._counts: collections.Counter[str] = collections.Counter()
        self._agreement: list[float] = []
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._send_loop, name="alva-evaluator-sender", daemon=True)
        self._thread.start()
        self._progress: threading.Thread | None = None
        if max_segments_in_flight is not None:
            self._progress = threading.Thread(target=self._progress_loop, name="alva-evaluator-progress", daemon=True)
            self._progress.start()

    # -- the interface ----------------------------------------------------------------------
    def can_submit(self) -> bool:
        self._raise_fatal()
        with self._lock:
            closing = sum(s.episode is not None for s in self._streams.values())
            if len(self._to_post) + len(self._accepted) + closing >= self.max_in_flight:
                return False
            if self.max_segments_in_flight is None:
                return True
            # as much again may wait here, ready to go the moment a segment finishes at the service
            return self._segments_in_flight() + self._segments_held() < 2 * self.max_segments_in_flight

    # -- counting segments (the service's segment rule) ----------------------------------------
    def _segments_of(self, num_actions: int) -> int:
        """Segments of an episode of `num_actions` steps (alva/segments.py)."""
        return -(-num_actions // (self.segment_length - 1)) if num_actions > 0 else 0

    def _queued_segments(self, sent_actions: int) -> int:
        """Segments of an open stream the service has queued: those whose next frame has arrived."""
        return max(0, (sent_actions - 1) // (self.segment_length - 1))

    def _segments_in_flight(self) -> int:
        """Stage-1 segments at the service (queued there) and not known to be finished; under the lock."""
        total = sum(i.segments - i.done_segments for i in self._accepted.values())
        for stream in self._streams.values():
            if not stream.failed:
                total += self._queued_segments(stream.sent_actions) - stream.done_segments
        return total

    def _segments_held(self) -> int:
        """Stage-1 segments ready here and not yet at the service (uploads, full stream batches, the
        rest of ended streams); under the lock."""
        total = sum(i.segments for i in self._to_post)
        for stream in self._streams.values():
            if stream.failed:
                continue
            if stream.episode is not None:
                total += self._segments_of(stream.episode.length) - self._queued_segments(stream.sent_actions)
            else:
                waiting = stream.sent_actions + self._actions_waiting(stream)
                total += self._queued_segments(waiting) - self._queued_segments(stream.sent_actions)
        return total

    def _room_at_service(self) -> bool:
        """May more Stage-1 work go to the service now (`max_segments_in_flight`)? Under the lock."""
        return self.max_segments_in_flight is None or self._segments_in_flight() < self.max_segments_in_flight

    def submit(self, episode: Episode) -> str:
        self._raise_fatal()
        if episode.frames is None:
            raise ValueError("the alva evaluator needs the episode's RGB frames")
        with self._lock:  # encoded to .npz by the sender, off the collector's path
            stream = self._streams.get(episode.stream) if episode.stream is not None else None
            if stream is not None and not stream.failed:
                stream.episode = episode
            else:
                if episode.stream is not None:
                    self._streams.pop(episode.stream, None)
                self._to_post.append(self._upload(episode))
            self._counts["submitted"] += 1
        self._wake.set()
        return str(episode.uid)

    def _upload(self, episode: Episode, npz: bytes | None = None) -> _Item:
        return _Item(episode, npz, time.monotonic(), segments=self._segments_of(episode.length))

    def stream_start(self, mission: str, frame) -> int | None:
        """An episode starts (streaming only): returns the token its steps and Episode carry."""
        if not self.stream:
            return None
        with self._lock:
            token, self._next_token = self._next_token, self._next_token + 1
            self._streams[token] = _Stream(mission, [(None, frame)])
        self._wake.set()
        return token

    def stream_step(self, token: int | None, action: str, frame) -> None:
        with self._lock:
            stream = self._streams.get(token) if token is not None else None
            if stream is None:
                return
            stream.steps.append((action, frame))
            ready = stream.id is not None and self._batch_ready(stream)
        if ready:
            self._wake.set()

    def poll(self) -> list[Result]:
        self._raise_fatal()
        with self._lock:
            out, self._results = self._results, []
        return out

    def pending(self) -> int:
        with self._lock:
            closing = sum(s.episode is not None for s in self._streams.values())
            return len(self._to_post) + len(self._accepted) + len(self._results) + closing

    def stats(self) -> dict:
        with self._lock:
            return {
                "posting": len(self._to_post),
                "accepted_pending": len(self._accepted),
                "post_retries": self._counts["post_retries"],
                "poll_errors": self._counts["poll_errors"],
                "streamed": self._counts["streamed"],
                "stream_fallbacks": self._counts["stream_fallbacks"],
                "step_requests": self._counts["step_requests"],
                "segments_in_flight": self._segments_in_flight(),
                "segments_held": self._segments_held(),
                "progress_gets": self._counts["progress_gets"],
                # work ready to go and not yet sent: uploads, streams' full segments, closes
                "ready_to_send": len(self._to_post)
                + sum(
                    not st.failed and (st.episode is not None or self._batch_ready(st)) for st in self._streams.values()
                ),
                "no_reward": self._counts["no_reward"],  # done, but the --reward mode found nothing to use
                "agreement_mean": round(sum(self._agreement) / len(self._agreement), 4) if self._agreement else None,
            }

    def state(self) -> dict:
        """Unfinished work: accepted ids (kept polling after a resume) and unposted episodes."""
        with self._lock:
            for token, stream in list(self._streams.items()):  # finished but not closed: upload whole on resume
                if stream.episode is not None:
                    self._streams.pop(token)
                    self._to_post.append(self._upload(stream.episode))
            for item in self._to_post:
                self._encode(item)
            return {
                "accepted": [(i.id, i.episode.compact()) for i in self._accepted.values()],
                "to_post": [(i.episode.compact(), i.npz) for i in self._to_post],
                "results": [(r.episode.compact(), r.reward, r.status, r.detail) for r in self._results],
            }

    def load_state(self, state: dict) -> None:
        now = time.monotonic()
        for rid, c in state.get("accepted", []):
            episode = Episode.from_compact(c)
            self._accept(rid, _Item(episode, None, now, id=rid, segments=self._segments_of(episode.length)))
        with self._lock:
            for c, npz in state.get("to_post", []):
                self._to_post.append(self._upload(Episode.from_compact(c), npz))
            for c, reward, status, detail in state.get("results", []):
                self._results.append(Result(Episode.from_compact(c), reward, status, detail))
        self._wake.set()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=10)
        if self._progress is not None:
            self._progress.join(timeout=10)
        with self._lock:
            watchers = list(self._watchers.values())
        deadline = time.monotonic() + 10
        for watcher in watchers:
            watcher.join(timeout=max(0.0, deadline - time.monotonic()))
        self._client.close()

    # -- the threads --------------------------------------------------------------------------
    def _raise_fatal(self) -> None:
        if self._fatal:
            raise EvaluatorError(self._fatal)

    def _backoff(self, attempts: int, retry_after: float | None = None) -> float:
        return self._client.backoff.delay(attempts - 1, retry_after)

    def _refused_key(self, exc: AuthError) -> None:
        self._fatal = f"the service refused the API key ({exc.status}): {exc.detail}"

    def _send_loop(self) -> None:
        """The sender: streams' requests and posts, until close()."""
        while not self._stop.is_set():
            try:
                busy = self._stream_some() if self.stream else False
                busy |= self._post_some()
            except Exception as exc:  # noqa: BLE001 - the thread must outlive any surprise
                log.exception("evaluator sender: %s", exc)
                busy = False
            if not busy and self.stream and self._encode_ahead():
                continue
            if not busy:
                self._wake.wait(self.poll_interval_s)
                self._wake.clear()

    def _encode_ahead(self, most: int = 16) -> bool:
        """With nothing to send: encode waiting stream frames to PNG now, so that the append that
        refills a worker slot is only its upload. Only the sender removes steps, so the indices
        taken here stay valid while it encodes. True when it encoded any."""
        with self._lock:
            todo = [
                (stream, i, entry)
                for stream in self._streams.values()
                if not stream.failed
                for i, entry in enumerate(stream.steps)
                if not isinstance(entry[1], bytes)
            ][:most]
        encoded = [(stream, i, (entry[0], _png(entry[1]))) for stream, i, entry in todo]
        with self._lock:
            for stream, i, entry in encoded:
                stream.steps[i] = entry
        return bool(encoded)

    def _accept(self, rid: str, item: _Item) -> None:
        """The service took an assessment: a watcher follows it to its final status."""
        with self._lock:
            self._accepted[rid] = item
            watcher = threading.Thread(target=self._watch, args=(rid,), name=f"alva-watch-{rid}", daemon=True)
            self._watchers[rid] = watcher
        watcher.start()

    def _watch(self, rid: str) -> None:
        """Long-poll one assessment until it is final (or close())."""
        try:
            while not self._stop.is_set() and not self._fatal:
                with self._lock:
                    item = self._accepted.get(rid)
                if item is None:
                    return
                delay = item.next_try - time.monotonic()
                if delay > 0:  # backing off after an error
                    self._stop.wait(delay)
                    continue
                outcome = self._get(rid, self.poll_wait_s)
                if outcome == "final":
                    return
                if self.poll_wait_s <= 0:  # no long poll to pace the GETs
                    self._stop.wait(self.poll_interval_s)
        except Exception as exc:  # noqa: BLE001 - log and let close() or a resume pick it up
            log.exception("evaluator watcher %s: %s", rid, exc)
        finally:
            with self._lock:
                self._watchers.pop(rid, None)

    def _progress_loop(self) -> None:
        """While `max_segments_in_flight` holds collection back: learn which segments finished."""
        while not self._stop.is_set() and not self._fatal:
            with self._lock:
                bound = self.max_segments_in_flight or 0
                held = self._segments_in_flight() >= bound  # collection or sending waits on what finishes
                candidates: list = [
                    s
                    for s in self._streams.values()
                    if s.id is not None and not s.failed and self._queued_segments(s.sent_actions) > s.done_segments
                ]
                candidates += [i for i in self._accepted.values() if i.segments > i.done_segments]
                now = time.monotonic()
                fresh = [c for c in candidates if now - c.checked_at >= self.progress_poll_s]
            if not held or not fresh:
                self._stop.wait(min(self.progress_poll_s, 0.02))
                continue
            # the service runs segments first come, first served: the one queued longest ago is the
            # next to finish, so its assessment is the one to ask about
            target = min(
                fresh, key=lambda x: x.queued_at[x.done_segments] if len(x.queued_at) > x.done_segments else 0.0
            )
            target.checked_at = now
            try:
                body = self._client.get(target.id, 0, stop=self._stop)
            except AuthError as exc:
                self._refused_key(exc)
                return
            except (Unreachable, Refused):
                self._stop.wait(max(self.progress_poll_s, 0.5))  # the watchers count and back off on errors
                continue
            segments = (body or {}).get("segments") or []
            finished = sum(seg.get("status") in ("done", "failed") for seg in segments)
            with self._lock:
                room = finished > target.done_segments
                target.done_segments = max(target.done_segments, finished)
                self._counts["progress_gets"] += 1
            if room:
                self._wake.set()  # the sender may send the next segment
            self._stop.wait(0.01)  # (each assessment is asked at most once per progress_poll_s)

    @staticmethod
    def _encode(item: _Item) -> None:
        if item.npz is None:
            item.npz = item.episode.to_npz()
            item.episode.frames = None  # the frames live on only in the npz until it is accepted

    def _post_some(self) -> bool:
        with self._lock:
            item = self._to_post[0] if self._to_post else None
            full = len(self._accepted) >= self.max_in_flight or not self._room_at_service()
        if item is None or full or time.monotonic() < item.next_try:
            return False
        try:
            if item.npz is None:  # outside the lock: encoding takes tens of ms, the collector must not wait on it
                npz = item.episode.to_npz()
                with self._lock:
                    if item.npz is None:  # (a checkpoint's state() may have encoded it meanwhile)
                        item.npz, item.episode.frames = npz, None
        except BadInput as exc:  # frames and actions that disagree: the service would refuse it too
            with self._lock:
                self._to_post.popleft()
                self._results.append(
                    Result(item.episode, None, "rejected", str(exc), time.monotonic() - item.submitted_at)
                )
            return True
        options = dict(self.options)
        options["metadata"] = {**options.get("metadata", {}), **item.episode.meta, "uid": item.episode.uid}
        try:
            rid = self._client.submit(item.npz, options=options, idempotency_key=item.key)["id"]
        except AuthError as exc:
            self._refused_key(exc)
            return False
        except Refused as exc:  # 413, 415, 422: this episode can never be accepted
            with self._lock:
                self._to_post.popleft()
                self._results.append(
                    Result(item.episode, None, "rejected", str(exc), time.monotonic() - item.submitted_at)
                )
            log.warning("episode %s rejected: %s", item.episode.uid, exc)
            return True
        except Unreachable as exc:
            item.attempts += 1
            item.next_try = time.monotonic() + self._backoff(item.attempts, exc.retry_after)
            with self._lock:
                self._counts["post_retries"] += 1
            log.warning("POST /assess failed (%s); retrying in %.1fs", exc, item.next_try - time.monotonic())
            return False
        with self._lock:
            self._to_post.popleft()
            item.id, item.npz = rid, None
            item.queued_at = [time.monotonic()] * item.segments
        self._accept(rid, item)
        return True

    @staticmethod
    def _actions_waiting(stream: _Stream) -> int:
        return sum(action is not None for action, _ in stream.steps)

    def _next_batch(self, stream: _Stream) -> list:
        """The steps to append now: all of an ended stream's (64 at most a request); of a running
        one, up to the segment boundaries that the service's room (`max_segments_in_flight`)
        lets in. Under the lock."""
        if stream.episode is not None or self.max_segments_in_flight is None:
            return stream.steps[:64]
        room = max(1, self.max_segments_in_flight - self._segments_in_flight())
        # segment m is queued once action (segment_length - 1) * (m + 1) + 1 is there
        step = self.segment_length - 1
        upto = step * (self._queued_segments(stream.sent_actions) + room) + 1 - stream.sent_actions
        batch, actions = [], 0
        for entry in stream.steps[:64]:
            if entry[0] is not None:
                if actions == upto:
                    break
                actions += 1
            batch.append(entry)
        return batch

    def _batch_ready(self, stream: _Stream) -> bool:
        """Would appending the waiting steps let the service queue one more segment?"""
        sent = stream.sent_actions
        return self._queued_segments(sent + self._actions_waiting(stream)) > self._queued_segments(sent)

    def _stream_some(self) -> bool:
        """The streams' requests: every ended stream's rest and close first (its reward waits on
        them), then one request of a running stream (open, or append a segment's steps, while the
        service has room); the sender calls again at once, so an episode that ends meanwhile
        goes next."""
        with self._lock:
            now = time.monotonic()
            ready = [(t, s) for t, s in self._streams.items() if now >= s.next_try and not s.failed]
            ended = [(t, s) for t, s in ready if s.episode is not None and s.id is not None]
            running = [
                (t, s)
                for t, s in ready
                if s.episode is None or s.id is None  # (an ended stream not yet opened opens first)
            ]
        busy = False
        for token, stream in ended:
            while token in self._streams and not stream.failed and time.monotonic() >= stream.next_try:
                if not self._stream_request(token, stream):
                    break
                busy = True
        for token, stream in running:  # the oldest first: with staggered starts, the next to end
            with self._lock:
                due = stream.id is None or (stream.steps and self._batch_ready(stream) and self._room_at_service())
            if due:
                return self._stream_request(token, stream) or busy
        return busy

    def _stream_request(self, token: int, stream: _Stream) -> bool:
        """One request for a stream: open it, append its next steps, or close it. False when it failed."""
        try:
            if stream.id is None:
                stream.id = self._client.open_stream(stream.mission, self.options, idempotency_key=stream.key)["id"]
            elif stream.steps:
                with self._lock:
                    batch = self._next_batch(stream)
                self._client.append_steps(stream.id, [f for _, f in batch], [a for a, _ in batch if a is not None])
                with self._lock:
                    del stream.steps[: len(batch)]
                    stream.sent_actions += sum(a is not None for a, _ in batch)
                    queued = self._queued_segments(stream.sent_actions)
                    stream.queued_at += [time.monotonic()] * (queued - len(stream.queued_at))
                    self._counts["step_requests"] += 1
            elif stream.episode is not None:
                self._client.close_stream(stream.id)
                with self._lock:
                    self._streams.pop(token, None)
                    self._counts["streamed"] += 1
                item = _Item(stream.episode, None, time.monotonic(), id=stream.id)
                item.segments = self._segments_of(stream.episode.length)
                item.done_segments = stream.done_segments
                item.queued_at = stream.queued_at + [item.submitted_at] * (item.segments - len(stream.queued_at))
                self._accept(stream.id, item)
            else:
                return False
        except AuthError as exc:
            self._refused_key(exc)
            return False
        except Refused as exc:
            self._fall_back(token, stream, str(exc))
            return True
        except Unreachable as exc:  # includes 429: too many open streams, retry after Retry-After
            log.warning("stream request failed (%s); retrying", exc)
            stream.attempts += 1
            stream.next_try = time.monotonic() + self._backoff(stream.attempts, exc.retry_after)
            return False
        stream.attempts = 0
        return True

    def _fall_back(self, token: int, stream: _Stream, why: str) -> None:
        """The service refused the stream: its episode goes as one upload when it is submitted."""
        log.warning("stream refused (%s); the episode will be uploaded whole", why)
        with self._lock:
            stream.failed, stream.steps = True, []
            if stream.episode is not None:
                self._streams.pop(token, None)
                self._to_post.append(self._upload(stream.episode))
            self._counts["stream_fallbacks"] += 1

    def _get(self, rid: str, wait: float) -> str:
        """One GET /assess/{rid}: 'final', 'pending' or 'error'."""
        with self._lock:
            item = self._accepted.get(rid)
        if item is None:
            return "pending"
        try:
            body = self._client.get(rid, wait, stop=self._stop)
        except AuthError as exc:
            self._refused_key(exc)
            return "error"
        except Unreachable as exc:
            if self._stop.is_set():
                return "error"
            self._poll_error(item, str(exc), exc.retry_after)
            return "error"
        except Refused as exc:
            self._poll_error(item, str(exc))
            return "error"
        latency = time.monotonic() - item.submitted_at
        if body is None:
            self._finish(rid, Result(item.episode, None, "failed", f"assessment {rid} is gone (404)", latency))
            return "final"
        status = body.get("status")
        if status not in FINAL_STATUSES:
            return "pending"
        if status == "done":
            self._finish(rid, self._reward(item.episode, body, latency))
            return "final"
        if status == "invalid":
            detail = f"stage 2 answered {((body.get('stage2') or {}).get('response'))!r}"
        else:
            detail = str(body.get("error"))
        self._finish(rid, Result(item.episode, None, status, detail, latency))
        return "final"

    def _reward(self, episode: Episode, body: dict, latency: float) -> Result:
        """A `done` result under this run's `--reward` mode (trainer/rewards.py)."""
        if body.get("agreement") is not None:
            with self._lock:
                self._agreement.append(float(body["agreement"]))
        reward = reward_from_result(body, self.reward_mode)
        if reward.reward is None:  # e.g. --reward expected and a provider without log-probabilities
            with self._lock:
                self._counts["no_reward"] += 1
            return Result(episode, None, "failed", reward.detail, latency)
        return Result(episode, reward.reward, "done", None, latency, reward.progress, reward.segment_ends)

    def _finish(self, rid: str, result: Result) -> None:
        with self._lock:
            self._accepted.pop(rid, None)
            self._results.append(result)
            self._counts[result.status] += 1
        if result.status != "done":
            log.warning("episode %s: assessment %s %s (%s)", result.episode.uid, rid, result.status, result.detail)

    def _poll_error(self, item: _Item, problem: str, retry_after: float | None = None) -> None:
        item.attempts += 1
        delay = self._backoff(item.attempts, retry_after)
        now = time.monotonic()
        with self._lock:
            self._counts["poll_errors"] += 1
            for it in self._accepted.values():  # the service is unwell: back off on all of them
                it.next_try = max(it.next_try, now + delay)
        log.warning("GET /assess failed (%s); retrying in %.1fs", problem, delay)


def make_evaluator(cfg) -> Evaluator:
    """The evaluator a TrainConfig names."""
    if cfg.evaluator == "oracle":
        return OracleEvaluator(score_max=cfg.score_max)
    if cfg.evaluator == "alva":
        options = {
            k: v
            for k, v in {
                "segment_length": cfg.segment_length,
                "use_actions": cfg.use_actions,
                "use_timesteps": cfg.use_timesteps,
                "cache": cfg.cache,
                "scene": "gridworld",  # the trainer's workspaces are BabyAI grid worlds (trainer/envs.py)
            }.items()
            if v is not None
        }
        options.update(service_options(cfg.reward, cfg.samples))  # samples, distribution, progress
        return AlvaEvaluator(
            cfg.service_url,
            api_key=cfg.api_key,
            max_in_flight=cfg.max_in_flight,
            options=options,
            poll_wait_s=cfg.poll_wait_s,
            request_timeout_s=cfg.request_timeout_s,
            backoff_s=cfg.backoff_s,
            backoff_max_s=cfg.backoff_max_s,
            stream=cfg.stream,
            reward_mode=cfg.reward,
            segment_length=cfg.segment_length or 10,  # (the service's default segment is 10 frames)
            max_segments_in_flight=cfg.max_segments_in_flight,
        )
    from .baselines import BASELINES, make_baseline

    if cfg.evaluator in BASELINES:
        return make_baseline(cfg)
    raise ValueError(f"unknown evaluator {cfg.evaluator!r} (oracle, alva, {', '.join(BASELINES)})")

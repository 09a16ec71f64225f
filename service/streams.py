"""Streaming assessments: open when the episode starts, append steps as it runs, close at the end.

Each segment's Stage-1 job is enqueued as soon as a frame after the segment's last one arrives
(which proves it is not the episode's last segment), so most of Stage 1 is done by the time the
episode ends; closing enqueues the last segment and Stage 2, in one transaction: Stage 2 is
deferred on that brand-new last segment, so it cannot be missed however the others stand.
Segments follow the same rule as a one-shot upload, and the prompts do not depend on the total
number of segments, so the result is the same as uploading the whole trajectory at once.

Every append is one WATCHed transaction on the assessment's record: frames, meta (with the
running pixel total, so ALVA_MAX_TOTAL_PIXELS holds for the whole stream however its frames
arrive) and the jobs of newly full segments are written together, or not at all (409 on a
concurrent append).

Open streams are bounded in number and in idle time (the scripts are alva/records.py's).
`{p}:streams:open` is a sorted set of the open streams by the time of their last append. Opening
one runs a Lua script that first expires the oldest idle ones (at most SWEEP_BATCH per call, so
the script stays short), then refuses with 429 if ALVA_MAX_OPEN_STREAMS are still open, else
creates the stream. A stream idle past ALVA_STREAM_IDLE_S ends `failed` with an error saying it
expired, its frames deleted (its segments' summaries stay until the data TTL); an append or
close to it answers 410. An append or a close first expires its own stream if it has been idle
too long, so the rule holds even when no one opens a stream, and each API process sweeps every
ALVA_STREAM_IDLE_S / 4 (at most 30 s), so a GET of a stream nobody touches shows it expired soon
after. Expiring changes the record, so an append racing with it fails its WATCH (409) and its
retry sees the 410.
"""

from __future__ import annotations

import json
import math
import time
import uuid

from redis import Redis
from redis.exceptions import WatchError

from alva import records
from alva.records import OPEN
from alva.segments import Segment, split_segments
from alva.settings import Settings
from alva.store import Keys
from service.errors import InvalidTrajectory, NotFound, PayloadTooLarge, StreamConflict, StreamExpired, TooManyStreams
from service.submit import Idempotency, new_meta, queue_errors
from service.trajectory import Frame, Options


def expire_idle(redis: Redis, settings: Settings, aid: str) -> int:
    """Expire `aid` if it has been idle past ALVA_STREAM_IDLE_S, and a batch of the oldest idle streams."""
    return records.expire_idle(redis, settings, aid, time.time())


def sweep_idle(redis: Redis, settings: Settings) -> int:
    """Expire the oldest streams idle past ALVA_STREAM_IDLE_S (at most SWEEP_BATCH)."""
    return expire_idle(redis, settings, "")


def sweep_interval_s(settings: Settings) -> float:
    """How often the API sweeps: a quarter of the idle limit, at most 30 s."""
    return min(30.0, settings.stream_idle_s / 4)


def open_stream(
    redis: Redis, settings: Settings, instruction: str, options: Options, idempotency_key: str | None = None
) -> tuple[dict, bool]:
    """Open a stream; returns (the 201 body, replayed). 429 when ALVA_MAX_OPEN_STREAMS are open."""
    aid = uuid.uuid4().hex
    meta = new_meta(aid, instruction, options, frame_size=[]) | {"stream": True, "pixels": 0}
    opened = {"id": aid, "status": OPEN, "num_frames": 0, "num_actions": 0, "num_segments": 0}
    idempotency = Idempotency.of(
        idempotency_key, settings, "stream", instruction, json.dumps(options.model_dump(), sort_keys=True)
    )
    now = time.time()
    with queue_errors():
        outcome, answer = records.open_stream_record(
            redis,
            settings,
            meta,
            now,
            idempotency.redis_key if idempotency else None,
            idempotency.stored(opened) if idempotency else "",
        )
    if outcome == "replay":
        # The script replays only under an idempotency key, with the answer stored there.
        assert idempotency is not None and answer is not None
        return idempotency.replay(answer), True
    if outcome == "full":
        assert answer is not None  # the oldest open stream's last-append time
        wait = max(1, math.ceil(float(answer) + settings.stream_idle_s - now))
        raise TooManyStreams(
            f"{settings.max_open_streams} streams are open (ALVA_MAX_OPEN_STREAMS); close finished ones "
            f"(POST /assess/{{id}}/close), or retry after {wait} s, when the oldest idle one expires",
            wait,
        )
    return opened, False


def _ready_segments(num_frames: int, segment_length: int, already: int) -> list[Segment]:
    """Segments after the first `already` that are complete and not the last one."""
    step = segment_length - 1
    out = []
    k = already
    while k * step + step + 1 < num_frames:  # frame k*step+step is its last; one more has arrived
        out.append(Segment(k, k * step, k * step + step))
        k += 1
    return out


def _load_open(pipe, keys: Keys, aid: str) -> dict:
    """The meta of open stream `aid`, its record WATCHed on `pipe`; 404, 409 or 410 otherwise."""
    record = records.watch_stream(pipe, keys, aid)
    if record is None:
        raise NotFound(f"no assessment with id {aid!r}: it never existed or has expired")
    if not record.meta.get("stream"):
        raise StreamConflict(f"assessment {aid} was uploaded whole, not opened as a stream")
    if record.expired_error is not None:
        raise StreamExpired(f"{aid}: {record.expired_error}")
    if record.status != OPEN:
        raise StreamConflict(f"stream {aid} is closed: open a new one")
    return record.meta


def append_steps(redis: Redis, settings: Settings, aid: str, frames: list[Frame], actions: list[str]) -> dict:
    """Append frames and the actions between them: the first append brings I_0 (one frame more
    than actions), every later one as many frames as actions (u_t, then the frame it led to)."""
    keys = Keys(settings.key_prefix)
    encoded = [frame.encoded for frame in frames]
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        expire_idle(redis, settings, aid)
        try:
            meta = _load_open(pipe, keys, aid)
            first = meta["num_frames"] == 0
            if len(frames) != len(actions) + (1 if first else 0):
                need = "one frame more than actions (I_0 first)" if first else "as many frames as actions"
                raise InvalidTrajectory(
                    f"frames: {len(frames)} frames for {len(actions)} actions; this append needs {need}"
                )
            width, height = frames[0].width, frames[0].height
            if any((f.width, f.height) != (width, height) for f in frames):
                raise InvalidTrajectory(
                    "frames: the frames of this append differ in size; all frames must have one size"
                )
            if not first and [width, height] != meta["frame_size"]:
                w, h = meta["frame_size"]
                raise InvalidTrajectory(
                    f"frames[0]: {width}x{height} differs from the stream's {w}x{h}; all frames must have one size"
                )
            num_frames = meta["num_frames"] + len(frames)
            if num_frames > settings.max_frames:
                raise PayloadTooLarge(
                    f"frames: the stream would hold {num_frames} frames, "
                    f"over the limit of {settings.max_frames} (ALVA_MAX_FRAMES)"
                )
            pixels = meta.get("pixels", 0) + width * height * len(frames)
            if pixels > settings.max_total_pixels:
                raise PayloadTooLarge(
                    f"frames: the stream's frames would add up to {pixels} pixels, over the limit of "
                    f"{settings.max_total_pixels} for one assessment (ALVA_MAX_TOTAL_PIXELS); send smaller frames, "
                    "or close the stream and go on in a new one"
                )
            meta.update(
                num_frames=num_frames, actions=meta["actions"] + actions, frame_size=[width, height], pixels=pixels
            )
            ready = _ready_segments(num_frames, meta["options"]["segment_length"], len(meta["segments"]))
            meta["segments"] += [[s.frame_start, s.frame_end] for s in ready]
            pipe.multi()
            records.write_append(pipe, redis, settings, meta, encoded, ready, time.time())
            pipe.execute()
        except WatchError:
            raise StreamConflict(
                f"stream {aid} changed during this append (a concurrent append?); send it again"
            ) from None
    return {
        "id": aid,
        "status": OPEN,
        "num_frames": num_frames,
        "num_actions": len(meta["actions"]),
        "num_segments": len(meta["segments"]),
    }


def close_stream(redis: Redis, settings: Settings, aid: str) -> dict:
    """Enqueue the last segments and Stage 2; the assessment then runs to a final status."""
    keys = Keys(settings.key_prefix)
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        expire_idle(redis, settings, aid)
        try:
            meta = _load_open(pipe, keys, aid)
            if meta["num_frames"] < 2:
                raise InvalidTrajectory(
                    f"stream {aid}: {meta['num_frames']} frame(s); a trajectory needs at least 2 frames and 1 action"
                )
            segments = split_segments(meta["num_frames"], meta["options"]["segment_length"])
            rest = segments[len(meta["segments"]) :]  # never empty: the last segment waits for the close
            meta["segments"] = [[s.frame_start, s.frame_end] for s in segments]
            pipe.multi()
            records.write_close(pipe, redis, settings, meta, rest)
            pipe.execute()
        except WatchError:
            raise StreamConflict(f"stream {aid} changed while closing; send the close again") from None
    return {
        "id": aid,
        "status": "running",
        "num_frames": meta["num_frames"],
        "num_actions": len(meta["actions"]),
        "num_segments": len(segments),
    }

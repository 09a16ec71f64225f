"""Streaming assessments: open when the episode starts, append steps as it runs, close at the end.

Each segment's Stage-1 job is enqueued as soon as a frame after the segment's last one arrives
(which proves it is not the episode's last segment), so most of Stage 1 is done by the time the
episode ends; closing enqueues the last segment and Stage 2, in one transaction: Stage 2 is
deferred on that brand-new last segment, so it cannot be missed however the others stand. Segments follow the same rule as a one-shot upload, and the prompts do not
depend on the total number of segments, so the result is the same as uploading the whole
trajectory at once.

Every append is one WATCHed transaction on the assessment's record: frames, meta and the jobs of
newly full segments are written together, or not at all (409 on a concurrent append).
"""

from __future__ import annotations

import json
import uuid

from redis import Redis
from redis.exceptions import WatchError

from alva.segments import Segment, split_segments
from alva.settings import Settings
from alva.store import Keys
from service.errors import AlvaError, InvalidTrajectory, NotFound, PayloadTooLarge
from service.submit import defer_on_new_parents, new_meta, queue_errors, queues, stage1_job, stage2_job
from service.trajectory import Frame, Options

OPEN = "open"


class StreamConflict(AlvaError):
    status_code = 409


def open_stream(redis: Redis, settings: Settings, instruction: str, options: Options) -> dict:
    aid = uuid.uuid4().hex
    keys = Keys(settings.key_prefix)
    meta = new_meta(aid, instruction, options, frame_size=[]) | {"stream": True}
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": OPEN})
        pipe.expire(keys.assessment(aid), settings.data_ttl_s)
        pipe.execute()
    return {"id": aid, "status": OPEN, "num_frames": 0, "num_actions": 0, "num_segments": 0}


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
    record = pipe.hgetall(keys.assessment(aid))
    if not record:
        raise NotFound(f"no assessment with id {aid!r}: it never existed or has expired")
    if not json.loads(record[b"meta"]).get("stream"):
        raise StreamConflict(f"assessment {aid} was uploaded whole, not opened as a stream")
    if record[b"status"].decode() != OPEN:
        raise StreamConflict(f"stream {aid} is closed: open a new one")
    return json.loads(record[b"meta"])


def append_steps(redis: Redis, settings: Settings, aid: str, frames: list[Frame], actions: list[str]) -> dict:
    """Append frames and the actions between them: the first append brings I_0 (one frame more
    than actions), every later one as many frames as actions (u_t, then the frame it led to)."""
    keys = Keys(settings.key_prefix)
    encoded = [frame.encoded for frame in frames]
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        try:
            pipe.watch(keys.assessment(aid))
            meta = _load_open(pipe, keys, aid)
            first = meta["num_frames"] == 0
            if len(frames) != len(actions) + (1 if first else 0):
                need = "one frame more than actions (I_0 first)" if first else "as many frames as actions"
                raise InvalidTrajectory(f"frames: {len(frames)} frames for {len(actions)} actions; this append needs {need}")
            width, height = frames[0].width, frames[0].height
            if any((f.width, f.height) != (width, height) for f in frames):
                raise InvalidTrajectory("frames: the frames of this append differ in size; all frames must have one size")
            if not first and [width, height] != meta["frame_size"]:
                w, h = meta["frame_size"]
                raise InvalidTrajectory(f"frames[0]: {width}x{height} differs from the stream's {w}x{h}; all frames must have one size")
            num_frames = meta["num_frames"] + len(frames)
            if num_frames > settings.max_frames:
                raise PayloadTooLarge(f"frames: the stream would hold {num_frames} frames, over the limit of {settings.max_frames}")
            meta.update(num_frames=num_frames, actions=meta["actions"] + actions, frame_size=[width, height])
            ready = _ready_segments(num_frames, meta["options"]["segment_length"], len(meta["segments"]))
            meta["segments"] += [[s.frame_start, s.frame_end] for s in ready]
            stage1, _ = queues(redis, settings)
            pipe.multi()
            pipe.rpush(keys.frames(aid), *encoded)
            pipe.hset(keys.assessment(aid), "meta", json.dumps(meta))
            for key in (keys.assessment(aid), keys.frames(aid)):
                pipe.expire(key, settings.data_ttl_s)
            for segment in ready:
                stage1.enqueue_job(stage1_job(redis, settings, aid, segment), pipeline=pipe)
            pipe.execute()
        except WatchError:
            raise StreamConflict(f"stream {aid} changed during this append (a concurrent append?); send it again") from None
    return {"id": aid, "status": OPEN, "num_frames": num_frames, "num_actions": len(meta["actions"]),
            "num_segments": len(meta["segments"])}


def close_stream(redis: Redis, settings: Settings, aid: str) -> dict:
    """Enqueue the last segments and Stage 2; the assessment then runs to a final status."""
    keys = Keys(settings.key_prefix)
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        try:
            pipe.watch(keys.assessment(aid))
            meta = _load_open(pipe, keys, aid)
            if meta["num_frames"] < 2:
                raise InvalidTrajectory(f"stream {aid}: {meta['num_frames']} frame(s); a trajectory needs at least 2 frames and 1 action")
            segments = split_segments(meta["num_frames"], meta["options"]["segment_length"])
            rest = segments[len(meta["segments"]):]  # never empty: the last segment waits for the close
            meta["segments"] = [[s.frame_start, s.frame_end] for s in segments]
            stage1, stage2 = queues(redis, settings)
            pipe.multi()
            pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": "running"})
            defer_on_new_parents(pipe, stage2_job(redis, settings, aid, len(segments)), stage2)
            for segment in rest:
                stage1.enqueue_job(stage1_job(redis, settings, aid, segment), pipeline=pipe)
            pipe.execute()
        except WatchError:
            raise StreamConflict(f"stream {aid} changed while closing; send the close again") from None
    return {"id": aid, "status": "running", "num_frames": meta["num_frames"], "num_actions": len(meta["actions"]),
            "num_segments": len(segments)}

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

Open streams are bounded in number and in idle time. `{p}:streams:open` is a sorted set of the
open streams by the time of their last append. Opening one runs a Lua script that first expires
the oldest idle ones (at most SWEEP_BATCH per call, so the script stays short), then refuses
with 429 if ALVA_MAX_OPEN_STREAMS are still open, else creates the stream. A stream idle past
ALVA_STREAM_IDLE_S ends `failed` with an error saying it expired, its frames deleted (its
segments' summaries stay until the data TTL); an append or close to it answers 410. An append or
a close first expires its own stream if it has been idle too long, so the rule holds even when
no one opens a stream, and each API process sweeps every ALVA_STREAM_IDLE_S / 4 (at most 30 s),
so a GET of a stream nobody touches shows it expired soon after. Expiring changes the record, so an append racing with it fails its WATCH
(409) and its retry sees the 410.
"""

from __future__ import annotations

import json
import math
import time
import uuid

from redis import Redis
from redis.exceptions import WatchError

from alva.segments import Segment, split_segments
from alva.settings import Settings
from alva.store import Keys, utcnow
from service.errors import InvalidTrajectory, NotFound, PayloadTooLarge, StreamConflict, StreamExpired, TooManyStreams
from service.submit import (
    Idempotency,
    defer_on_new_parents,
    new_meta,
    queue_errors,
    queues,
    stage1_job,
    stage2_job,
)
from service.trajectory import Frame, Options

OPEN = "open"
SWEEP_BATCH = 100

# Shared by both scripts: expire open streams idle since before ARGV[2] (the cutoff).
# KEYS[1] the open-streams sorted set, KEYS[2] the final-status counts.
# ARGV[1] key prefix, ARGV[2] cutoff, ARGV[3] batch, ARGV[4] the expired stream's result (JSON).
_SWEEP = """
local function expire_stream(aid)
  local record = ARGV[1] .. ':a:' .. aid
  if redis.call('HGET', record, 'status') == 'open' then
    redis.call('HSET', record, 'status', 'failed', 'expired', '1', 'result', ARGV[4])
    redis.call('DEL', record .. ':frames')
    redis.call('HINCRBY', KEYS[2], 'failed', 1)
    redis.call('PUBLISH', ARGV[1] .. ':done:' .. aid, 'failed')
  end
  redis.call('ZREM', KEYS[1], aid)
end
local expired = 0
for _, aid in ipairs(redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', '(' .. ARGV[2], 'LIMIT', 0, tonumber(ARGV[3]))) do
  expire_stream(aid)
  expired = expired + 1
end
"""

# Expire this one stream (ARGV[5]) if it is idle, and a batch of the oldest idle ones.
EXPIRE_IDLE = _SWEEP + """
local score = redis.call('ZSCORE', KEYS[1], ARGV[5])
if score and tonumber(score) < tonumber(ARGV[2]) then expire_stream(ARGV[5]) expired = expired + 1 end
return expired
"""

# Sweep, then open a stream unless the cap is reached, replaying an Idempotency-Key's first answer.
# KEYS[3] the new record, KEYS[4] the idempotency key (or the record again, when none).
# ARGV[5] now, ARGV[6] cap, ARGV[7] meta, ARGV[8] data TTL, ARGV[9] id, ARGV[10] idempotency record ('' for none).
OPEN_STREAM = """
if ARGV[10] ~= '' then
  local first = redis.call('GET', KEYS[4])
  if first then return {'replay', first} end
end
""" + _SWEEP + """
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[6]) then
  return {'full', redis.call('ZRANGE', KEYS[1], 0, 0, 'WITHSCORES')[2]}
end
redis.call('HSET', KEYS[3], 'meta', ARGV[7], 'status', 'open')
redis.call('EXPIRE', KEYS[3], ARGV[8])
redis.call('ZADD', KEYS[1], ARGV[5], ARGV[9])
if ARGV[10] ~= '' then redis.call('SET', KEYS[4], ARGV[10], 'EX', ARGV[8]) end
return {'opened'}
"""


def _expired_result(settings: Settings) -> str:
    return json.dumps({
        "score": None, "stage2": None, "provider": None, "model": None, "prompt_version": None,
        "error": f"stream expired after {settings.stream_idle_s} s without an append (ALVA_STREAM_IDLE_S); its frames "
                 "were deleted: open a new stream and send the episode again",
        "finished_at": utcnow(),
    })


def _sweep_args(keys: Keys, settings: Settings, now: float) -> tuple[list[str], list]:
    return ([keys.open_streams, keys.final_stats],
            [keys.prefix, now - settings.stream_idle_s, SWEEP_BATCH, _expired_result(settings)])


def expire_idle(redis: Redis, settings: Settings, aid: str) -> int:
    """Expire `aid` if it has been idle past ALVA_STREAM_IDLE_S, and a batch of the oldest idle streams."""
    keys, args = _sweep_args(Keys(settings.key_prefix), settings, time.time())
    return redis.eval(EXPIRE_IDLE, len(keys), *keys, *args, aid)


def sweep_idle(redis: Redis, settings: Settings) -> int:
    """Expire the oldest streams idle past ALVA_STREAM_IDLE_S (at most SWEEP_BATCH)."""
    return expire_idle(redis, settings, "")


def sweep_interval_s(settings: Settings) -> float:
    """How often the API sweeps: a quarter of the idle limit, at most 30 s."""
    return min(30.0, settings.stream_idle_s / 4)


def open_stream(redis: Redis, settings: Settings, instruction: str, options: Options,
                idempotency_key: str | None = None) -> tuple[dict, bool]:
    """Open a stream; returns (the 201 body, replayed). 429 when ALVA_MAX_OPEN_STREAMS are open."""
    aid = uuid.uuid4().hex
    keys = Keys(settings.key_prefix)
    meta = new_meta(aid, instruction, options, frame_size=[]) | {"stream": True, "pixels": 0}
    opened = {"id": aid, "status": OPEN, "num_frames": 0, "num_actions": 0, "num_segments": 0}
    idempotency = Idempotency.of(idempotency_key, settings, "stream", instruction,
                                 json.dumps(options.model_dump(), sort_keys=True))
    now = time.time()
    sweep_keys, sweep_args = _sweep_args(keys, settings, now)
    script_keys = [*sweep_keys, keys.assessment(aid), idempotency.redis_key if idempotency else keys.assessment(aid)]
    with queue_errors():
        answer = redis.eval(OPEN_STREAM, len(script_keys), *script_keys, *sweep_args, now, settings.max_open_streams,
                            json.dumps(meta), settings.data_ttl_s, aid, idempotency.stored(opened) if idempotency else "")
    outcome = answer[0].decode()
    if outcome == "replay":
        return idempotency.replay(answer[1]), True
    if outcome == "full":
        wait = max(1, math.ceil(float(answer[1]) + settings.stream_idle_s - now))
        raise TooManyStreams(
            f"{settings.max_open_streams} streams are open (ALVA_MAX_OPEN_STREAMS); close finished ones "
            f"(POST /assess/{{id}}/close), or retry after {wait} s, when the oldest idle one expires", wait)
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
    record = pipe.hgetall(keys.assessment(aid))
    if not record:
        raise NotFound(f"no assessment with id {aid!r}: it never existed or has expired")
    if not json.loads(record[b"meta"]).get("stream"):
        raise StreamConflict(f"assessment {aid} was uploaded whole, not opened as a stream")
    if record.get(b"expired"):
        raise StreamExpired(f"{aid}: {json.loads(record[b'result'])['error']}")
    if record[b"status"].decode() != OPEN:
        raise StreamConflict(f"stream {aid} is closed: open a new one")
    return json.loads(record[b"meta"])


def append_steps(redis: Redis, settings: Settings, aid: str, frames: list[Frame], actions: list[str]) -> dict:
    """Append frames and the actions between them: the first append brings I_0 (one frame more
    than actions), every later one as many frames as actions (u_t, then the frame it led to)."""
    keys = Keys(settings.key_prefix)
    encoded = [frame.encoded for frame in frames]
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        expire_idle(redis, settings, aid)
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
                raise PayloadTooLarge(f"frames: the stream would hold {num_frames} frames, over the limit of {settings.max_frames} (ALVA_MAX_FRAMES)")
            pixels = meta.get("pixels", 0) + width * height * len(frames)
            if pixels > settings.max_total_pixels:
                raise PayloadTooLarge(
                    f"frames: the stream's frames would add up to {pixels} pixels, over the limit of "
                    f"{settings.max_total_pixels} for one assessment (ALVA_MAX_TOTAL_PIXELS); send smaller frames, "
                    "or close the stream and go on in a new one")
            meta.update(num_frames=num_frames, actions=meta["actions"] + actions, frame_size=[width, height], pixels=pixels)
            ready = _ready_segments(num_frames, meta["options"]["segment_length"], len(meta["segments"]))
            meta["segments"] += [[s.frame_start, s.frame_end] for s in ready]
            stage1, _ = queues(redis, settings)
            pipe.multi()
            pipe.rpush(keys.frames(aid), *encoded)
            pipe.hset(keys.assessment(aid), "meta", json.dumps(meta))
            for key in (keys.assessment(aid), keys.frames(aid)):
                pipe.expire(key, settings.data_ttl_s)
            pipe.zadd(keys.open_streams, {aid: time.time()}, xx=True)  # its last activity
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
        expire_idle(redis, settings, aid)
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
            pipe.zrem(keys.open_streams, aid)
            defer_on_new_parents(pipe, stage2_job(redis, settings, aid, len(segments)), stage2)
            for segment in rest:
                stage1.enqueue_job(stage1_job(redis, settings, aid, segment), pipeline=pipe)
            pipe.execute()
        except WatchError:
            raise StreamConflict(f"stream {aid} changed while closing; send the close again") from None
    return {"id": aid, "status": "running", "num_frames": meta["num_frames"], "num_actions": len(meta["actions"]),
            "num_segments": len(segments)}

"""The assessment record: the one module that reads and writes what ALVA keeps in Redis.

alva/store.py names the keys; this module owns what is in them. Every hash field, every Lua
state change, every enqueue of a job graph, and the public JSON of a record (`assemble`,
`assemble_comparison`) are here, for one-shot assessments, streams and comparisons alike: the
API (service/) and the workers (worker/) call these functions and never name a raw field
(tests/test_record_owner.py checks it).

The hashes:

- assessment `{p}:a:{id}`: `meta` (JSON, written at creation; a stream rewrites it on each
  append), `status` (queued | open → running → done | invalid | failed), `provider`, `model`,
  `prompt_version` (set when the first job starts), `result` (JSON, once final) and, for a stream
  that expired idle, `expired`.
- segment `{p}:a:{id}:seg:{k}`: `status`, `started_at`, `image_format`, once its composite is built
  `image_bytes` and `frames_shown`, once done `summary`, `latency_s`, `cached`, `finished_at`; once
  failed `error`.
- progress `{p}:a:{id}:progress` (`options.progress`): field k (the prefix length, 1-based) →
  JSON `{"score", "response"}` of Stage 2 on segments 1..k, written once (HSETNX); whoever scores
  a prefix first holds `{p}:a:{id}:progress:{k}:claim` (SET NX with a lease), so a prefix is
  asked once, and a killed worker's claim lapses for the next to take.
- comparison `{p}:c:{id}`: `meta` (JSON), `status` (queued → running → done | invalid | failed),
  `provider`, `model`, `prompt_version`, `result` (JSON, once final).
- `{p}:stats:final`: assessments by final status; `{p}:vlm`: worker name → "provider:model".

The job graph of an assessment: one Stage-1 job per segment and one Stage-2 job that depends on
all of them (allow_failure, so a failed segment ends the assessment `failed`); a comparison is
one job on the Stage-2 queue. Every job carries the same `Retry` (a job whose worker died or
handed it back runs again; the failure callbacks cancel the retry for any other error) and the
data TTL, RQ's own per-job keys included (see `defer_on_new_parents`).

With `options.mode: "one-stage"` (the one-stage baseline) the graph has the same shape and job
ids, other functions: each segment's job only builds and stores its composite (no VLM call), and
the job that depends on all of them makes the one VLM call that sees every composite
(worker/one_stage.py). A segment then ends `done` with no summary.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, cast

from redis import Redis
from rq import Queue, Retry
from rq.callbacks import Callback
from rq.job import Dependency, Job, JobStatus
from rq.serializers import JSONSerializer
from rq.utils import now

from alva.segments import Segment
from alva.settings import Settings
from alva.store import Keys, utcnow
from prompts import DEFAULT_VARIANT

OPEN = "open"

# Jobs are named by import path, so the API never imports the workers' code (or torch).
STAGE1_FUNC = "worker.jobs.summarise_segment"
STAGE2_FUNC = "worker.jobs.score_assessment"
STAGE1_FAILURE = "worker.jobs.on_segment_failure"
STAGE2_FAILURE = "worker.jobs.on_stage2_failure"
ONE_STAGE = "one-stage"  # options.mode of the one-stage baseline; "two-stage" is the paper's
COMPOSE_FUNC = "worker.one_stage.compose_segment"
ONE_STAGE_FUNC = "worker.one_stage.judge_trajectory"
ONE_STAGE_FAILURE = "worker.one_stage.on_one_stage_failure"
COMPARE_FUNC = "worker.compare.compare_pair"
COMPARE_FAILURE = "worker.compare.on_compare_failure"


# --- decoding ------------------------------------------------------------------------------------


def _str(value: Any) -> str:
    """A Redis reply that is present (a hash's field or value, a key) as text."""
    return value.decode() if isinstance(value, bytes) else str(value)


def _text(value: Any) -> str | None:
    """A Redis reply that may be missing (nil) as text, or None."""
    return None if value is None else _str(value)


def _decode_hash(raw: dict) -> dict[str, str]:
    return {_str(k): _str(v) for k, v in raw.items()}


# --- the job graph -------------------------------------------------------------------------------


def _job_args(redis: Redis, settings: Settings) -> dict:
    ttl = settings.data_ttl_s
    return {
        "connection": redis,
        "serializer": JSONSerializer,
        "timeout": settings.job_timeout_s,
        "ttl": ttl,  # most time queued: the record is gone after it anyway
        "result_ttl": ttl,
        "failure_ttl": ttl,
        # Re-runs a job whose worker died or handed it back; the failure callbacks cancel the
        # retry for any other error, so a VLM that keeps failing is not asked again.
        "retry": Retry(max=settings.job_retries) if settings.job_retries else None,
    }


def _one_stage(meta: dict) -> bool:
    return meta["options"].get("mode") == ONE_STAGE


def stage1_job(redis: Redis, settings: Settings, aid: str, segment: Segment, one_stage: bool = False) -> Job:
    keys = Keys(settings.key_prefix)
    return Job.create(
        COMPOSE_FUNC if one_stage else STAGE1_FUNC,
        args=[aid, segment.index],
        id=keys.stage1_job_id(aid, segment.index),
        description=f"{'composite' if one_stage else 'stage 1'} of {aid}: segment {segment.index} "
        f"(frames {segment.frame_start}-{segment.frame_end})",
        on_failure=Callback(STAGE1_FAILURE),
        **_job_args(redis, settings),
    )


def stage2_job(redis: Redis, settings: Settings, aid: str, num_segments: int, one_stage: bool = False) -> Job:
    keys = Keys(settings.key_prefix)
    stage1_ids = [keys.stage1_job_id(aid, k) for k in range(num_segments)]
    return Job.create(
        ONE_STAGE_FUNC if one_stage else STAGE2_FUNC,
        args=[aid, stage1_ids],
        id=keys.stage2_job_id(aid),
        description=f"one-stage call of {aid}: {num_segments} composites"
        if one_stage
        else f"stage 2 of {aid}: score {num_segments} summaries",
        depends_on=Dependency(jobs=stage1_ids, allow_failure=True),
        on_failure=Callback(ONE_STAGE_FAILURE if one_stage else STAGE2_FAILURE),
        origin=keys.stage2_queue,
        **_job_args(redis, settings),
    )


def compare_job(redis: Redis, settings: Settings, cid: str, a: str, b: str) -> Job:
    return Job.create(
        COMPARE_FUNC,
        args=[cid],
        id=Keys(settings.key_prefix).compare_job_id(cid),
        description=f"compare {a} (A) with {b} (B)",
        on_failure=Callback(COMPARE_FAILURE),
        **_job_args(redis, settings),
    )


def queues(redis: Redis, settings: Settings) -> tuple[Queue, Queue]:
    """The Stage-1 and Stage-2 queues."""
    keys = Keys(settings.key_prefix)
    stage1, stage2 = (
        Queue(name, connection=redis, serializer=JSONSerializer) for name in (keys.stage1_queue, keys.stage2_queue)
    )
    return stage1, stage2


def enqueue_new_jobs(pipe, queue: Queue, jobs: list[Job]) -> None:
    """Queue on `pipe` what RQ's `Queue.enqueue_job` writes for new jobs without dependencies,
    in 2 commands a job and 2 for all (RQ's takes 8 a job: a status HSET that the job's own HSET
    repeats, EXPIREs of dependency sets such a job does not have, an SADD and an RPUSH each).

    The same state results: each job's hash as RQ saves it (status queued, origin, enqueued_at,
    the server version), its TTL, the ids pushed in order, the queue in RQ's set of queues.
    tests/worker/test_rq_internals.py checks the RQ attributes this sets.
    """
    if not jobs:
        return
    version, enqueued_at = queue.get_redis_server_version(), now()
    for job in jobs:
        job.origin, job.redis_server_version, job.enqueued_at = queue.name, version, enqueued_at
        job._status = JobStatus.QUEUED
        pipe.hset(job.key, mapping=job.to_dict())
        if job.ttl:
            pipe.expire(job.key, job.ttl)
    pipe.rpush(queue.key, *(job.id for job in jobs))
    pipe.sadd(queue.redis_queues_keys, queue.key)


def defer_on_new_parents(pipe, job: Job, queue: Queue) -> None:
    """Register `job` as deferred on parents created in this same transaction.

    The parents cannot have run yet, which is what RQ's setup_dependencies would find out with
    WATCH; doing it by hand keeps the whole write in one MULTI/EXEC.
    """
    job._status = JobStatus.DEFERRED  # written by job.save below (RQ's set_status would HSET it first)
    job.register_dependency(pipeline=pipe)
    job.save(pipeline=pipe)
    pipe.sadd(queue.redis_queues_keys, queue.key)
    # RQ's SADDs leave these sets without a TTL; a parent that has already finished (a streamed
    # segment) never deletes its set, so without this they outlived the assessment. The job's
    # own hash gets its `ttl` here too, as RQ's enqueue would give it (a job never run expires).
    ttl = job.ttl or job.result_ttl
    for parent_id in job._dependency_ids:
        pipe.expire(Job.dependents_key_for(parent_id), ttl)
    pipe.expire(job.dependencies_key, ttl)
    pipe.expire(job.key, ttl)


# --- assessments: written by the API ------------------------------------------------------------


def new_meta(aid: str, instruction: str, options: dict, metadata: Any, frame_size: list[int]) -> dict:
    """The `meta` of a new assessment (`options` without its `metadata`, which is kept apart)."""
    return {
        "id": aid,
        "instruction": instruction,
        "actions": [],
        "num_frames": 0,
        "frame_size": frame_size,
        "segments": [],
        "options": options,
        "metadata": metadata,
        "created_at": utcnow(),
    }


def write_assessment(
    pipe, redis: Redis, settings: Settings, meta: dict, encoded: list[bytes], segments: list[Segment]
) -> None:
    """Queue on a MULTI pipeline: the record, its frames, and its whole job graph."""
    keys, ttl, aid = Keys(settings.key_prefix), settings.data_ttl_s, meta["id"]
    stage1, stage2 = queues(redis, settings)
    pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": "queued"})
    pipe.rpush(keys.frames(aid), *encoded)
    pipe.expire(keys.assessment(aid), ttl)
    pipe.expire(keys.frames(aid), ttl)
    one_stage = _one_stage(meta)
    defer_on_new_parents(pipe, stage2_job(redis, settings, aid, len(segments), one_stage), stage2)
    enqueue_new_jobs(pipe, stage1, [stage1_job(redis, settings, aid, segment, one_stage) for segment in segments])


def read_meta(redis: Redis, keys: Keys, aid: str) -> dict | None:
    """An assessment's meta, or None when there is no such assessment."""
    raw = redis.hget(keys.assessment(aid), "meta")
    return None if raw is None else json.loads(raw)


@dataclass(frozen=True)
class Progress:
    """What POST /compare checks of an assessment: its meta, status, and each segment's (status, error)."""

    meta: dict
    status: str | None
    segments: list[tuple[str | None, str | None]]


def read_progress(redis: Redis, keys: Keys, aid: str) -> Progress | None:
    raw, status = redis.hmget(keys.assessment(aid), "meta", "status")
    if raw is None:
        return None
    meta = json.loads(raw)
    with redis.pipeline(transaction=False) as pipe:
        for k in range(len(meta["segments"])):
            pipe.hmget(keys.segment(aid, k), "status", "error")
        segments = [(_text(s), _text(e)) for s, e in pipe.execute()]
    return Progress(meta, _text(status), segments)


async def load_assessment(async_redis, keys: Keys, aid: str) -> dict | None:
    """The public JSON of an assessment (GET /assess/{id}), or None when there is none."""
    record = await async_redis.hgetall(keys.assessment(aid))
    if not record:
        return None
    num_segments = len(json.loads(record[b"meta"])["segments"])
    async with async_redis.pipeline(transaction=False) as pipe:
        for k in range(num_segments):
            pipe.hgetall(keys.segment(aid, k))
        pipe.hgetall(keys.progress(aid))
        *segments, progress = await pipe.execute()
    return assemble(record, segments, progress)


async def load_segment_image(async_redis, keys: Keys, aid: str, index: int) -> tuple[int | None, bytes | None, str]:
    """(number of segments or None without the assessment, the composite or None, its media type)."""
    meta = await async_redis.hget(keys.assessment(aid), "meta")
    if meta is None:
        return None, None, "image/jpeg"
    num_segments = len(json.loads(meta)["segments"])
    if index >= num_segments:
        return num_segments, None, "image/jpeg"
    image = await async_redis.get(keys.image(aid, index))
    fmt = await async_redis.hget(keys.segment(aid, index), "image_format")
    return num_segments, image, "image/png" if fmt == b"png" else "image/jpeg"


# The result fields of the Stage-2 options (worker/stage2.py), null when their option is off.
OPTION_FIELDS = (
    "votes",
    "agreement",
    "distribution",
    "distribution_error",
    "expected_score",
    "progress",
    "localisation",
    "influence",
)


def assemble(assessment_hash: dict, segment_hashes: list[dict], progress_hash: dict | None = None) -> dict[str, Any]:
    """The public JSON of an assessment (the GET /assess/{id} body) from its raw Redis hashes.

    Before the result is final, `progress` shows the prefix scores known so far (segments 1..k
    for each k scored in a row from the first): a stream's grows as its segments complete."""
    a = _decode_hash(assessment_hash)
    meta = json.loads(a["meta"])
    result = json.loads(a["result"]) if a.get("result") else {}
    segments = []
    for (k, (start, end)), raw in zip(enumerate(meta["segments"]), segment_hashes, strict=True):
        s = _decode_hash(raw)
        latency = s.get("latency_s")
        image_bytes, frames_shown = s.get("image_bytes"), s.get("frames_shown")  # absent before the composite
        segments.append(
            {
                "index": k,
                "frame_start": start,
                "frame_end": end,
                "status": s.get("status", "queued"),
                "summary": s.get("summary"),
                "latency_s": float(latency) if latency is not None else None,
                "cached": s.get("cached") == "1" if s.get("status") == "done" else None,
                "error": s.get("error"),
                "image_bytes": int(image_bytes) if image_bytes is not None else None,
                "frames_shown": int(frames_shown) if frames_shown is not None else None,
            }
        )
    status = a.get("status", "queued")
    return {
        "id": meta["id"],
        "status": status,
        "score": result.get("score") if status == "done" else None,
        "segments": segments,
        "stage2": result.get("stage2"),
        "error": result.get("error"),
        "provider": result.get("provider") or a.get("provider"),
        "model": result.get("model") or a.get("model"),
        "prompt_version": result.get("prompt_version") or a.get("prompt_version"),
        "prompt_variant": meta["options"].get("prompt_variant", DEFAULT_VARIANT),
        "instruction": meta["instruction"],
        "num_frames": meta["num_frames"],
        "num_actions": len(meta["actions"]),
        "options": meta["options"],
        "metadata": meta.get("metadata"),
        "created_at": meta["created_at"],
        "finished_at": result.get("finished_at"),
        **{name: result.get(name) for name in OPTION_FIELDS},
    } | _running_progress(meta, result, progress_hash)


def _running_progress(meta: dict, result: dict, progress_hash: dict | None) -> dict:
    if result or not meta["options"].get("progress") or not progress_hash:
        return {}
    scored = {int(k): json.loads(v)["score"] for k, v in _decode_hash(progress_hash).items()}
    known: list[int | None] = []
    while len(known) + 1 in scored:
        known.append(scored[len(known) + 1])
    return {"progress": known}


def read_timeline(redis: Redis, keys: Keys, aid: str) -> list[tuple[str | None, str | None]]:
    """Each segment's (started_at, finished_at) as written by its Stage-1 job (for bench/perf.py's
    breakdown of where an assessment's time goes); empty when there is no such assessment."""
    meta = read_meta(redis, keys, aid)
    if meta is None:
        return []
    with redis.pipeline(transaction=False) as pipe:
        for k in range(len(meta["segments"])):
            pipe.hmget(keys.segment(aid, k), "started_at", "finished_at")
        return [(_text(s), _text(f)) for s, f in pipe.execute()]


def final_counts(redis: Redis, keys: Keys) -> dict[str, int]:
    """Assessments by final status, since the counts began (for /metrics)."""
    return {_str(status): int(count) for status, count in redis.hgetall(keys.final_stats).items()}


def all_statuses(redis: Redis, keys: Keys) -> dict[str, str]:
    """Every stored assessment's status, by id (a SCAN of the whole prefix: for audits such as
    bench/soak.py, not for a request path)."""
    statuses = {}
    for key in redis.scan_iter(match=keys.assessment("*"), count=1000):
        aid = _str(key)[len(keys.assessment("")) :]
        if ":" not in aid:  # not a frames or segment key
            statuses[aid] = _text(redis.hget(key, "status")) or "?"
    return statuses


# --- streams ---------------------------------------------------------------------------------------

SWEEP_BATCH = 100  # streams expired per script call at most, so the script stays short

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
EXPIRE_IDLE = (
    _SWEEP
    + """
local score = redis.call('ZSCORE', KEYS[1], ARGV[5])
if score and tonumber(score) < tonumber(ARGV[2]) then expire_stream(ARGV[5]) expired = expired + 1 end
return expired
"""
)

# Sweep, then open a stream unless the cap is reached, replaying an Idempotency-Key's first answer.
# KEYS[3] the new record, KEYS[4] the idempotency key (or the record again, when none).
# ARGV[5] now, ARGV[6] cap, ARGV[7] meta, ARGV[8] data TTL, ARGV[9] id, ARGV[10] idempotency record ('' for none).
OPEN_STREAM = (
    """
if ARGV[10] ~= '' then
  local first = redis.call('GET', KEYS[4])
  if first then return {'replay', first} end
end
"""
    + _SWEEP
    + """
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[6]) then
  return {'full', redis.call('ZRANGE', KEYS[1], 0, 0, 'WITHSCORES')[2]}
end
redis.call('HSET', KEYS[3], 'meta', ARGV[7], 'status', 'open')
redis.call('EXPIRE', KEYS[3], ARGV[8])
redis.call('ZADD', KEYS[1], ARGV[5], ARGV[9])
if ARGV[10] ~= '' then redis.call('SET', KEYS[4], ARGV[10], 'EX', ARGV[8]) end
return {'opened'}
"""
)


def _expired_result(settings: Settings) -> str:
    return json.dumps(
        {
            "score": None,
            "stage2": None,
            "provider": None,
            "model": None,
            "prompt_version": None,
            "error": f"stream expired after {settings.stream_idle_s} s without an append (ALVA_STREAM_IDLE_S); "
            "its frames were deleted: open a new stream and send the episode again",
            "finished_at": utcnow(),
        }
    )


def _sweep_args(keys: Keys, settings: Settings, now: float) -> tuple[list[str], list]:
    return (
        [keys.open_streams, keys.final_stats],
        [keys.prefix, now - settings.stream_idle_s, SWEEP_BATCH, _expired_result(settings)],
    )


def expire_idle(redis: Redis, settings: Settings, aid: str, now: float) -> int:
    """Expire `aid` if it has been idle past ALVA_STREAM_IDLE_S, and a batch of the oldest idle
    streams ("" for none in particular); returns how many expired."""
    keys, args = _sweep_args(Keys(settings.key_prefix), settings, now)
    return redis.eval(EXPIRE_IDLE, len(keys), *keys, *args, aid)


def open_stream_record(
    redis: Redis, settings: Settings, meta: dict, now: float, idempotency_key: str | None, first_response: str
) -> tuple[str, bytes | None]:
    """Sweep idle streams, then create an open record unless ALVA_MAX_OPEN_STREAMS are open.

    Returns ("opened", None), ("full", the oldest stream's last-append time) or, when
    `idempotency_key` already holds a first answer, ("replay", that answer); `first_response` is
    stored under `idempotency_key` when the stream opens."""
    keys = Keys(settings.key_prefix)
    aid = meta["id"]
    sweep_keys, sweep_args = _sweep_args(keys, settings, now)
    script_keys = [*sweep_keys, keys.assessment(aid), idempotency_key or keys.assessment(aid)]
    answer = redis.eval(
        OPEN_STREAM,
        len(script_keys),
        *script_keys,
        *sweep_args,
        now,
        settings.max_open_streams,
        json.dumps(meta),
        settings.data_ttl_s,
        aid,
        first_response if idempotency_key else "",
    )
    return answer[0].decode(), answer[1] if len(answer) > 1 else None


@dataclass(frozen=True)
class StreamRecord:
    """An assessment as an append or a close sees it (read under WATCH)."""

    meta: dict
    status: str
    expired_error: str | None  # set when the stream expired idle: why


def watch_stream(pipe, keys: Keys, aid: str) -> StreamRecord | None:
    """WATCH the assessment's record on `pipe` and read it; None when there is none."""
    pipe.watch(keys.assessment(aid))
    record = pipe.hgetall(keys.assessment(aid))
    if not record:
        return None
    expired = json.loads(record[b"result"])["error"] if record.get(b"expired") else None
    return StreamRecord(json.loads(record[b"meta"]), record[b"status"].decode(), expired)


def write_append(
    pipe, redis: Redis, settings: Settings, meta: dict, encoded: list[bytes], ready: list[Segment], now: float
) -> None:
    """Queue on a MULTI pipeline: the new frames, the grown meta, and the jobs of newly full segments."""
    keys, aid = Keys(settings.key_prefix), meta["id"]
    stage1, _ = queues(redis, settings)
    pipe.rpush(keys.frames(aid), *encoded)
    pipe.hset(keys.assessment(aid), "meta", json.dumps(meta))
    for key in (keys.assessment(aid), keys.frames(aid)):
        pipe.expire(key, settings.data_ttl_s)
    pipe.zadd(keys.open_streams, {aid: now}, xx=True)  # its last activity
    enqueue_new_jobs(pipe, stage1, [stage1_job(redis, settings, aid, segment, _one_stage(meta)) for segment in ready])


def write_close(pipe, redis: Redis, settings: Settings, meta: dict, rest: list[Segment]) -> None:
    """Queue on a MULTI pipeline: the stream closed (running), its last segments' jobs and Stage 2,
    deferred on those brand-new last segments so it cannot be missed."""
    keys, aid = Keys(settings.key_prefix), meta["id"]
    stage1, stage2 = queues(redis, settings)
    pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": "running"})
    pipe.zrem(keys.open_streams, aid)
    one_stage = _one_stage(meta)
    defer_on_new_parents(pipe, stage2_job(redis, settings, aid, len(meta["segments"]), one_stage), stage2)
    enqueue_new_jobs(pipe, stage1, [stage1_job(redis, settings, aid, segment, one_stage) for segment in rest])


# --- assessments: written by the workers --------------------------------------------------------

# queued -> running (with the VLM that serves it), never back from a final status. Both kinds of record.
MARK_RUNNING = """
if redis.call('HGET', KEYS[1], 'status') == 'queued' then
  redis.call('HSET', KEYS[1], 'status', 'running', 'provider', ARGV[1], 'model', ARGV[2], 'prompt_version', ARGV[3])
end
"""

# Writes a final status once: a job run again (its worker died after finishing), or a late failure
# callback, changes nothing. KEYS[1] the record, KEYS[2] its channel, KEYS[3] (assessments only)
# the final-status counts.
FINALIZE = """
local status = redis.call('HGET', KEYS[1], 'status')
if status == 'done' or status == 'invalid' or status == 'failed' then return 0 end
redis.call('HSET', KEYS[1], 'status', ARGV[1], 'result', ARGV[2])
if #KEYS == 3 then redis.call('HINCRBY', KEYS[3], ARGV[1], 1) end
redis.call('PUBLISH', KEYS[2], ARGV[1])
return 1
"""

# A comparison handed back by its worker (cold stop) waits in the queue again: running -> queued.
HAND_BACK = """
if redis.call('HGET', KEYS[1], 'status') == 'running' then redis.call('HSET', KEYS[1], 'status', 'queued') end
"""


# A Stage-1 job's start in one round trip: the record's meta, queued -> running (as MARK_RUNNING),
# the segment running, and the segment's frames. KEYS[1] the record, KEYS[2] the segment,
# KEYS[3] the frames; ARGV[1] the segment index, ARGV[2..4] provider, model, prompt version,
# ARGV[5] now, ARGV[6] the composite's image format, ARGV[7] the data TTL.
# Returns false without the record (nothing written), else {meta, frames} (frames empty when gone).
START_SEGMENT = """
local meta = redis.call('HGET', KEYS[1], 'meta')
if not meta then return false end
local decoded = cjson.decode(meta)
if redis.call('HGET', KEYS[1], 'status') == 'queued' then
  local variant = decoded['options']['prompt_variant'] or ARGV[8]
  local version = cjson.decode(ARGV[4])[variant] or ''
  redis.call('HSET', KEYS[1], 'status', 'running', 'provider', ARGV[2], 'model', ARGV[3], 'prompt_version', version)
end
redis.call('HSET', KEYS[2], 'status', 'running', 'started_at', ARGV[5], 'image_format', ARGV[6])
redis.call('EXPIRE', KEYS[2], ARGV[7])
local segment = decoded['segments'][tonumber(ARGV[1]) + 1]
if not segment then return {meta, {}} end
return {meta, redis.call('LRANGE', KEYS[3], segment[1], segment[2])}
"""


def start_segment(
    redis: Redis,
    keys: Keys,
    aid: str,
    index: int,
    vlm_label: tuple[str, str, dict[str, str]],
    image_format: str,
    ttl: int,
) -> tuple[dict, list[bytes]] | None:
    """Start segment `index`'s Stage-1 job in one round trip: mark the assessment running (with
    `vlm_label`: provider, model, and the prompt version of each variant, of which the script
    records the one the assessment's options name) and the segment running, and read the meta and
    the segment's encoded frames (empty when they are gone). None when there is no assessment."""
    provider, model, versions = vlm_label
    answer = redis.eval(
        START_SEGMENT,
        3,
        keys.assessment(aid),
        keys.segment(aid, index),
        keys.frames(aid),
        index,
        provider,
        model,
        json.dumps(versions),
        utcnow(),
        image_format,
        ttl,
        DEFAULT_VARIANT,
    )
    if not answer:
        return None
    meta, frames = answer
    return json.loads(meta), list(frames)


@dataclass(frozen=True)
class SegmentOutcome:
    """What Stage 2 reads of one segment's record: its status, summary and failure reason."""

    status: str | None
    summary: str | None
    error: str | None


def read_segment_outcomes(redis: Redis, keys: Keys, aid: str, num_segments: int) -> list[SegmentOutcome]:
    """Every segment's status, summary and error, in one round trip (Stage 2's input)."""
    with redis.pipeline(transaction=False) as pipe:
        for k in range(num_segments):
            pipe.hmget(keys.segment(aid, k), "status", "summary", "error")
        return [SegmentOutcome(_text(st), _text(su), _text(e)) for st, su, e in pipe.execute()]


def store_composite(redis: Redis, keys: Keys, aid: str, index: int, image: bytes, ttl: int, frames_shown: int) -> None:
    """Keep segment `index`'s composite exactly as sent to the VLM (GET .../segments/{k}/image), and
    its size and frame count on the segment (what `frame_selection` saves, measured per segment)."""
    pipe = redis.pipeline()
    pipe.set(keys.image(aid, index), image, ex=ttl)
    pipe.hset(keys.segment(aid, index), mapping={"image_bytes": len(image), "frames_shown": frames_shown})
    pipe.execute()


def segment_done(redis: Redis, keys: Keys, aid: str, index: int, summary: str, latency_s: float, cached: bool) -> None:
    redis.hset(
        keys.segment(aid, index),
        mapping={
            "status": "done",
            "summary": summary,
            "latency_s": latency_s,
            "cached": int(cached),
            "finished_at": utcnow(),
        },
    )


def segment_composed(redis: Redis, keys: Keys, aid: str, index: int) -> None:
    """A one-stage segment is done once its composite is stored: no VLM call, no summary."""
    redis.hset(keys.segment(aid, index), mapping={"status": "done", "cached": 0, "finished_at": utcnow()})


def read_composites(redis: Redis, keys: Keys, aid: str, num_segments: int) -> list[bytes | None]:
    """Every segment's stored composite, in order (None where one is missing)."""
    return cast("list[bytes | None]", redis.mget([keys.image(aid, k) for k in range(num_segments)]))


def read_prefix_scores(redis: Redis, keys: Keys, aid: str) -> dict[int, dict]:
    """The prefix scores stored so far: prefix length k → {"score", "response"}."""
    return {int(_str(k)): json.loads(v) for k, v in redis.hgetall(keys.progress(aid)).items()}


def claim_prefix(redis: Redis, keys: Keys, aid: str, k: int, owner: str, lease_s: int) -> bool:
    """Take the right to score prefix k for `lease_s` s; False when it is stored, or another owner
    holds it. `owner` is the RQ job's id, so a re-run of the same job (its worker died) takes its
    own claim back at once instead of waiting for the lease."""
    if redis.hexists(keys.progress(aid), str(k)):
        return False
    key = keys.progress_claim(aid, k)
    if redis.set(key, owner, nx=True, ex=lease_s):
        return True
    return _text(redis.get(key)) == owner


def release_prefix_claim(redis: Redis, keys: Keys, aid: str, k: int) -> None:
    """Give up a claim (its call failed), so Stage 2 scores the prefix itself."""
    redis.delete(keys.progress_claim(aid, k))


def store_prefix_score(redis: Redis, keys: Keys, aid: str, k: int, entry: dict, ttl: int) -> dict:
    """Write prefix k's score once; returns the stored entry (the first writer's, if any came before)."""
    with redis.pipeline(transaction=True) as pipe:
        pipe.hsetnx(keys.progress(aid), str(k), json.dumps(entry))
        pipe.hget(keys.progress(aid), str(k))
        pipe.expire(keys.progress(aid), ttl)
        pipe.delete(keys.progress_claim(aid, k))
        _, stored, _, _ = pipe.execute()
    return json.loads(stored)


def segment_error(redis: Redis, keys: Keys, aid: str, index: int) -> str | None:
    """Why segment `index` failed, if its failure callback recorded it."""
    return _text(redis.hget(keys.segment(aid, index), "error"))


def segment_handed_back(redis: Redis, keys: Keys, aid: str, index: int, ttl: int) -> None:
    """The segment's job goes back to the queue (its worker died or was stopped)."""
    redis.hset(keys.segment(aid, index), "status", "queued")
    redis.expire(keys.segment(aid, index), ttl)  # it may not have existed before


def segment_failed(redis: Redis, keys: Keys, aid: str, index: int, error: str, ttl: int) -> None:
    redis.hset(keys.segment(aid, index), mapping={"status": "failed", "error": error})
    redis.expire(keys.segment(aid, index), ttl)  # it may not have existed before


def _final_result(
    defaults: dict, fields: dict, provider: str | None, model: str | None, prompt_version: str | None
) -> dict:
    return {
        **defaults,
        **fields,
        "provider": provider,
        "model": model,
        "prompt_version": prompt_version,
        "finished_at": utcnow(),
    }


def finalize_assessment(
    redis: Redis,
    keys: Keys,
    aid: str,
    status: str,
    *,
    provider: str | None,
    model: str | None,
    prompt_version: str | None,
    **fields,
) -> tuple[dict, bool]:
    """Write the final status and `result` (score, stage2, error) once, count it, and wake whoever
    waits on it. Returns (the result, whether this call wrote it: False if already final)."""
    result = _final_result({"score": None, "stage2": None, "error": None}, fields, provider, model, prompt_version)
    wrote = redis.eval(
        FINALIZE, 3, keys.assessment(aid), keys.done_channel(aid), keys.final_stats, status, json.dumps(result)
    )
    return result, bool(wrote)


# --- comparisons -----------------------------------------------------------------------------------


def new_comparison_meta(cid: str, a: str, b: str, instruction: str, metadata: Any) -> dict:
    return {"id": cid, "a": a, "b": b, "instruction": instruction, "metadata": metadata, "created_at": utcnow()}


def write_comparison(pipe, redis: Redis, settings: Settings, meta: dict) -> None:
    """Queue on a MULTI pipeline: the comparison's record and its job (on the Stage-2 queue)."""
    keys, cid = Keys(settings.key_prefix), meta["id"]
    _, stage2 = queues(redis, settings)
    pipe.hset(keys.comparison(cid), mapping={"meta": json.dumps(meta), "status": "queued"})
    pipe.expire(keys.comparison(cid), settings.data_ttl_s)
    enqueue_new_jobs(pipe, stage2, [compare_job(redis, settings, cid, meta["a"], meta["b"])])


def read_comparison_meta(redis: Redis, keys: Keys, cid: str) -> dict | None:
    raw = redis.hget(keys.comparison(cid), "meta")
    return None if raw is None else json.loads(raw)


def read_summaries(redis: Redis, keys: Keys, aid: str) -> tuple[dict, list[tuple[int, int, str]]]:
    """An assessment's meta and its ordered segment summaries; LookupError if any is missing."""
    meta = read_meta(redis, keys, aid)
    if meta is None:
        raise LookupError(f"assessment {aid} is gone from Redis (expired or deleted)")
    segments = []
    for k, (start, end) in enumerate(meta["segments"]):
        summary = redis.hget(keys.segment(aid, k), "summary")
        if summary is None:
            raise LookupError(f"assessment {aid}: segment {k} has no summary")
        segments.append((start, end, _str(summary)))
    return meta, segments


def read_prefix_summaries(redis: Redis, keys: Keys, meta: dict, k: int) -> list[tuple[int, int, str]]:
    """The ordered (frame_start, frame_end, summary) of an assessment's first k segments; LookupError
    if one has no summary."""
    aid, segments = meta["id"], []
    for index, (start, end) in enumerate(meta["segments"][:k]):
        summary = redis.hget(keys.segment(aid, index), "summary")
        if summary is None:
            raise LookupError(f"assessment {aid}: segment {index} has no summary")
        segments.append((start, end, _str(summary)))
    return segments


def mark_comparison_running(redis: Redis, keys: Keys, cid: str, provider: str, model: str, prompt_version: str) -> None:
    redis.eval(MARK_RUNNING, 1, keys.comparison(cid), provider, model, prompt_version)


def comparison_handed_back(redis: Redis, keys: Keys, cid: str) -> None:
    """The comparison's job goes back to the queue (its worker was stopped or died): queued again."""
    redis.eval(HAND_BACK, 1, keys.comparison(cid))


def finalize_comparison(
    redis: Redis,
    keys: Keys,
    cid: str,
    status: str,
    *,
    provider: str | None,
    model: str | None,
    prompt_version: str | None,
    **fields,
) -> tuple[dict, bool]:
    """Write the final status and `result` (preferred, response, latency_s, error) once, and wake
    whoever waits on it. Returns (the result, whether this call wrote it)."""
    defaults = {"preferred": None, "response": None, "latency_s": None, "error": None}
    result = _final_result(defaults, fields, provider, model, prompt_version)
    wrote = redis.eval(FINALIZE, 2, keys.comparison(cid), keys.comparison_done_channel(cid), status, json.dumps(result))
    return result, bool(wrote)


async def load_comparison(async_redis, keys: Keys, cid: str) -> dict | None:
    """The public JSON of a comparison (GET /compare/{id}), or None when there is none."""
    record = await async_redis.hgetall(keys.comparison(cid))
    return assemble_comparison(record) if record else None


def assemble_comparison(record: dict) -> dict:
    """The public JSON of a comparison (the GET /compare/{id} body) from its raw Redis hash."""
    text = _decode_hash(record)
    meta = json.loads(text["meta"])
    result = json.loads(text["result"]) if text.get("result") else {}
    status = text.get("status", "queued")
    return {
        "id": meta["id"],
        "status": status,
        "preferred": result.get("preferred") if status == "done" else None,
        "a": meta["a"],
        "b": meta["b"],
        "response": result.get("response"),
        "latency_s": result.get("latency_s"),
        "error": result.get("error"),
        "provider": result.get("provider") or text.get("provider"),
        "model": result.get("model") or text.get("model"),
        "prompt_version": result.get("prompt_version") or text.get("prompt_version"),
        "instruction": meta["instruction"],
        "metadata": meta.get("metadata"),
        "created_at": meta["created_at"],
        "finished_at": result.get("finished_at"),
    }


# --- workers' VLMs (for /readyz) -------------------------------------------------------------------


def register_worker_vlm(redis: Redis, keys: Keys, worker_name: str, label: str) -> None:
    redis.hset(keys.worker_vlms, worker_name, label)


def unregister_worker_vlm(redis: Redis, keys: Keys, worker_name: str) -> None:
    redis.hdel(keys.worker_vlms, worker_name)


def worker_vlms(redis: Redis, keys: Keys, live: set[str]) -> list[str]:
    """The distinct "provider:model" of the workers named in `live`."""
    return sorted({_str(v) for name, v in redis.hgetall(keys.worker_vlms).items() if _str(name) in live})

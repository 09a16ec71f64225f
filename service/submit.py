"""Creating an assessment: frames and record written, and all its jobs enqueued, in one transaction.

One Stage-1 job per segment and one Stage-2 job that depends on all of them (allow_failure, so a
failed segment ends the assessment as `failed`). Everything goes into a single MULTI/EXEC: if
Redis is unreachable, nothing is written; once EXEC succeeds, nothing accepted can be lost.

Every key this writes expires after ALVA_DATA_TTL_S, RQ's own per-job keys included: the jobs
carry it as their `ttl` (a job still queued then is dropped with its assessment), and the
deferred Stage-2 job's hash and the dependency sets RQ keeps for it (`rq:job:<id>:dependents`,
`rq:job:<id>:dependencies`) are given it here, since RQ creates them without one.

A request with an `Idempotency-Key` header is created once: the key's first response is stored,
in the same transaction as the record, and returned again for a retry with the same key.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

from redis import Redis
from redis.exceptions import RedisError, WatchError
from rq import Queue, Retry
from rq.callbacks import Callback
from rq.job import Dependency, Job, JobStatus
from rq.serializers import JSONSerializer

from alva.segments import Segment, split_segments
from alva.settings import Settings
from alva.store import Keys, utcnow
from service.errors import IdempotencyMismatch, InvalidTrajectory, QueueUnavailable
from service.trajectory import Options, Trajectory

# Jobs are named by import path, so the API never imports the workers' code (or torch).
STAGE1_FUNC = "worker.jobs.summarise_segment"
STAGE2_FUNC = "worker.jobs.score_assessment"
STAGE1_FAILURE = "worker.jobs.on_segment_failure"
STAGE2_FAILURE = "worker.jobs.on_stage2_failure"


def _job_args(redis: Redis, settings: Settings) -> dict:
    ttl = settings.data_ttl_s
    return dict(
        connection=redis,
        serializer=JSONSerializer,
        timeout=settings.job_timeout_s,
        ttl=ttl,  # most time queued: the assessment's record is gone after it anyway
        result_ttl=ttl,
        failure_ttl=ttl,
        # Re-runs a job whose worker died or handed it back; the failure callbacks cancel the
        # retry for any other error, so a VLM that keeps failing is not asked again.
        retry=Retry(max=settings.job_retries) if settings.job_retries else None,
    )


def stage1_job(redis: Redis, settings: Settings, aid: str, segment: Segment) -> Job:
    keys = Keys(settings.key_prefix)
    return Job.create(
        STAGE1_FUNC,
        args=[aid, segment.index],
        id=keys.stage1_job_id(aid, segment.index),
        description=f"stage 1 of {aid}: segment {segment.index} (frames {segment.frame_start}-{segment.frame_end})",
        on_failure=Callback(STAGE1_FAILURE),
        **_job_args(redis, settings),
    )


def stage2_job(redis: Redis, settings: Settings, aid: str, num_segments: int) -> Job:
    keys = Keys(settings.key_prefix)
    stage1_ids = [keys.stage1_job_id(aid, k) for k in range(num_segments)]
    return Job.create(
        STAGE2_FUNC,
        args=[aid, stage1_ids],
        id=keys.stage2_job_id(aid),
        description=f"stage 2 of {aid}: score {num_segments} summaries",
        depends_on=Dependency(jobs=stage1_ids, allow_failure=True),
        on_failure=Callback(STAGE2_FAILURE),
        origin=keys.stage2_queue,
        **_job_args(redis, settings),
    )


def queues(redis: Redis, settings: Settings) -> tuple[Queue, Queue]:
    keys = Keys(settings.key_prefix)
    return tuple(Queue(name, connection=redis, serializer=JSONSerializer) for name in (keys.stage1_queue, keys.stage2_queue))


def defer_on_new_parents(pipe, job: Job, queue: Queue) -> None:
    """Register `job` as deferred on parents created in this same transaction.

    The parents cannot have run yet, which is what RQ's setup_dependencies would find out with
    WATCH; doing it by hand keeps the whole write in one MULTI/EXEC.
    """
    job.set_status(JobStatus.DEFERRED, pipeline=pipe)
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


@contextmanager
def queue_errors():
    """Redis unreachable: a 503 that says nothing was stored."""
    try:
        yield
    except RedisError as exc:
        raise QueueUnavailable(
            f"the queue (Redis) cannot be reached ({exc.__class__.__name__}); nothing was stored, retry later"
        ) from None


IDEMPOTENCY_HEADER = "Idempotency-Key"
MAX_IDEMPOTENCY_KEY_CHARS = 255


@dataclass(frozen=True)
class Idempotency:
    """A request's `Idempotency-Key`: the Redis key its first response is kept under, and a
    fingerprint of what the request asks for (its parsed content, not its bytes: a multipart
    retry has a new boundary)."""

    redis_key: str
    fingerprint: str

    @classmethod
    def of(cls, header: str | None, settings: Settings, kind: str, *parts: bytes | str) -> Idempotency | None:
        """None without the header; 422 for a header that is not 1 to 255 printable ASCII characters."""
        if header is None:
            return None
        if not 0 < len(header) <= MAX_IDEMPOTENCY_KEY_CHARS or not (header.isascii() and header.isprintable()):
            raise InvalidTrajectory(
                f"{IDEMPOTENCY_HEADER}: send 1 to {MAX_IDEMPOTENCY_KEY_CHARS} printable ASCII characters (e.g. a UUID), "
                "the same for every retry of one request"
            )
        digest = hashlib.sha256()
        for part in parts:
            data = part.encode("utf-8", "surrogatepass") if isinstance(part, str) else part
            digest.update(len(data).to_bytes(8, "big") + data)
        key_hash = hashlib.sha256(header.encode()).hexdigest()
        return cls(Keys(settings.key_prefix).idempotency(kind, key_hash), digest.hexdigest())

    def stored(self, response: dict) -> str:
        return json.dumps({"fingerprint": self.fingerprint, "response": response})

    def replay(self, raw: bytes | str) -> dict:
        """The first response, if this request is the same as the first; 422 if not."""
        first = json.loads(raw)
        if first["fingerprint"] != self.fingerprint:
            raise IdempotencyMismatch(
                f"{IDEMPOTENCY_HEADER}: this key was already used for a different request (id {first['response']['id']}); "
                "send a new key for a new request, or the same body to get the first one's answer"
            )
        return first["response"]


def create_once(redis: Redis, settings: Settings, idempotency: Idempotency | None, write: Callable) -> tuple[dict, bool]:
    """Run `write(pipe)` (it queues a creation on a MULTI pipeline and returns the response) in
    one transaction with the idempotency record; returns (response, replayed)."""
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        for _ in range(3):  # a WatchError means a request with this key committed first: replay it
            try:
                if idempotency is not None:
                    pipe.watch(idempotency.redis_key)
                    first = pipe.get(idempotency.redis_key)
                    if first is not None:
                        return idempotency.replay(first), True
                pipe.multi()
                response = write(pipe)
                if idempotency is not None:
                    pipe.set(idempotency.redis_key, idempotency.stored(response), ex=settings.data_ttl_s)
                pipe.execute()
                return response, False
            except WatchError:
                pipe.reset()
    raise QueueUnavailable(f"{IDEMPOTENCY_HEADER}: the key kept changing during this request; retry it")


def new_meta(aid: str, instruction: str, options: Options, frame_size: list[int]) -> dict:
    return {
        "id": aid,
        "instruction": instruction,
        "actions": [],
        "num_frames": 0,
        "frame_size": frame_size,
        "segments": [],
        "options": options.model_dump(exclude={"metadata"}),
        "metadata": options.metadata,
        "created_at": utcnow(),
    }


def create_assessment(redis: Redis, settings: Settings, trajectory: Trajectory,
                      idempotency_key: str | None = None) -> tuple[dict, bool]:
    """Store a checked trajectory and enqueue its jobs; returns (the 202 body, replayed)."""
    aid = uuid.uuid4().hex
    keys = Keys(settings.key_prefix)
    segments = split_segments(len(trajectory.frames), trajectory.options.segment_length)
    first = trajectory.frames[0]
    meta = new_meta(aid, trajectory.instruction, trajectory.options, [first.width, first.height]) | {
        "actions": trajectory.actions,
        "num_frames": len(trajectory.frames),
        "segments": [[s.frame_start, s.frame_end] for s in segments],
    }
    encoded = [frame.encoded for frame in trajectory.frames]
    idempotency = Idempotency.of(
        idempotency_key, settings, "assess", trajectory.instruction, json.dumps(trajectory.actions),
        json.dumps(trajectory.options.model_dump(), sort_keys=True), *encoded,
    )
    ttl = settings.data_ttl_s
    stage1, stage2 = queues(redis, settings)
    stage1_jobs = [stage1_job(redis, settings, aid, s) for s in segments]
    final_job = stage2_job(redis, settings, aid, len(segments))

    def write(pipe) -> dict:
        pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": "queued"})
        pipe.rpush(keys.frames(aid), *encoded)
        pipe.expire(keys.assessment(aid), ttl)
        pipe.expire(keys.frames(aid), ttl)
        defer_on_new_parents(pipe, final_job, stage2)
        for job in stage1_jobs:
            stage1.enqueue_job(job, pipeline=pipe)
        return {
            "id": aid,
            "status": "queued",
            "num_frames": len(trajectory.frames),
            "num_actions": len(trajectory.actions),
            "num_segments": len(segments),
        }

    return create_once(redis, settings, idempotency, write)

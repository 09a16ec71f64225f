"""Creating an assessment: frames and record written, and all its jobs enqueued, in one transaction.

One Stage-1 job per segment and one Stage-2 job that depends on all of them (allow_failure, so a
failed segment ends the assessment as `failed`). Everything goes into a single MULTI/EXEC: if
Redis is unreachable, nothing is written; once EXEC succeeds, nothing accepted can be lost.
"""

from __future__ import annotations

import json
import uuid
from contextlib import contextmanager

from redis import Redis
from redis.exceptions import RedisError
from rq import Queue, Retry
from rq.callbacks import Callback
from rq.job import Dependency, Job, JobStatus
from rq.serializers import JSONSerializer

from alva.segments import Segment, split_segments
from alva.settings import Settings
from alva.store import Keys, utcnow
from service.errors import QueueUnavailable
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


@contextmanager
def queue_errors():
    """Redis unreachable: a 503 that says nothing was stored."""
    try:
        yield
    except RedisError as exc:
        raise QueueUnavailable(
            f"the queue (Redis) cannot be reached ({exc.__class__.__name__}); nothing was stored, retry later"
        ) from None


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


def create_assessment(redis: Redis, settings: Settings, trajectory: Trajectory) -> dict:
    """Store a checked trajectory and enqueue its jobs; returns the 202 body."""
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
    ttl = settings.data_ttl_s
    stage1, stage2 = queues(redis, settings)
    stage1_jobs = [stage1_job(redis, settings, aid, s) for s in segments]
    final_job = stage2_job(redis, settings, aid, len(segments))
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        pipe.multi()
        pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": "queued"})
        pipe.rpush(keys.frames(aid), *encoded)
        pipe.expire(keys.assessment(aid), ttl)
        pipe.expire(keys.frames(aid), ttl)
        defer_on_new_parents(pipe, final_job, stage2)
        for job in stage1_jobs:
            stage1.enqueue_job(job, pipeline=pipe)
        pipe.execute()
    return {
        "id": aid,
        "status": "queued",
        "num_frames": len(trajectory.frames),
        "num_actions": len(trajectory.actions),
        "num_segments": len(segments),
    }

"""Creating an assessment: frames and record written, and all its jobs enqueued, in one transaction.

One Stage-1 job per segment and one Stage-2 job that depends on all of them (allow_failure, so a
failed segment ends the assessment as `failed`). Everything goes into a single MULTI/EXEC: if
Redis is unreachable, nothing is written; once EXEC succeeds, nothing accepted can be lost.
"""

from __future__ import annotations

import json
import uuid

from redis import Redis
from redis.exceptions import RedisError
from rq import Queue, Retry
from rq.callbacks import Callback
from rq.job import Dependency, Job, JobStatus
from rq.serializers import JSONSerializer

from alva.segments import split_segments
from alva.settings import Settings
from alva.store import Keys, utcnow
from service.errors import QueueUnavailable
from service.trajectory import Trajectory, encode_frames

# Jobs are named by import path, so the API never imports the workers' code (or torch).
STAGE1_FUNC = "worker.jobs.summarise_segment"
STAGE2_FUNC = "worker.jobs.score_assessment"
STAGE1_FAILURE = "worker.jobs.on_segment_failure"
STAGE2_FAILURE = "worker.jobs.on_stage2_failure"


def create_assessment(redis: Redis, settings: Settings, trajectory: Trajectory) -> dict:
    """Store a checked trajectory and enqueue its jobs; returns the 202 body."""
    aid = uuid.uuid4().hex
    keys = Keys(settings.key_prefix)
    options = trajectory.options
    segments = split_segments(len(trajectory.frames), options.segment_length)
    height, width = trajectory.frames[0].shape[:2]
    meta = {
        "id": aid,
        "instruction": trajectory.instruction,
        "actions": trajectory.actions,
        "num_frames": len(trajectory.frames),
        "frame_size": [width, height],
        "segments": [[s.frame_start, s.frame_end] for s in segments],
        "options": options.model_dump(exclude={"metadata"}),
        "metadata": options.metadata,
        "created_at": utcnow(),
    }
    encoded = encode_frames(trajectory.frames, settings.frame_format)
    ttl = settings.data_ttl_s
    job_args = dict(
        connection=redis,
        serializer=JSONSerializer,
        timeout=settings.job_timeout_s,
        result_ttl=ttl,
        failure_ttl=ttl,
        # Re-runs a job whose worker died or handed it back; the failure callbacks cancel the
        # retry for any other error, so a VLM that keeps failing is not asked again.
        retry=Retry(max=settings.job_retries) if settings.job_retries else None,
    )
    stage1 = Queue(keys.stage1_queue, connection=redis, serializer=JSONSerializer)
    stage2 = Queue(keys.stage2_queue, connection=redis, serializer=JSONSerializer)
    stage1_jobs = [
        Job.create(
            STAGE1_FUNC,
            args=[aid, s.index],
            id=keys.stage1_job_id(aid, s.index),
            description=f"stage 1 of {aid}: segment {s.index} (frames {s.frame_start}-{s.frame_end})",
            on_failure=Callback(STAGE1_FAILURE),
            **job_args,
        )
        for s in segments
    ]
    stage1_ids = [job.id for job in stage1_jobs]
    stage2_job = Job.create(
        STAGE2_FUNC,
        args=[aid, stage1_ids],
        id=keys.stage2_job_id(aid),
        description=f"stage 2 of {aid}: score {len(segments)} summaries",
        depends_on=Dependency(jobs=stage1_ids, allow_failure=True),
        on_failure=Callback(STAGE2_FAILURE),
        origin=stage2.name,
        **job_args,
    )
    try:
        with redis.pipeline(transaction=True) as pipe:
            pipe.multi()
            pipe.hset(keys.assessment(aid), mapping={"meta": json.dumps(meta), "status": "queued"})
            pipe.rpush(keys.frames(aid), *encoded)
            pipe.expire(keys.assessment(aid), ttl)
            pipe.expire(keys.frames(aid), ttl)
            # Stage 2 is registered as deferred on parents that cannot have run yet (they are
            # created in this very transaction), which is what RQ's setup_dependencies would
            # decide; doing it by hand keeps the whole assessment in one MULTI/EXEC.
            stage2_job.set_status(JobStatus.DEFERRED, pipeline=pipe)
            stage2_job.register_dependency(pipeline=pipe)
            stage2_job.save(pipeline=pipe)
            pipe.sadd(stage2.redis_queues_keys, stage2.key)
            for job in stage1_jobs:
                stage1.enqueue_job(job, pipeline=pipe)
            pipe.execute()
    except RedisError as exc:
        raise QueueUnavailable(
            f"the queue (Redis) cannot be reached ({exc.__class__.__name__}); nothing was stored, retry later"
        ) from None
    return {
        "id": aid,
        "status": "queued",
        "num_frames": len(trajectory.frames),
        "num_actions": len(trajectory.actions),
        "num_segments": len(segments),
    }

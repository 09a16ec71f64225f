"""The one-stage baseline (`options.mode: "one-stage"`): one VLM call sees the whole trajectory.

The paper scores in two stages (a summary per segment, then a text-only score); its Section 5
names a direct one-stage judgement as the missing comparison. Here the job graph keeps its shape
(alva/records.py): each segment's job (`compose_segment`) builds and stores the segment's
composite exactly as Stage 1 would (frame selection included) and makes no VLM call; the job
that depends on them all (`judge_trajectory`) sends every composite, in order, with the
instruction and the whole action log (prompts/one_stage.txt), and reads the answer under the
same strict rule as Stage 2: exactly one of 0, 1, 2, 3, or the assessment is `invalid`.
"""

from __future__ import annotations

import logging

from redis import Redis
from rq.exceptions import NoSuchJobError
from rq.job import Job, JobStatus
from rq.serializers import JSONSerializer

from alva import records
from alva.settings import get_settings
from alva.store import Keys
from prompts import DEFAULT_SCENE, DEFAULT_VARIANT
from worker.cache import cached_answer
from worker.jobs import (
    _context,
    _meta,
    _stage,
    failure_reason,
    finalize,
    require_frames,
    start_segment,
    will_run_again,
)
from worker.prompts import one_stage_parts
from worker.scoring import parse_score
from worker.segment_view import view_segment
from worker.vlm import get_vlm

log = logging.getLogger("alva.worker")


def compose_segment(assessment_id: str, index: int) -> dict:
    """Build and store segment `index`'s composite (no VLM call); returns the frames it left out."""
    settings = get_settings()
    redis, keys, ttl = _context()
    with _stage(redis, keys.prefix, assessment_id, "composite"):
        meta, encoded = start_segment(settings, redis, keys, ttl, assessment_id, index, get_vlm())
        start, end = meta["segments"][index]
        view = view_segment(require_frames(encoded, assessment_id), start, end, meta["options"], settings)
        records.store_composite(redis, keys, assessment_id, index, view.image(settings), ttl, len(view.encoded))
        records.segment_composed(redis, keys, assessment_id, index)
        return {"merged": sorted(view.merged), "frames_shown": len(view.encoded)}


def judge_trajectory(assessment_id: str, compose_job_ids: list[str]) -> dict:
    """The one VLM call over every composite, or `failed` if a segment's composite failed."""
    settings = get_settings()
    redis, keys, _ = _context()
    with _stage(redis, keys.prefix, assessment_id, "one_stage"):
        return _judge(settings, redis, keys, assessment_id, compose_job_ids)


def _judge(settings, redis: Redis, keys: Keys, assessment_id: str, compose_job_ids: list[str]) -> dict:
    meta = _meta(redis, keys, assessment_id)
    options = meta["options"]
    variant = options.get("prompt_variant", DEFAULT_VARIANT)
    vlm = get_vlm()
    segments, failures = [], []
    for k, job_id in enumerate(compose_job_ids):
        try:
            job = Job.fetch(job_id, connection=redis, serializer=JSONSerializer)
            status = job.get_status()
        except NoSuchJobError:
            job, status = None, None
        if job is not None and status == JobStatus.FINISHED:
            result = job.return_value()
            if result is None:
                raise LookupError(f"assessment {assessment_id}: the result of composite job {job_id} is gone")
            start, end = meta["segments"][k]
            segments.append((start, end, frozenset(result["merged"])))
        else:
            reason = records.segment_error(redis, keys, assessment_id, k)
            failures.append(f"segment {k}: {reason or f'composite job ended {status}'}")
    if failures:
        error = "Stage 1 (composites) failed: " + "; ".join(failures)
        return finalize(redis, keys, assessment_id, "failed", vlm=vlm, variant=variant, error=error)
    composites = records.read_composites(redis, keys, assessment_id, len(segments))
    missing = [k for k, image in enumerate(composites) if image is None]
    if missing:
        raise LookupError(f"assessment {assessment_id}: the composites of segments {missing} are gone from Redis")
    images = [image for image in composites if image is not None]
    prompt = one_stage_parts(
        meta["instruction"],
        segments,
        meta["actions"],
        use_actions=options["use_actions"],
        use_timesteps=options["use_timesteps"],
        scene_name=options.get("scene", DEFAULT_SCENE),
        variant=variant,
    )
    response, latency, cached, _ = cached_answer(
        redis,
        keys.prefix,
        vlm,
        "one_stage",
        prompt,
        images,  # the composites are built deterministically from what decides them: they key the cache
        lambda: images,
        settings.vlm_max_tokens_stage2,
        options.get("cache", True),
        cacheable=lambda answer: parse_score(answer) is not None,  # an invalid answer is never frozen
    )
    answer = {"response": response, "latency_s": latency, "cached": cached}
    score = parse_score(response)
    if score is None:
        error = "invalid evaluator output: the one-stage call answered something other than exactly one of 0, 1, 2, 3"
        return finalize(redis, keys, assessment_id, "invalid", vlm=vlm, variant=variant, stage2=answer, error=error)
    return finalize(redis, keys, assessment_id, "done", vlm=vlm, variant=variant, stage2=answer, score=score)


def on_one_stage_failure(job: Job, connection: Redis, exc_type, exc_value, traceback) -> None:
    """Failure callback of the one-stage call: a worker that died keeps its retry; else `failed`."""
    aid = job.args[0]
    if will_run_again(job, exc_type):
        log.warning("one-stage call of %s: %s; it goes back to the queue", aid, failure_reason(exc_type, exc_value))
        return
    try:
        vlm = get_vlm()
    except Exception:  # the provider itself may be what failed to load
        vlm = None
    keys = Keys(get_settings().key_prefix)
    finalize(
        connection, keys, aid, "failed", vlm=vlm, error="one-stage call failed: " + failure_reason(exc_type, exc_value)
    )

"""The RQ jobs: Stage 1 (one per segment) and Stage 2 (fanned in over all of them).

Job arguments are ids and plain JSON (RQ's JSON serializer); frames are read from Redis.
A job that raises is failed by RQ; its failure callback records why, so the assessment ends
`failed` with the reason instead of staying `running`.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager

from redis import Redis
from rq import get_current_job
from rq.exceptions import AbandonedJobError, NoSuchJobError
from rq.job import Job
from rq.serializers import JSONSerializer

from alva import records
from alva.logs import current_assessment
from alva.settings import get_settings
from alva.shared_metrics import STAGE_DURATION, SharedMetrics
from alva.store import Keys
from prompts import DEFAULT_SCENE, DEFAULT_VARIANT, PROMPT_VARIANTS
from worker import stage2_options
from worker.cache import cached_answer
from worker.classes import JobHandedBack
from worker.prompts import prompt_version, stage1_parts, stage2_prompt
from worker.scoring import parse_score
from worker.segment_view import view_segment
from worker.vlm import get_vlm

log = logging.getLogger("alva.worker")


@contextmanager
def _stage(redis: Redis, prefix: str, aid: str, stage: str):
    """Tags the job's log lines with the assessment id, and times the stage."""
    token = current_assessment.set(aid)
    began = time.perf_counter()
    try:
        yield
    finally:
        SharedMetrics(redis, prefix).observe(STAGE_DURATION, time.perf_counter() - began, stage=stage)
        current_assessment.reset(token)


def current_connection() -> Redis:
    """The Redis of the RQ job that is running (the job functions run only inside one)."""
    job = get_current_job()
    if job is None:
        raise RuntimeError("no current RQ job: this function runs only as an RQ job, in a worker")
    return job.connection


def _context() -> tuple[Redis, Keys, int]:
    settings = get_settings()
    return current_connection(), Keys(settings.key_prefix), settings.data_ttl_s


def _meta(redis: Redis, keys: Keys, aid: str) -> dict:
    meta = records.read_meta(redis, keys, aid)
    if meta is None:
        raise LookupError(f"assessment {aid} is gone from Redis (expired or deleted)")
    return meta


def summarise_segment(assessment_id: str, index: int) -> dict:
    """Stage 1: build segment `index`'s composite, ask the VLM how the scene changed."""
    settings = get_settings()
    redis, keys, ttl = _context()
    with _stage(redis, keys.prefix, assessment_id, "stage1"):
        return _summarise(settings, redis, keys, ttl, assessment_id, index)


def _summarise(settings, redis: Redis, keys: Keys, ttl: int, assessment_id: str, index: int) -> dict:
    vlm = get_vlm()
    meta, encoded = start_segment(settings, redis, keys, ttl, assessment_id, index, vlm)
    start, end = meta["segments"][index]
    options = meta["options"]
    variant = options.get("prompt_variant", DEFAULT_VARIANT)
    view = view_segment(require_frames(encoded, assessment_id), start, end, options, settings)

    def composite() -> list[bytes]:  # on a cache miss only; stored at once, for debugging a slow call
        image = view.image(settings)
        records.store_composite(redis, keys, assessment_id, index, image, ttl, len(view.encoded))
        return [image]

    prompt = stage1_parts(
        meta["instruction"],
        meta["actions"][start:end],
        start,
        end,
        index,
        use_actions=options["use_actions"],
        use_timesteps=options["use_timesteps"],
        scene_name=options.get("scene", DEFAULT_SCENE),  # records from before the option: the default
        variant=variant,
        merged=view.merged,
    )
    summary, latency, cached, image = cached_answer(
        redis,
        keys.prefix,
        vlm,
        "stage1",
        prompt,
        view.content,
        composite,
        settings.vlm_max_tokens_stage1,
        options.get("cache", True),
    )
    if cached and image is not None:  # a Stage-1 cache hit always has its image (see cached_answer)
        records.store_composite(redis, keys, assessment_id, index, image, ttl, len(view.encoded))
    records.segment_done(redis, keys, assessment_id, index, summary, latency, cached)
    stage2_options.after_segment(redis, keys, assessment_id, meta, vlm)  # a stream's `progress`, as segments complete
    log.info(
        "segment %d (frames %d-%d) summarised in %.2f s%s", index, start, end, latency, " (cached)" if cached else ""
    )
    return {"summary": summary, "latency_s": latency, "cached": cached}


def start_segment(settings, redis: Redis, keys: Keys, ttl: int, aid: str, index: int, vlm) -> tuple[dict, list[bytes]]:
    """Mark the assessment and segment `index` running, and read the meta and the segment's frames
    (one round trip: records.start_segment); LookupError when the assessment is gone."""
    label = (vlm.provider, vlm.model, {variant: prompt_version(variant) for variant in PROMPT_VARIANTS})
    started = records.start_segment(redis, keys, aid, index, label, settings.composite_format, ttl)
    if started is None:
        raise LookupError(f"assessment {aid} is gone from Redis (expired or deleted)")
    return started


def require_frames(encoded: list[bytes], aid: str) -> list[bytes]:
    """A segment's stored frames; LookupError when they are gone."""
    if not encoded:
        raise LookupError(f"assessment {aid}: its frames are gone (an expired stream, or expired data)")
    return encoded


def score_assessment(assessment_id: str, stage1_job_ids: list[str]) -> dict:
    """Stage 2: score the ordered summaries, or end the assessment `failed` if a segment failed."""
    settings = get_settings()
    redis, keys, _ = _context()
    with _stage(redis, keys.prefix, assessment_id, "stage2"):
        return _score(settings, redis, keys, assessment_id, stage1_job_ids)


def _score(settings, redis: Redis, keys: Keys, assessment_id: str, stage1_job_ids: list[str]) -> dict:
    meta = _meta(redis, keys, assessment_id)
    vlm = get_vlm()
    summaries, failures = [], []
    # The segments' own records, in one round trip: a segment is `done` with its summary exactly
    # when its job finished (segment_done is the job's last write). RQ's job records (three reads
    # a segment) are read only to name how a segment without a recorded error ended.
    outcomes = records.read_segment_outcomes(redis, keys, assessment_id, len(stage1_job_ids))
    for k, (job_id, outcome) in enumerate(zip(stage1_job_ids, outcomes, strict=True)):
        if outcome.status == "done" and outcome.summary is not None:
            start, end = meta["segments"][k]
            summaries.append((start, end, outcome.summary))
        else:
            failures.append(f"segment {k}: {outcome.error or f'Stage-1 job ended {_job_status(redis, job_id)}'}")
    options = meta["options"]
    variant = options.get("prompt_variant", DEFAULT_VARIANT)
    if failures:
        error = "Stage 1 failed: " + "; ".join(failures)
        return finalize(redis, keys, assessment_id, "failed", vlm=vlm, variant=variant, error=error)
    if stage2_options.requested(options):  # samples, distribution, progress, explain, influence
        final_status, fields = stage2_options.score(settings, redis, keys, meta, summaries, vlm)
        return finalize(redis, keys, assessment_id, final_status, vlm=vlm, variant=variant, **fields)
    prompt = stage2_prompt(
        meta["instruction"], summaries, options["use_timesteps"], options.get("scene", DEFAULT_SCENE), variant
    )
    response, latency, cached, _ = cached_answer(
        redis,
        keys.prefix,
        vlm,
        "stage2",
        prompt,
        [],
        lambda: [],
        settings.vlm_max_tokens_stage2,
        meta["options"].get("cache", True),
        cacheable=lambda answer: parse_score(answer) is not None,  # an invalid answer is never frozen
    )
    stage2 = {"response": response, "latency_s": latency, "cached": cached}
    score = parse_score(response)
    if score is None:
        return finalize(
            redis,
            keys,
            assessment_id,
            "invalid",
            vlm=vlm,
            variant=variant,
            stage2=stage2,
            error="invalid evaluator output: Stage 2 answered something other than exactly one of 0, 1, 2, 3",
        )
    return finalize(redis, keys, assessment_id, "done", vlm=vlm, variant=variant, stage2=stage2, score=score)


def _job_status(redis: Redis, job_id: str) -> str | None:
    try:
        return Job.fetch(job_id, connection=redis, serializer=JSONSerializer).get_status()
    except NoSuchJobError:
        return None


def finalize(redis: Redis, keys: Keys, aid: str, status: str, vlm=None, variant: str | None = None, **result) -> dict:
    """Write the final status and result, count it, and wake whoever waits on it.

    `variant`: the prompt variant whose version the result records (None: read from the record)."""
    if variant is None:
        meta = records.read_meta(redis, keys, aid)
        variant = meta["options"].get("prompt_variant", DEFAULT_VARIANT) if meta else DEFAULT_VARIANT
    result, wrote = records.finalize_assessment(
        redis,
        keys,
        aid,
        status,
        provider=vlm.provider if vlm else None,
        model=vlm.model if vlm else None,
        prompt_version=safe_prompt_version(variant),
        **result,
    )
    if not wrote:
        log.warning("assessment %s was already final; this %s result is dropped", aid, status)
        return {"status": status, **result}
    log.info("assessment %s %s (score %s)", aid, status, result["score"], extra={"error": result["error"]})
    return {"status": status, **result}


def safe_prompt_version(variant: str = DEFAULT_VARIANT) -> str | None:
    try:
        return prompt_version(variant)
    except (OSError, ValueError):  # unreadable templates must not keep an assessment from ending
        return None


def failure_reason(exc_type, exc_value) -> str:
    return f"{getattr(exc_type, '__name__', exc_type)}: {exc_value}"


def will_run_again(job: Job, exc_type) -> bool:
    """A job whose worker died or handed it back keeps its retry; any other failure is final."""
    if exc_type in (AbandonedJobError, JobHandedBack) and job.retries_left:
        return True
    job.retries_left = 0  # RQ reads this right after the callback: no retry of a real failure
    return False


def on_segment_failure(job: Job, connection: Redis, exc_type, exc_value, traceback) -> None:
    """Stage-1 failure callback: record why; Stage 2 (allow_failure) then ends the assessment."""
    aid, index = job.args
    settings = get_settings()
    keys = Keys(settings.key_prefix)
    if will_run_again(job, exc_type):
        log.warning("segment %d of %s: %s; it goes back to the queue", index, aid, failure_reason(exc_type, exc_value))
        records.segment_handed_back(connection, keys, aid, index, settings.data_ttl_s)
    else:
        records.segment_failed(connection, keys, aid, index, failure_reason(exc_type, exc_value), settings.data_ttl_s)


def on_stage2_failure(job: Job, connection: Redis, exc_type, exc_value, traceback) -> None:
    aid = job.args[0]
    if will_run_again(job, exc_type):
        log.warning("stage 2 of %s: %s; it goes back to the queue", aid, failure_reason(exc_type, exc_value))
        return
    settings = get_settings()
    try:
        vlm = get_vlm()
    except Exception:  # the provider itself may be what failed to load
        vlm = None
    finalize(
        connection,
        Keys(settings.key_prefix),
        aid,
        "failed",
        vlm=vlm,
        error="Stage 2 failed: " + failure_reason(exc_type, exc_value),
    )

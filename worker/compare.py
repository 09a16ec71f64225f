"""The pairwise-preference job: which of two assessed trajectories made more progress?

`POST /compare {"a": id, "b": id}` enqueues one `compare_pair(comparison_id)` job on the Stage-2
queue (text only, so it is taken before Stage-1 work). The job reuses both assessments' Stage-1
summaries from Redis, fills `prompts/stage2_compare.txt` (Ψ_P, built in worker/prompts.py), makes
one text-only VLM call and applies the strict rule: the answer is valid only if, stripped, it is
exactly `A` or `B`; anything else makes the comparison `invalid` (never turned into a preference).

The record (queued → running → done | invalid | failed) is alva/records.py's. The job has the
assessments' `Retry`: a comparison whose worker is stopped cold or dies goes back to the queue
(`queued` again) and runs again; any other failure ends it `failed`.
"""

from __future__ import annotations

import logging
import time

from redis import Redis
from rq.job import Job

from alva import records
from alva.settings import get_settings
from alva.store import Keys
from prompts import DEFAULT_SCENE
from worker.jobs import current_connection, failure_reason, safe_prompt_version, will_run_again
from worker.prompts import compare_prompt, prompt_version
from worker.vlm import get_vlm

log = logging.getLogger("alva.worker")
PREFERENCES = {"A": "a", "B": "b"}


def parse_preference(response: str) -> str | None:
    """`a` or `b`, or None for an invalid answer: the whole stripped answer must be `A` or `B`."""
    return PREFERENCES.get(response.strip())


def compare_pair(comparison_id: str) -> dict:
    """The job: one text-only VLM call over both trajectories' summaries."""
    settings = get_settings()
    redis = current_connection()
    keys = Keys(settings.key_prefix)
    meta = records.read_comparison_meta(redis, keys, comparison_id)
    if meta is None:
        raise LookupError(f"comparison {comparison_id} is gone from Redis (expired or deleted)")
    vlm = get_vlm()
    records.mark_comparison_running(redis, keys, comparison_id, vlm.provider, vlm.model, prompt_version())
    meta_a, segments_a = records.read_summaries(redis, keys, meta["a"])
    _, segments_b = records.read_summaries(redis, keys, meta["b"])
    # POST /compare refuses a pair whose scene or use_timesteps differ, so a's options are b's.
    options = meta_a["options"]
    prompt = compare_prompt(
        meta["instruction"], segments_a, segments_b, options["use_timesteps"], options.get("scene", DEFAULT_SCENE)
    )
    began = time.perf_counter()
    response = vlm.complete(prompt, [], settings.vlm_max_tokens_stage2)
    latency = round(time.perf_counter() - began, 4)
    preferred = parse_preference(response)
    if preferred is None:
        return finalize(
            redis,
            keys,
            comparison_id,
            "invalid",
            vlm=vlm,
            response=response,
            latency_s=latency,
            error="invalid evaluator output: the comparison answered something other than exactly A or B",
        )
    return finalize(
        redis, keys, comparison_id, "done", vlm=vlm, response=response, latency_s=latency, preferred=preferred
    )


def finalize(redis: Redis, keys: Keys, cid: str, status: str, vlm=None, **result) -> dict:
    """Write the final status and result (once), and wake whoever waits on it."""
    result, _ = records.finalize_comparison(
        redis,
        keys,
        cid,
        status,
        provider=vlm.provider if vlm else None,
        model=vlm.model if vlm else None,
        prompt_version=safe_prompt_version(),
        **result,
    )
    return {"status": status, **result}


def on_compare_failure(job: Job, connection: Redis, exc_type, exc_value, traceback) -> None:
    """Failure callback: handed back (worker stopped or died) it runs again; otherwise the
    comparison ends `failed` with the reason instead of staying running."""
    cid = job.args[0]
    keys = Keys(get_settings().key_prefix)
    if will_run_again(job, exc_type):
        log.warning("comparison %s: %s; it goes back to the queue", cid, failure_reason(exc_type, exc_value))
        records.comparison_handed_back(connection, keys, cid)
        return
    try:
        vlm = get_vlm()
    except Exception:  # the provider itself may be what failed to load
        vlm = None
    finalize(
        connection, keys, cid, "failed", vlm=vlm, error="comparison failed: " + failure_reason(exc_type, exc_value)
    )

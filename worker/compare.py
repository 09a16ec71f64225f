"""The pairwise-preference job: which of two assessed trajectories made more progress?

`POST /compare {"a": id, "b": id}` enqueues one `compare_pair(comparison_id)` job on the Stage-2
queue (text only, so it is taken before Stage-1 work). The job reuses both assessments' Stage-1
summaries from Redis, fills `prompts/stage2_compare.txt` (Ψ_P, built in worker/prompts.py), makes
one text-only VLM call and applies the strict rule: the answer is valid only if, stripped, it is
exactly `A` or `B`; anything else makes the comparison `invalid` (never turned into a preference).

Record `{p}:c:{id}` (see alva/store.py): `meta` (id, a, b, instruction, metadata, created_at),
`status` (queued → running → done | invalid | failed) and, once final, `result` (JSON).
"""

from __future__ import annotations

import json
import time

from redis import Redis
from rq import get_current_job
from rq.job import Job

from alva.settings import get_settings
from alva.store import Keys, utcnow
from prompts import DEFAULT_SCENE
from worker.prompts import compare_prompt, prompt_version
from worker.vlm import get_vlm

PREFERENCES = {"A": "a", "B": "b"}

# queued -> running, never back from a final status.
MARK_RUNNING = """
if redis.call('HGET', KEYS[1], 'status') == 'queued' then
  redis.call('HSET', KEYS[1], 'status', 'running', 'provider', ARGV[1], 'model', ARGV[2], 'prompt_version', ARGV[3])
end
"""


def parse_preference(response: str) -> str | None:
    """`a` or `b`, or None for an invalid answer: the whole stripped answer must be `A` or `B`."""
    return PREFERENCES.get(response.strip())


def read_summaries(redis: Redis, keys: Keys, aid: str) -> tuple[dict, list[tuple[int, int, str]]]:
    """An assessment's meta and its ordered segment summaries; LookupError if any is missing."""
    raw = redis.hget(keys.assessment(aid), "meta")
    if raw is None:
        raise LookupError(f"assessment {aid} is gone from Redis (expired or deleted)")
    meta = json.loads(raw)
    segments = []
    for k, (start, end) in enumerate(meta["segments"]):
        summary = redis.hget(keys.segment(aid, k), "summary")
        if summary is None:
            raise LookupError(f"assessment {aid}: segment {k} has no summary")
        segments.append((start, end, summary.decode()))
    return meta, segments


def compare_pair(comparison_id: str) -> dict:
    """The job: one text-only VLM call over both trajectories' summaries."""
    settings = get_settings()
    redis = get_current_job().connection
    keys = Keys(settings.key_prefix)
    raw = redis.hget(keys.comparison(comparison_id), "meta")
    if raw is None:
        raise LookupError(f"comparison {comparison_id} is gone from Redis (expired or deleted)")
    meta = json.loads(raw)
    vlm = get_vlm()
    redis.eval(MARK_RUNNING, 1, keys.comparison(comparison_id), vlm.provider, vlm.model, prompt_version())
    meta_a, segments_a = read_summaries(redis, keys, meta["a"])
    _, segments_b = read_summaries(redis, keys, meta["b"])
    # POST /compare refuses a pair whose scene or use_timesteps differ, so a's options are b's.
    options = meta_a["options"]
    prompt = compare_prompt(meta["instruction"], segments_a, segments_b, options["use_timesteps"], options.get("scene", DEFAULT_SCENE))
    began = time.perf_counter()
    response = vlm.complete(prompt, [], settings.vlm_max_tokens_stage2)
    latency = round(time.perf_counter() - began, 4)
    preferred = parse_preference(response)
    if preferred is None:
        return finalize(
            redis, keys, comparison_id, "invalid", vlm=vlm, response=response, latency_s=latency,
            error="invalid evaluator output: the comparison answered something other than exactly A or B",
        )
    return finalize(redis, keys, comparison_id, "done", vlm=vlm, response=response, latency_s=latency, preferred=preferred)


# Writes a final status once: a job run again, or a late failure callback, changes nothing.
FINALIZE = """
local status = redis.call('HGET', KEYS[1], 'status')
if status == 'done' or status == 'invalid' or status == 'failed' then return 0 end
redis.call('HSET', KEYS[1], 'status', ARGV[1], 'result', ARGV[2])
redis.call('PUBLISH', KEYS[2], ARGV[1])
return 1
"""


def finalize(redis: Redis, keys: Keys, cid: str, status: str, vlm=None, **result) -> dict:
    """Write the final status and result (once), and wake whoever waits on it."""
    try:
        version = prompt_version()
    except OSError:
        version = None
    result = {
        "preferred": None,
        "response": None,
        "latency_s": None,
        "error": None,
        **result,
        "provider": vlm.provider if vlm else None,
        "model": vlm.model if vlm else None,
        "prompt_version": version,
        "finished_at": utcnow(),
    }
    redis.eval(FINALIZE, 2, keys.comparison(cid), keys.comparison_done_channel(cid), status, json.dumps(result))
    return {"status": status, **result}


def on_compare_failure(job: Job, connection: Redis, exc_type, exc_value, traceback) -> None:
    """Failure callback: the comparison ends `failed` with the reason instead of staying running."""
    cid = job.args[0]
    try:
        vlm = get_vlm()
    except Exception:  # the provider itself may be what failed to load
        vlm = None
    reason = f"{getattr(exc_type, '__name__', exc_type)}: {exc_value}"
    finalize(connection, Keys(get_settings().key_prefix), cid, "failed", vlm=vlm, error="comparison failed: " + reason)


"""POST /compare and GET /compare/{id}: pairwise preference between two assessed trajectories.

The preference-based counterpart of the evaluative score: the VLM is given the Stage-1 summaries
of two assessments of the same instruction and asked which made more progress. The summaries are
reused from Redis (no image is sent again); one text-only VLM call per comparison, in one RQ job
on the Stage-2 queue. The answer is valid only if, stripped, it is exactly `A` or `B`.
"""

from __future__ import annotations

import json
import uuid
from typing import Any

from fastapi import APIRouter, Header, Query, Response
from starlette.concurrency import run_in_threadpool

from alva import records
from alva.store import Keys
from service.deps import ID_PATTERN, AsyncRedisDep, KeysDep, RecordId, RedisDep, SettingsDep, WaitersDep
from service.errors import InvalidTrajectory, NotFound, NotReady
from service.schemas import CompareAccepted, CompareIn, ComparisonOut, ErrorOut
from service.submit import IDEMPOTENCY_HEADER, Idempotency, create_once
from service.trajectory import check_metadata
from service.waiters import long_poll

router = APIRouter(tags=["comparisons"])


_POST_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorOut, "description": text}
    for code, text in {
        401: "Missing or wrong API key (when ALVA_API_KEY is set).",
        404: "`a` or `b` names no assessment (never existed, or expired).",
        409: "An assessment's Stage-1 summaries are not all ready (retry later), "
        "or one of its segments failed (never).",
        422: "Malformed body or metadata, `a` equal to `b`, the two assessments have different instructions, "
        "scenes or use_timesteps, or an `Idempotency-Key` already used for another request.",
        503: "The queue (Redis) cannot be reached; nothing was stored.",
    }.items()
}


def _check_summaries(redis, keys: Keys, field: str, aid: str) -> dict:
    """The assessment's meta, once every segment has its summary; 404 / 409 otherwise."""
    if not ID_PATTERN.fullmatch(aid):
        raise NotFound(f"{field}: no assessment with id {aid!r} (ids are 32 hex digits, from POST /assess)")
    progress = records.read_progress(redis, keys, aid)
    if progress is None:
        raise NotFound(f"{field}: no assessment with id {aid!r}: it never existed or has expired (ALVA_DATA_TTL_S)")
    meta, segments = progress.meta, progress.segments
    if meta["options"].get("mode") == records.ONE_STAGE:
        raise InvalidTrajectory(
            f"{field}: assessment {aid} was made with options.mode one-stage, which writes no segment summaries; "
            "compare two assessments made with the default two-stage mode"
        )
    if progress.status == records.OPEN or not meta["segments"]:
        raise NotReady(
            f"{field}: assessment {aid} is an open stream; close it (POST /assess/{aid}/close) "
            "and retry once its segments are summarised"
        )
    failed = [(k, err) for k, (status, err) in enumerate(segments) if status == "failed"]
    if failed:
        k, err = failed[0]
        raise NotReady(
            f"{field}: assessment {aid} has a failed segment ({k}: {err}); its summaries will never be ready, "
            "so it cannot be compared"
        )
    done = sum(status == "done" for status, _ in segments)
    if done < len(segments):
        raise NotReady(
            f"{field}: assessment {aid} has {done} of {len(segments)} segment summaries; retry once "
            f"GET /assess/{aid} shows every segment done (or the assessment final)"
        )
    return meta


@router.post(
    "/compare",
    status_code=202,
    response_model=CompareAccepted,
    responses=_POST_ERRORS,
    summary="Ask which of two assessed trajectories made more progress (answers at once)",
)
async def post_compare(
    body: CompareIn,
    response: Response,
    redis: RedisDep,
    keys: KeysDep,
    settings: SettingsDep,
    idempotency_key: str | None = Header(
        None, alias=IDEMPOTENCY_HEADER, description="Retries with the same key create one comparison."
    ),
) -> dict:
    accepted = await run_in_threadpool(create_comparison, body, redis, keys, settings, idempotency_key)
    response.headers["Location"] = f"/compare/{accepted['id']}"
    return accepted


def create_comparison(body: CompareIn, redis, keys: Keys, settings, idempotency_key: str | None) -> dict:
    """Checks the two assessments and enqueues the comparison (blocking Redis calls: in a thread)."""
    check_metadata(body.metadata, "metadata")  # as POST /assess checks its own: echoed back on every GET
    idempotency = Idempotency.of(
        idempotency_key, settings, "compare", body.a, body.b, json.dumps(body.metadata, sort_keys=True)
    )
    if body.a == body.b:
        raise InvalidTrajectory("b: must differ from a; a comparison needs two different assessments")
    meta_a = _check_summaries(redis, keys, "a", body.a)
    meta_b = _check_summaries(redis, keys, "b", body.b)
    if meta_a["instruction"] != meta_b["instruction"]:
        raise InvalidTrajectory(
            f"b: its instruction ({meta_b['instruction']!r}) differs from a's ({meta_a['instruction']!r}); "
            "a preference compares two attempts at one instruction"
        )
    for option in ("scene", "use_timesteps"):  # what Ψ_P shows of both: one prompt, one setting
        if meta_a["options"].get(option) != meta_b["options"].get(option):
            raise InvalidTrajectory(
                f"b: its options.{option} ({meta_b['options'].get(option)!r}) differs from a's "
                f"({meta_a['options'].get(option)!r}); compare two assessments made with the same {option}"
            )
    cid = uuid.uuid4().hex
    meta = records.new_comparison_meta(cid, body.a, body.b, meta_a["instruction"], body.metadata)

    def write(pipe) -> dict:
        records.write_comparison(pipe, redis, settings, meta)
        return {"id": cid, "status": "queued", "a": body.a, "b": body.b}

    accepted, _ = create_once(redis, settings, idempotency, write)
    return accepted


def _not_found(cid: str) -> NotFound:
    return NotFound(f"no comparison with id {cid!r}: it never existed or has expired (ALVA_DATA_TTL_S)")


@router.get(
    "/compare/{comparison_id}",
    response_model=ComparisonOut,
    responses={404: {"model": ErrorOut}, 401: {"model": ErrorOut}},
)
async def get_comparison(
    comparison_id: RecordId,
    async_redis: AsyncRedisDep,
    keys: KeysDep,
    settings: SettingsDep,
    waiters: WaitersDep,
    wait: float = Query(0, ge=0, description="Hold the request up to this many seconds until the comparison is final."),
) -> dict:
    """The comparison; with `?wait=S`, answered as soon as it is final or after S seconds."""
    result = await long_poll(
        waiters,
        keys.comparison_done_channel(comparison_id),
        lambda: records.load_comparison(async_redis, keys, comparison_id),
        min(wait, settings.max_wait_s),
    )
    if result is None:
        raise _not_found(comparison_id)
    return result

"""POST /assess, GET /assess/{id} (with ?wait=) and the segments' composite images."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, Header, Query, Request, Response
from redis import Redis
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException

from alva import records
from alva.settings import Settings
from service.deps import AsyncRedisDep, KeysDep, RecordId, RedisDep, SegmentIndex, SettingsDep, WaitersDep
from service.errors import InvalidTrajectory, NotFound, PayloadTooLarge, UnsupportedMediaType
from service.intake import from_form, from_json
from service.metrics import ASSESSMENTS_ACCEPTED
from service.schemas import Accepted, AssessForm, AssessJSON, AssessmentOut, ErrorOut, request_body
from service.submit import IDEMPOTENCY_HEADER, create_assessment
from service.waiters import long_poll

router = APIRouter(tags=["assessments"])
log = logging.getLogger("alva.api")

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorOut, "description": text}
    for code, text in {
        401: "Missing or wrong API key (when ALVA_API_KEY is set).",
        413: "Over a size limit: body, number of frames, pixels per frame.",
        415: "Unsupported media type of the body or of a frame.",
        422: "Malformed or inconsistent trajectory; `detail` names the field and the fix.",
        503: "The queue (Redis) cannot be reached, or the API is decoding other uploads (retry after `Retry-After`); "
        "nothing was stored.",
    }.items()
}


@router.post(
    "/assess",
    status_code=202,
    response_model=Accepted,
    responses=ERRORS,
    openapi_extra=request_body(AssessJSON, AssessForm),
    summary="Create an assessment of one trajectory (answers at once, before any VLM call)",
)
async def post_assess(
    request: Request,
    response: Response,
    settings: SettingsDep,
    redis: RedisDep,
    idempotency_key: str | None = Header(
        None, alias=IDEMPOTENCY_HEADER, description="Retries with the same key create one assessment."
    ),
) -> dict:
    content_type = request.headers.get("content-type", "").lower()
    if content_type.startswith("multipart/form-data"):
        try:
            form = await request.form(
                max_files=settings.max_frames + 1, max_fields=16, max_part_size=settings.max_upload_bytes
            )
        except (MultiPartException, HTTPException) as exc:  # Starlette turns the parser's errors into a 400
            message = exc.message if isinstance(exc, MultiPartException) else str(exc.detail)
            if "Too many files" in message:
                raise PayloadTooLarge(f"frames: more than {settings.max_frames} files; split the trajectory") from None
            raise InvalidTrajectory(f"body: malformed multipart form ({message})") from None
        try:
            accepted, replayed = await run_in_threadpool(_accept, from_form, form, settings, redis, idempotency_key)
        finally:
            await form.close()
    elif content_type.startswith("application/json"):
        body = await request.body()
        accepted, replayed = await run_in_threadpool(_accept, from_json, body, settings, redis, idempotency_key)
    else:
        raise UnsupportedMediaType(
            f"Content-Type {content_type or '(none)'} is not supported; send multipart/form-data or application/json"
        )
    if not replayed:
        ASSESSMENTS_ACCEPTED.inc()
        log.info(
            "accepted assessment %s: %d frames, %d segments",
            accepted["id"],
            accepted["num_frames"],
            accepted["num_segments"],
        )
    response.headers["Location"] = f"/assess/{accepted['id']}"
    return accepted


def _accept(parse: Callable, request_body: Any, settings: Settings, redis: Redis, key: str | None) -> tuple[dict, bool]:
    """Check the trajectory and create the assessment, in one trip to the thread pool (each trip
    costs the event loop a thread hand-off)."""
    return create_assessment(redis, settings, parse(request_body, settings), key)


def not_found(aid: str) -> NotFound:
    return NotFound(f"no assessment with id {aid!r}: it never existed or has expired (ALVA_DATA_TTL_S)")


@router.get(
    "/assess/{assessment_id}",
    response_model=AssessmentOut,
    responses={404: {"model": ErrorOut}, 401: {"model": ErrorOut}},
)
async def get_assessment(
    assessment_id: RecordId,
    async_redis: AsyncRedisDep,
    keys: KeysDep,
    settings: SettingsDep,
    waiters: WaitersDep,
    wait: float = Query(0, ge=0, description="Hold the request up to this many seconds until the assessment is final."),
) -> dict:
    """The assessment; with `?wait=S`, answered as soon as it is final or after S seconds."""
    result = await long_poll(
        waiters,
        keys.done_channel(assessment_id),
        lambda: records.load_assessment(async_redis, keys, assessment_id),
        min(wait, settings.max_wait_s),
    )
    if result is None:
        raise not_found(assessment_id)
    return result


@router.get(
    "/assess/{assessment_id}/segments/{index}/image",
    responses={200: {"content": {"image/jpeg": {}, "image/png": {}}}, 404: {"model": ErrorOut}},
    response_class=Response,
)
async def get_segment_image(
    assessment_id: RecordId, index: SegmentIndex, async_redis: AsyncRedisDep, keys: KeysDep
) -> Response:
    """The composite image of segment `index`, exactly as it was sent to the VLM."""
    num_segments, image, media = await records.load_segment_image(async_redis, keys, assessment_id, index)
    if num_segments is None:
        raise not_found(assessment_id)
    if index >= num_segments:
        raise NotFound(f"segment {index}: this assessment has {num_segments} segments (0 to {num_segments - 1})")
    if image is None:
        raise NotFound(f"segment {index}: its composite is built when its Stage-1 job starts; try again later")
    return Response(content=image, media_type=media)

"""Streaming assessments: POST /assess/stream, POST /assess/{id}/steps, POST /assess/{id}/close."""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import logging
from contextlib import asynccontextmanager, suppress
from typing import Any

from fastapi import APIRouter, Header, Request, Response
from redis.exceptions import RedisError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartException

from service.deps import RecordId, RedisDep, SettingsDep
from service.errors import InvalidTrajectory, PayloadTooLarge, UnsupportedMediaType
from service.routes.assess import ERRORS
from service.schemas import ErrorOut, StepsForm, StepsJSON, StreamOpenForm, StreamOpenJSON, StreamState, request_body
from service.streams import (
    append_steps,
    close_stream,
    open_stream,
    sweep_idle,
    sweep_interval_s,
)
from service.submit import IDEMPOTENCY_HEADER
from service.trajectory import (
    PixelBudget,
    check_frame_count,
    load_json_field,
    parse_actions,
    parse_instruction,
    parse_options,
    read_image,
)

log = logging.getLogger("alva.api")


async def _sweep_forever(app) -> None:
    settings = app.state.settings
    while True:
        await asyncio.sleep(sweep_interval_s(settings))
        try:
            await run_in_threadpool(sweep_idle, app.state.redis, settings)
        except RedisError as exc:  # the next sweep, or the next open, tries again
            log.warning("could not sweep idle streams: %s", exc)


@asynccontextmanager
async def sweeper(app):
    """While the API runs, it expires idle streams in the background (service/streams.py)."""
    task = asyncio.create_task(_sweep_forever(app))
    try:
        yield
    finally:
        task.cancel()
        with suppress(asyncio.CancelledError):
            await task


router = APIRouter(tags=["streaming"], lifespan=sweeper)
STREAM_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    404: {"model": ErrorOut, "description": "Unknown id."},
    409: {
        "model": ErrorOut,
        "description": "The stream is closed, was not opened as one, or changed during the request.",
    },
    410: {"model": ErrorOut, "description": "The stream expired: no append for ALVA_STREAM_IDLE_S; open a new one."},
    429: {
        "model": ErrorOut,
        "description": "ALVA_MAX_OPEN_STREAMS streams are open; retry after `Retry-After` seconds.",
    },
}


async def _fields(request: Request, settings) -> dict:
    """The request's fields, from a JSON object or a multipart/url-encoded form (files kept as bytes)."""
    content_type = request.headers.get("content-type", "").lower()
    if content_type.startswith("application/json"):
        try:
            data = json.loads(await request.body() or b"{}")
        except (ValueError, RecursionError):
            raise InvalidTrajectory("body: not valid JSON; send a JSON object") from None
        if not isinstance(data, dict):
            raise InvalidTrajectory("body: expected a JSON object")
        return data
    if content_type.startswith(("multipart/form-data", "application/x-www-form-urlencoded")) or not content_type:
        try:  # a stream holds at most ALVA_MAX_FRAMES frames, so one append can bring no more
            form = await request.form(
                max_files=settings.max_frames, max_fields=16, max_part_size=settings.max_upload_bytes
            )
        except (MultiPartException, HTTPException) as exc:  # Starlette turns the parser's errors into a 400
            message = exc.message if isinstance(exc, MultiPartException) else str(exc.detail)
            if "Too many files" in message:
                raise PayloadTooLarge(
                    f"frames: more than {settings.max_frames} files in one append, over the limit "
                    "of frames in a stream (ALVA_MAX_FRAMES); send fewer frames per append"
                ) from None
            raise InvalidTrajectory(f"body: malformed form ({message})") from None
        try:
            fields: dict = {}
            for key, value in form.multi_items():
                if isinstance(value, UploadFile):
                    fields.setdefault(key, []).append(await value.read())
                else:
                    fields[key] = value
            return fields
        finally:
            await form.close()
    raise UnsupportedMediaType(
        f"Content-Type {content_type} is not supported; send multipart/form-data or application/json"
    )


def _only(data: dict, allowed: set[str]) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InvalidTrajectory(f"unknown field(s) {unknown}; the fields are {sorted(allowed)}")


@router.post(
    "/assess/stream",
    status_code=201,
    response_model=StreamState,
    responses=STREAM_ERRORS,
    openapi_extra=request_body(StreamOpenJSON, StreamOpenForm),
    summary="Open a streaming assessment at the start of an episode",
)
async def post_stream(
    request: Request,
    response: Response,
    settings: SettingsDep,
    redis: RedisDep,
    idempotency_key: str | None = Header(
        None, alias=IDEMPOTENCY_HEADER, description="Retries with the same key open one stream."
    ),
) -> dict:
    """Body: `instruction` and optional `options` (as for POST /assess). Then append steps, then close.

    429 with `Retry-After` when ALVA_MAX_OPEN_STREAMS streams are open; a stream with no append
    for ALVA_STREAM_IDLE_S expires (it ends `failed`, and appends get 410)."""
    data = await _fields(request, settings)
    _only(data, {"instruction", "options"})
    instruction = parse_instruction(data.get("instruction"), settings)
    options = parse_options(data.get("options"), settings)
    opened, _ = await run_in_threadpool(open_stream, redis, settings, instruction, options, idempotency_key)
    response.headers["Location"] = f"/assess/{opened['id']}"
    return opened


def _decode_steps(data: dict, settings) -> tuple[list, list[str]]:
    _only(data, {"frames", "actions"})
    raw = data.get("frames") or []
    if not isinstance(raw, list):
        raise InvalidTrajectory("frames: expected file parts (multipart) or an array of base64 images (JSON)")
    check_frame_count(len(raw), settings, "frames")  # before any decoding
    budget = PixelBudget(settings)
    frames = []
    for i, item in enumerate(raw):
        if isinstance(item, str):
            try:
                item = base64.b64decode(item, validate=True)
            except (binascii.Error, ValueError):
                raise InvalidTrajectory(f"frames[{i}]: not valid base64") from None
        frames.append(read_image(item, f"frames[{i}]", budget, settings))
    if not frames:
        raise InvalidTrajectory("frames: none given; each append brings at least one frame")
    actions = data.get("actions")
    if isinstance(actions, str):
        actions = load_json_field(actions, "actions")
    return frames, ([] if actions in (None, []) else parse_actions(actions))


@router.post(
    "/assess/{assessment_id}/steps",
    response_model=StreamState,
    responses=STREAM_ERRORS,
    openapi_extra=request_body(StepsJSON, StepsForm),
    summary="Append frames and actions to an open stream",
)
async def post_steps(assessment_id: RecordId, request: Request, settings: SettingsDep, redis: RedisDep) -> dict:
    """The first append brings I_0 (and may bring more: one frame more than actions); every later
    one as many frames as actions, each action followed by the frame it led to. Segments whose
    frames are all in are summarised at once."""
    frames, actions = await run_in_threadpool(_decode_steps, await _fields(request, settings), settings)
    return await run_in_threadpool(append_steps, redis, settings, assessment_id, frames, actions)


@router.post(
    "/assess/{assessment_id}/close",
    status_code=202,
    response_model=StreamState,
    responses=STREAM_ERRORS,
    summary="Close a stream: its last segment and Stage 2 follow",
)
async def post_close(assessment_id: RecordId, settings: SettingsDep, redis: RedisDep) -> dict:
    return await run_in_threadpool(close_stream, redis, settings, assessment_id)

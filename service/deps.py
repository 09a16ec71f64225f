"""Dependencies and path parameters of the routes, as `Annotated` aliases.

The dependencies are `async def` like the handlers (service/routes/__init__.py): none blocks, and
FastAPI would run a plain `def` one in the thread pool, once per request.
"""

from __future__ import annotations

import hmac
import re
from typing import Annotated

import redis.asyncio as aioredis
from fastapi import Depends, Path, Request
from pydantic import AfterValidator
from redis import Redis

from alva.settings import Settings
from alva.store import Keys
from service.errors import NotFound, Unauthorized
from service.waiters import CompletionWaiters


async def _redis(request: Request) -> Redis:
    return request.app.state.redis


async def _async_redis(request: Request) -> aioredis.Redis:
    return request.app.state.async_redis


async def _keys(request: Request) -> Keys:
    return request.app.state.keys


async def _waiters(request: Request) -> CompletionWaiters:
    return request.app.state.waiters


async def _settings(request: Request) -> Settings:
    # The app's own settings (create_app's), not a dependency override: with any override set,
    # FastAPI re-inspects every dependency's signature on every request.
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(_settings)]
RedisDep = Annotated[Redis, Depends(_redis)]
AsyncRedisDep = Annotated[aioredis.Redis, Depends(_async_redis)]
KeysDep = Annotated[Keys, Depends(_keys)]
WaitersDep = Annotated[CompletionWaiters, Depends(_waiters)]


async def require_api_key(request: Request, settings: SettingsDep) -> None:
    """When ALVA_API_KEY is set, demand `Authorization: Bearer <key>` (compared in constant time)."""
    if settings.api_key is None:
        return
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    expected = settings.api_key.get_secret_value().encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), expected):
        raise Unauthorized("missing or wrong API key: send the header 'Authorization: Bearer <ALVA_API_KEY>'")


# Assessment, stream and comparison ids are uuid4().hex: 32 lowercase hex digits.
ID_PATTERN = re.compile(r"[0-9a-f]{32}")


def check_id(value: str, field: str = "id") -> str:
    """`value` if it has the shape of an id; a 404 naming the field otherwise (no such record can exist)."""
    if not ID_PATTERN.fullmatch(value):
        raise NotFound(
            f"{field}: {value!r} is no id of this API; ids are 32 hex digits, as POST /assess, "
            "POST /assess/stream and POST /compare return them"
        )
    return value


# The id in a path (`/assess/{assessment_id}`, `/compare/{comparison_id}`): a malformed one is a
# 404, as an unknown one is (an id names a resource; no such resource exists), never a 422.
RecordId = Annotated[
    str,
    AfterValidator(check_id),
    Path(
        description="32 hex digits, as returned when the record was created.",
        json_schema_extra={"pattern": f"^{ID_PATTERN.pattern}$"},
    ),
]
SegmentIndex = Annotated[int, Path(ge=0, description="The segment's index, from 0.")]

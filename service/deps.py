"""Dependencies of the routes, as `Annotated` aliases."""

from __future__ import annotations

import hmac
from typing import Annotated

import redis.asyncio as aioredis
from fastapi import Depends, Request
from redis import Redis

from alva.settings import Settings, get_settings
from alva.store import Keys
from service.errors import Unauthorized
from service.waiters import CompletionWaiters


def _redis(request: Request) -> Redis:
    return request.app.state.redis


def _async_redis(request: Request) -> aioredis.Redis:
    return request.app.state.async_redis


def _keys(request: Request) -> Keys:
    return request.app.state.keys


def _waiters(request: Request) -> CompletionWaiters:
    return request.app.state.waiters


SettingsDep = Annotated[Settings, Depends(get_settings)]
RedisDep = Annotated[Redis, Depends(_redis)]
AsyncRedisDep = Annotated[aioredis.Redis, Depends(_async_redis)]
KeysDep = Annotated[Keys, Depends(_keys)]
WaitersDep = Annotated[CompletionWaiters, Depends(_waiters)]


def require_api_key(request: Request, settings: SettingsDep) -> None:
    """When ALVA_API_KEY is set, demand `Authorization: Bearer <key>` (compared in constant time)."""
    if settings.api_key is None:
        return
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    expected = settings.api_key.get_secret_value().encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), expected):
        raise Unauthorized("missing or wrong API key: send the header 'Authorization: Bearer <ALVA_API_KEY>'")

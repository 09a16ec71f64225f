"""The FastAPI application: `uvicorn service.app:create_app --factory` (or `alva serve`)."""

from __future__ import annotations

import time
from contextlib import asynccontextmanager

import redis.asyncio as aioredis
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from redis import Redis
from redis.exceptions import RedisError

from alva.settings import Settings, get_settings
from alva.store import Keys
from service.deps import require_api_key
from service.errors import AlvaError
from service.limits import BodySizeLimit
from service.metrics import HTTP_LATENCY, HTTP_REQUESTS, REGISTRY, QueueCollector
from service.routes import assess, compare, health, streams

DESCRIPTION = """
An asynchronous evaluation service: send a trajectory (frames, executed actions, instruction),
get a task-progress score in {0,1,2,3} from a frozen vision-language model, computed in two
stages (per-segment summaries, then a score). `POST /assess` answers 202 at once; poll
`GET /assess/{id}?wait=30` for the result.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    if not settings.redis_url:
        raise RuntimeError("ALVA_REDIS_URL is not set: the API needs the Redis its workers use (or run `alva up`)")
    keys = Keys(settings.key_prefix)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.redis = Redis.from_url(settings.redis_url, socket_timeout=10, socket_connect_timeout=3)
        app.state.async_redis = aioredis.from_url(settings.redis_url, socket_timeout=10, socket_connect_timeout=3)
        app.state.keys = keys
        collector = QueueCollector(app.state.redis, keys)
        REGISTRY.register(collector)
        try:
            yield
        finally:
            REGISTRY.unregister(collector)
            app.state.redis.close()
            await app.state.async_redis.aclose()

    app = FastAPI(title="ALVA assessment service", version="0.1.0", description=DESCRIPTION, lifespan=lifespan)
    app.dependency_overrides[get_settings] = lambda: settings
    app.include_router(health.router)
    app.include_router(assess.router, dependencies=[Depends(require_api_key)])
    app.include_router(streams.router, dependencies=[Depends(require_api_key)])
    app.include_router(compare.router, dependencies=[Depends(require_api_key)])

    @app.exception_handler(AlvaError)
    async def alva_error(request: Request, exc: AlvaError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(RedisError)
    async def redis_error(request: Request, exc: RedisError) -> JSONResponse:
        return JSONResponse(
            {"detail": f"the queue (Redis) cannot be reached ({exc.__class__.__name__}); retry later"}, status_code=503
        )

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = [f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()]
        return JSONResponse({"detail": "; ".join(parts)}, status_code=422)

    @app.middleware("http")
    async def count_requests(request: Request, call_next):
        began = time.perf_counter()
        response = await call_next(request)
        route = getattr(request.scope.get("route"), "path", "unmatched")
        HTTP_REQUESTS.labels(request.method, route, response.status_code).inc()
        HTTP_LATENCY.labels(request.method, route).observe(time.perf_counter() - began)
        return response

    app.add_middleware(BodySizeLimit, max_bytes=settings.max_upload_bytes)
    return app

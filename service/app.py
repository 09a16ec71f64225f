"""The FastAPI application: `uvicorn service.app:create_app --factory` (or `alva serve`).

What wraps every route, from the outside in (all set up in `create_app`):

- middlewares (pure ASGI, so they see every byte and every status): `RequestMetrics`
  (service/metrics.py: the request counters and latencies, with bounded labels), then
  `BodyLimits` (service/limits.py: 413 over ALVA_MAX_UPLOAD_BYTES, 408 for a body slower than
  ALVA_BODY_MIN_RATE); metrics are outermost so they count the 408s and 413s too;
- exception handlers, each answering `{"detail": ...}` (the `ErrorOut` schema):
  `AlvaError` (service/errors.py: every error a client can act on, its status code and its
  headers, e.g. `Retry-After`), `RedisError` (503: the queue cannot be reached) and
  `RequestValidationError` (422, FastAPI's own checks of query, path and JSON-model bodies,
  flattened to one line);
- the API key (`require_api_key`) on every router but health's /healthz, and on the docs.

The handlers are all `async def`, for the reason given in service/routes/__init__.py.
"""

from __future__ import annotations

from contextlib import asynccontextmanager

import redis.asyncio as aioredis
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from redis import Redis
from redis.exceptions import RedisError

from alva.settings import Settings, get_settings
from alva.store import Keys
from service.deps import require_api_key
from service.errors import AlvaError
from service.limits import BodyLimits
from service.metrics import REGISTRY, QueueCollector, RequestMetrics
from service.routes import assess, compare, health, streams
from service.schemas import request_schemas
from service.waiters import CompletionWaiters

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
    redis_url: str = settings.redis_url  # checked just above; the closure below needs it narrowed
    keys = Keys(settings.key_prefix)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.redis = Redis.from_url(redis_url, socket_timeout=10, socket_connect_timeout=3)
        # A blocking pool: a burst of requests beyond its size waits for a free connection
        # instead of failing with MaxConnectionsError (a 503 with Redis healthy).
        pool = aioredis.BlockingConnectionPool.from_url(
            redis_url,
            max_connections=settings.redis_max_connections,
            timeout=10,
            socket_timeout=10,
            socket_connect_timeout=3,
        )
        app.state.async_redis = aioredis.Redis(connection_pool=pool)
        app.state.keys = keys
        app.state.waiters = CompletionWaiters(app.state.async_redis, keys)
        app.state.waiters.start()
        collector = QueueCollector(app.state.redis, keys)
        REGISTRY.register(collector)
        try:
            yield
        finally:
            await app.state.waiters.stop()
            REGISTRY.unregister(collector)
            app.state.redis.close()
            await app.state.async_redis.aclose()

    # With a key, the docs are behind it too, unless ALVA_PUBLIC_DOCS opens them.
    docs_open = settings.api_key is None or settings.public_docs
    app = FastAPI(
        title="ALVA assessment service",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        # FastAPI's defaults when open; None turns the route off (_docs_behind_key adds it back).
        openapi_url="/openapi.json" if docs_open else None,
        docs_url="/docs" if docs_open else None,
        redoc_url="/redoc" if docs_open else None,
    )
    app.state.settings = settings  # what every route's SettingsDep gives (service/deps.py)
    _with_request_schemas(app)
    if not docs_open:
        _docs_behind_key(app)
    app.include_router(health.router)
    app.include_router(assess.router, dependencies=[Depends(require_api_key)])
    app.include_router(streams.router, dependencies=[Depends(require_api_key)])
    app.include_router(compare.router, dependencies=[Depends(require_api_key)])

    @app.exception_handler(AlvaError)
    async def alva_error(request: Request, exc: AlvaError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RedisError)
    async def redis_error(request: Request, exc: RedisError) -> JSONResponse:
        return JSONResponse(
            {"detail": f"the queue (Redis) cannot be reached ({exc.__class__.__name__}); retry later"}, status_code=503
        )

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = [f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()]
        return JSONResponse({"detail": "; ".join(parts)}, status_code=422)

    # The last added is the outermost: metrics see the bodies' 408 and 413 (see the docstring).
    app.add_middleware(
        BodyLimits,
        max_bytes=settings.max_upload_bytes,
        timeout_s=settings.body_timeout_s,
        min_rate=settings.body_min_rate,
    )
    app.add_middleware(RequestMetrics)
    return app


def _with_request_schemas(app: FastAPI) -> None:
    """Adds the request-body models (service/schemas.py), which the routes name by `$ref`, to
    the OpenAPI document's components."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            schema.setdefault("components", {}).setdefault("schemas", {}).update(request_schemas())
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _docs_behind_key(app: FastAPI) -> None:
    """/openapi.json, /docs and /redoc, each needing the key (a browser cannot send it: use
    `curl -H "Authorization: Bearer ..." .../openapi.json`, or ALVA_PUBLIC_DOCS=true)."""
    guarded = [Depends(require_api_key)]

    @app.get("/openapi.json", include_in_schema=False, dependencies=guarded)
    async def openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False, dependencies=guarded)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{app.title} - Swagger UI")

    @app.get("/redoc", include_in_schema=False, dependencies=guarded)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url="/openapi.json", title=f"{app.title} - ReDoc")

"""Liveness, readiness and metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from redis.exceptions import RedisError
from rq import Queue, Worker
from starlette.concurrency import run_in_threadpool

from alva import records
from service.deps import KeysDep, RedisDep, require_api_key
from service.metrics import REGISTRY

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="The process is up")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get(
    "/readyz", summary="Redis reachable, a worker registered, a VLM configured", dependencies=[Depends(require_api_key)]
)
async def readyz(redis: RedisDep, keys: KeysDep) -> JSONResponse:
    return await run_in_threadpool(_readiness, redis, keys)


def _readiness(redis, keys) -> JSONResponse:
    """Blocking Redis calls (and RQ's worker registry): run in a thread."""
    problems: list[str] = []
    workers: list[str] = []
    vlms: list[str] = []
    try:
        redis.ping()
        live = {w.name for w in Worker.all(queue=Queue(keys.stage1_queue, connection=redis))}
        workers = sorted(live)
        vlms = records.worker_vlms(redis, keys, live)
        if not workers:
            problems.append("no worker is registered: start one with `alva worker`")
        elif not vlms:
            problems.append("no live worker reports a VLM: set ALVA_VLM_PROVIDER for the workers")
    except RedisError as exc:
        problems.append(f"Redis unreachable ({exc.__class__.__name__}): check ALVA_REDIS_URL")
    body = {"status": "ready" if not problems else "not ready", "workers": len(workers), "vlm": vlms}
    if problems:
        body["detail"] = "; ".join(problems)
    return JSONResponse(body, status_code=200 if not problems else 503)


@router.get("/metrics", summary="Prometheus metrics", dependencies=[Depends(require_api_key)], response_class=Response)
async def metrics() -> Response:
    # The queue collector reads Redis (blocking): the registry is rendered in a thread.
    return Response(await run_in_threadpool(generate_latest, REGISTRY), media_type=CONTENT_TYPE_LATEST)

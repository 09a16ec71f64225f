"""One assessment worker process: an RQ worker on the JSON serializer, Stage 2 before Stage 1."""

from __future__ import annotations

import logging
import os
import socket
import uuid

from redis import Redis
from rq import Queue, SimpleWorker, Worker
from rq.serializers import JSONSerializer

from alva.settings import Settings
from alva.store import Keys
from worker.vlm import get_vlm

log = logging.getLogger("alva.worker")


def run_worker(settings: Settings, burst: bool = False) -> None:
    """Serve jobs until stopped (SIGTERM: finish the current job, then exit; a second: at once)."""
    if not settings.redis_url:
        raise SystemExit("ALVA_REDIS_URL is not set: a worker needs the Redis the API writes to")
    vlm = get_vlm()  # fail fast on a bad configuration; a local model loads here, once
    redis = Redis.from_url(settings.redis_url)
    keys = Keys(settings.key_prefix)
    # Queues are listed in priority order: a trajectory whose summaries are ready is scored first.
    queues = [Queue(name, connection=redis, serializer=JSONSerializer) for name in (keys.stage2_queue, keys.stage1_queue)]
    worker_class = SimpleWorker if settings.worker_class == "simple" else Worker
    name = f"{keys.prefix}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    worker = worker_class(queues, name=name, connection=redis, serializer=JSONSerializer)
    redis.hset(keys.worker_vlms, name, f"{vlm.provider}:{vlm.model}")
    log.info("worker %s: provider %s, model %s, queues %s", name, vlm.provider, vlm.model, [q.name for q in queues])
    try:
        worker.work(burst=burst, logging_level="INFO", with_scheduler=False)
    finally:
        redis.hdel(keys.worker_vlms, name)

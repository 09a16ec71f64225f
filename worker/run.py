"""One assessment worker process: an RQ worker on the JSON serializer, Stage 2 before Stage 1."""

from __future__ import annotations

import logging
import os
import socket
import uuid

from redis import Redis
from rq import Queue
from rq.serializers import JSONSerializer

from alva.logs import configure_logging
from alva.settings import Settings
from alva.store import Keys
from worker.classes import AlvaForkWorker, AlvaSimpleWorker
from worker.vlm import get_vlm

log = logging.getLogger("alva.worker")


def run_worker(settings: Settings, burst: bool = False) -> None:
    """Serve jobs until stopped (SIGTERM: finish the current job, then exit; a second: at once)."""
    if not settings.redis_url:
        raise SystemExit("ALVA_REDIS_URL is not set: a worker needs the Redis the API writes to")
    configure_logging(settings.log_format, settings.log_level, "worker")
    vlm = get_vlm()  # fail fast on a bad configuration; a local model loads here, once
    redis = Redis.from_url(settings.redis_url)
    keys = Keys(settings.key_prefix)
    # Queues are listed in priority order: a trajectory whose summaries are ready is scored first.
    queues = [Queue(name, connection=redis, serializer=JSONSerializer) for name in (keys.stage2_queue, keys.stage1_queue)]
    worker_class = AlvaSimpleWorker if settings.worker_class == "simple" else AlvaForkWorker
    name = f"{keys.prefix}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    worker_class.heartbeat_s = settings.job_heartbeat_s
    worker = worker_class(
        queues, name=name, connection=redis, serializer=JSONSerializer,
        job_monitoring_interval=settings.job_heartbeat_s, maintenance_interval=settings.maintenance_interval_s,
        # RQ blocks on the queues for worker_ttl - 15 s and cleans registries only between
        # blocks: this makes an idle worker look for abandoned jobs every maintenance interval.
        worker_ttl=settings.maintenance_interval_s + 15,
    )
    redis.hset(keys.worker_vlms, name, f"{vlm.provider}:{vlm.model}")
    log.info("worker %s: provider %s, model %s, queues %s", name, vlm.provider, vlm.model, [q.name for q in queues])
    try:
        worker.work(burst=burst, logging_level=settings.log_level.upper(), with_scheduler=False)
    finally:
        redis.hdel(keys.worker_vlms, name)

"""One assessment worker process: an RQ worker on the JSON serializer, Stage 2 before Stage 1."""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import uuid

from redis import Redis
from redis.exceptions import RedisError
from rq import Queue
from rq.serializers import JSONSerializer
from rq.worker import WorkerStatus

from alva import records
from alva.logs import configure_logging
from alva.settings import Settings
from alva.store import Keys
from worker.classes import AlvaForkWorker, AlvaSimpleWorker, AlvaThreadWorker, AlvaWorkerMixin
from worker.vlm import get_vlm

log = logging.getLogger("alva.worker")

# RQ blocks on the queues for worker_ttl - 15 s, and cleans registries and checks for a stop
# request only between blocks: 20 s (5 s blocks) keeps both prompt.
WORKER_TTL_S = 20
# How often a worker that quit on a Redis error pings Redis before a fresh worker takes over.
REDIS_RETRY_S = 1.0


def run_worker(settings: Settings, burst: bool = False, threads: int = 1) -> None:
    """Serve jobs until stopped (SIGTERM: finish the current job, then exit; a second: hand it back).

    `threads` > 1 runs that many RQ workers in threads of this one process, sharing the provider.
    """
    if not settings.redis_url:
        raise SystemExit("ALVA_REDIS_URL is not set: a worker needs the Redis the API writes to")
    configure_logging(settings.log_format, settings.log_level, "worker")
    vlm = get_vlm()  # fail fast on a bad configuration; a local model loads here, once
    redis = Redis.from_url(settings.redis_url)
    keys = Keys(settings.key_prefix)
    worker_class: type[AlvaWorkerMixin]
    if threads > 1:
        worker_class = AlvaThreadWorker
    else:
        worker_class = AlvaSimpleWorker if settings.worker_class == "simple" else AlvaForkWorker
    worker_class.heartbeat_s = settings.job_heartbeat_s
    label = f"{vlm.provider}:{vlm.model}"
    log.info("%d worker(s): provider %s, model %s", threads, vlm.provider, vlm.model)
    level = settings.log_level.upper()
    if threads == 1:
        stopping = threading.Event()

        def run(worker):
            worker.work(burst=burst, logging_level=level, with_scheduler=False)
            if worker._stop_requested or worker._shutdown_requested_date or burst:
                stopping.set()

        _serve(lambda: _make_worker(settings, redis, keys, worker_class), run, redis, keys, label, stopping)
    else:
        _run_threads(
            lambda: _make_worker(settings, redis, keys, worker_class), threads, redis, keys, label, burst, level
        )


def _serve(
    make, run, redis: Redis, keys: Keys, label: str, stopping: threading.Event, slot: dict | None = None
) -> None:
    """Run workers one after another until a stop: RQ's work loop quits on an unexpected error
    (Redis going away mid-job), so a fresh worker takes over as soon as Redis answers again."""
    while not stopping.is_set():
        worker = make()
        if slot is not None:
            slot["worker"] = worker
        try:
            records.register_worker_vlm(redis, keys, worker.name, label)
            run(worker)
        except RedisError as exc:
            log.warning("worker %s lost Redis: %s", worker.name, exc)
        finally:
            try:
                records.unregister_worker_vlm(redis, keys, worker.name)
            except RedisError:
                pass
        if stopping.is_set():
            return
        log.warning("worker %s quit on an error; a new worker starts when Redis answers", worker.name)
        while not stopping.is_set():
            try:
                if redis.ping():
                    break
            except RedisError:
                pass
            stopping.wait(REDIS_RETRY_S)


def _make_worker(settings: Settings, redis: Redis, keys: Keys, worker_class):
    # Queues are listed in priority order: a trajectory whose summaries are ready is scored first.
    queues = [
        Queue(name, connection=redis, serializer=JSONSerializer) for name in (keys.stage2_queue, keys.stage1_queue)
    ]
    name = f"{keys.prefix}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    return worker_class(
        queues,
        name=name,
        connection=redis,
        serializer=JSONSerializer,
        job_monitoring_interval=settings.job_heartbeat_s,
        maintenance_interval=settings.maintenance_interval_s,
        worker_ttl=WORKER_TTL_S,
    )


def _run_threads(make, threads: int, redis: Redis, keys: Keys, label: str, burst: bool, level: str) -> None:
    """Run workers in threads; the first SIGTERM/SIGINT lets each finish its job, the second hands
    the running jobs back to their queues and exits at once."""
    stopping = threading.Event()
    slots: list[dict] = [{} for _ in range(threads)]
    signals = 0

    def current():
        return [slot["worker"] for slot in slots if "worker" in slot]

    def on_signal(signum, frame):
        nonlocal signals
        signals += 1
        stopping.set()
        if signals == 1:
            log.info("warm shut down of %d worker threads: finishing running jobs", threads)
            for worker in current():
                worker._stop_requested = True
            return
        try:
            for worker in current():
                job = worker.get_current_job() if worker.get_state() == WorkerStatus.BUSY else None
                if job is not None:
                    log.warning("cold shut down: handing job %s back to its queue", job.id)
                    job.started_job_registry.remove_executions(job)
                    Queue(job.origin, connection=redis, serializer=JSONSerializer).enqueue_job(job, at_front=True)
                worker.register_death()
                records.unregister_worker_vlm(redis, keys, worker.name)
        except RedisError as exc:  # Redis gone too: the jobs are found abandoned and re-run later
            log.error("cold shut down without handing jobs back: %s", exc)
        os._exit(0)

    def run(worker):
        worker.work(burst=burst, logging_level=level, with_scheduler=False)
        if burst:
            stopping.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    pool = [
        threading.Thread(target=_serve, args=(make, run, redis, keys, label, stopping, slot), name=f"worker-{i}")
        for i, slot in enumerate(slots)
    ]
    try:
        for thread in pool:
            thread.start()
        while any(t.is_alive() for t in pool):
            for thread in pool:
                thread.join(0.2)  # short joins, so the main thread keeps handling signals
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)

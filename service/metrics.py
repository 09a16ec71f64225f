"""Prometheus metrics of the API process, plus what the workers record, read from Redis at scrape.

Workers are separate processes (often on other machines), so what they know is read from the
shared Redis when /metrics is scraped: queue depths, live workers, assessments by final status.
"""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from redis import Redis
from redis.exceptions import RedisError
from rq import Queue, Worker
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from alva import records
from alva.shared_metrics import SharedMetrics
from alva.store import Keys

REGISTRY = CollectorRegistry()
HTTP_REQUESTS = Counter(
    "alva_http_requests",
    "HTTP requests by route template, method and status.",
    ["method", "route", "status"],
    registry=REGISTRY,
)
HTTP_LATENCY = Histogram(
    "alva_http_request_duration_seconds",
    "HTTP request duration by route template.",
    ["method", "route"],
    registry=REGISTRY,
)
ASSESSMENTS_ACCEPTED = Counter("alva_assessments_accepted", "Assessments accepted with 202.", registry=REGISTRY)

# Label values are bounded, whatever clients send: any other method is "other", any path that
# matches no route is "unmatched" (else a sweep of methods and paths grows a series per guess).
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
OTHER_METHOD = "other"
UNMATCHED_ROUTE = "unmatched"


class RequestMetrics:
    """Pure ASGI middleware counting requests and their durations by method, route template, status.

    Pure ASGI (not `@app.middleware("http")`), so exceptions raised while the body is read reach
    the handlers as themselves, not wrapped in an ExceptionGroup.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        began = time.perf_counter()
        status = 500  # an exception escaping the app becomes ServerErrorMiddleware's 500
        answered = False

        async def send_status(message):
            nonlocal status, answered
            if message["type"] == "http.response.start":
                status, answered = message["status"], True
            await send(message)

        try:
            await self.app(scope, receive, send_status)
            if not answered:
                status = 499  # nginx's "client closed request": the app returned without answering
        finally:
            method = scope["method"] if scope["method"] in KNOWN_METHODS else OTHER_METHOD
            # The router records the matched route (its template, never the raw path) in the scope.
            label = getattr(scope.get("route"), "path", UNMATCHED_ROUTE)
            HTTP_REQUESTS.labels(method, label, status).inc()
            HTTP_LATENCY.labels(method, label).observe(time.perf_counter() - began)


class QueueCollector:
    """Reads queue depths, running jobs, live workers and final counts from Redis."""

    def __init__(self, redis: Redis, keys: Keys):
        self.redis, self.keys = redis, keys

    def collect(self):
        depth = GaugeMetricFamily("alva_queue_depth", "Jobs waiting in each stage's queue.", labels=["stage"])
        running = GaugeMetricFamily("alva_jobs_running", "Jobs being worked on, by stage.", labels=["stage"])
        workers = GaugeMetricFamily("alva_workers", "Live RQ workers serving this service's queues.")
        final = CounterMetricFamily("alva_assessments_final", "Assessments by final status.", labels=["status"])
        try:
            for stage, name in (("stage1", self.keys.stage1_queue), ("stage2", self.keys.stage2_queue)):
                queue = Queue(name, connection=self.redis, serializer=JSONSerializer)
                depth.add_metric([stage], queue.count)
                running.add_metric([stage], StartedJobRegistry(queue=queue).count)
            workers.add_metric([], Worker.count(queue=Queue(self.keys.stage1_queue, connection=self.redis)))
            for status, count in records.final_counts(self.redis, self.keys).items():
                final.add_metric([status], count)
            shared = list(SharedMetrics(self.redis, self.keys.prefix).collect())
        except RedisError:
            return  # /metrics stays up when Redis is down; /readyz reports it
        yield from (depth, running, workers, final, *shared)

"""Metrics that many worker processes, on many machines, add to: kept in the shared Redis.

Workers write with `SharedMetrics.inc` / `.observe` (one pipelined round trip each); the API's
/metrics exports them as Prometheus counters and histograms. Redis is the only shared state, so
this works however the workers are spread out, with no scrape target per worker.

Layout: `{p}:metrics:{name}` hashes. Counters: field = labels JSON, value = total. Histograms:
fields `labels JSON|le` (cumulative bucket counts), `labels JSON|sum`, `labels JSON|count`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import cast

from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily
from redis import Redis
from redis.exceptions import RedisError

log = logging.getLogger("alva.metrics")

BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, float("inf"))


@dataclass(frozen=True)
class Metric:
    name: str
    kind: str  # "counter" or "histogram"
    help: str
    labels: tuple[str, ...]


# Every shared metric, defined once; the API exports exactly these.
STAGE_DURATION = Metric("alva_stage_duration_seconds", "histogram", "Duration of Stage-1 and Stage-2 jobs.", ("stage",))
VLM_CALL_DURATION = Metric(
    "alva_vlm_call_duration_seconds",
    "histogram",
    "Duration of one VLM call, retries and limit waits included.",
    ("provider", "stage"),
)
VLM_ERRORS = Metric("alva_vlm_errors", "counter", "Failed VLM call attempts, by kind.", ("provider", "kind"))
VLM_RETRIES = Metric(
    "alva_vlm_retries", "counter", "VLM call attempts retried after a transient error, by kind.", ("provider", "kind")
)
LIMIT_WAIT = Metric(
    "alva_vlm_limit_wait_seconds",
    "histogram",
    "Time a VLM call waited for the shared concurrency or rate limit.",
    ("limit",),
)
CACHE_LOOKUPS = Metric(
    "alva_cache_lookups",
    "counter",
    "VLM answer cache lookups by stage and result (hit, miss, bypass).",
    ("stage", "result"),
)
STAGE2_OPTION_CALLS = Metric(
    "alva_stage2_option_calls",
    "counter",
    "Stage-2 VLM calls of assessments with Stage-2 options (cache hits excluded), by what they serve: the main "
    "answer (score, samples, distribution or samples+distribution), progress, explain, influence.",
    ("option",),
)
ALL = (STAGE_DURATION, VLM_CALL_DURATION, VLM_ERRORS, VLM_RETRIES, LIMIT_WAIT, CACHE_LOOKUPS, STAGE2_OPTION_CALLS)


class SharedMetrics:
    def __init__(self, redis: Redis, prefix: str):
        self.redis = redis
        self.prefix = prefix

    def key(self, metric: Metric) -> str:
        return f"{self.prefix}:metrics:{metric.name}"

    def _labels(self, metric: Metric, labels: dict) -> str:
        return json.dumps([str(labels[name]) for name in metric.labels])

    def inc(self, metric: Metric, amount: float = 1.0, **labels) -> None:
        try:
            self.redis.hincrbyfloat(self.key(metric), self._labels(metric, labels), amount)
        except RedisError as exc:  # metrics never fail the work they measure
            log.warning("metric %s not recorded: %s", metric.name, exc)

    def observe(self, metric: Metric, value: float, **labels) -> None:
        field = self._labels(metric, labels)
        try:
            with self.redis.pipeline(transaction=False) as pipe:
                for le in BUCKETS:
                    if value <= le:
                        pipe.hincrby(self.key(metric), f"{field}|{le}", 1)
                pipe.hincrbyfloat(self.key(metric), f"{field}|sum", value)
                pipe.hincrby(self.key(metric), f"{field}|count", 1)
                pipe.execute()
        except RedisError as exc:
            log.warning("metric %s not recorded: %s", metric.name, exc)

    def collect(self) -> Iterator[CounterMetricFamily | HistogramMetricFamily]:
        """Prometheus metric families of everything recorded (for the API's collector)."""
        for metric in ALL:
            # bytes: the connection does not decode replies (redis's stubs cannot know that).
            stored = cast("dict[bytes, bytes]", self.redis.hgetall(self.key(metric)))
            raw = {k.decode(): v.decode() for k, v in stored.items()}
            if metric.kind == "counter":
                family = CounterMetricFamily(metric.name, metric.help, labels=metric.labels)
                for field, value in raw.items():
                    family.add_metric(json.loads(field), float(value))
                yield family
                continue
            histogram = HistogramMetricFamily(metric.name, metric.help, labels=metric.labels)
            series: dict[str, dict[str, str]] = {}
            for field, value in raw.items():
                labels, _, part = field.rpartition("|")
                series.setdefault(labels, {})[part] = value
            for labels, parts in series.items():
                buckets = [(str(le) if le != float("inf") else "+Inf", float(parts.get(str(le), 0))) for le in BUCKETS]
                histogram.add_metric(json.loads(labels), buckets, float(parts.get("sum", 0)))
            yield histogram

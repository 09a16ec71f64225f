"""The metrics the workers share through Redis (alva/shared_metrics.py), against a real Redis:
an observation is one bucket's increment, and /metrics' histograms are cumulative all the same."""

from __future__ import annotations

import uuid

from redis import Redis

from alva.shared_metrics import BUCKETS, CACHE_LOOKUPS, STAGE_DURATION, SharedMetrics


def test_histogram_buckets_are_cumulative_and_counters_add(redis_url):
    metrics = SharedMetrics(Redis.from_url(redis_url), f"m{uuid.uuid4().hex[:8]}")
    values = [0.005, 0.04, 0.04, 0.3, 7.0, 1000.0]
    for v in values:
        metrics.observe(STAGE_DURATION, v, stage="stage1")
    metrics.observe(STAGE_DURATION, 0.2, stage="stage2")
    metrics.inc(CACHE_LOOKUPS, stage="stage1", result="hit")
    metrics.inc(CACHE_LOOKUPS, 2, stage="stage1", result="hit")
    families = {f.name: f for f in metrics.collect()}
    samples = families["alva_stage_duration_seconds"].samples
    stage1 = {s.labels["le"]: s.value for s in samples if s.name.endswith("_bucket") and s.labels["stage"] == "stage1"}
    expected = {("+Inf" if le == float("inf") else str(le)): float(sum(v <= le for v in values)) for le in BUCKETS}
    assert stage1 == expected
    count = next(s.value for s in samples if s.name.endswith("_count") and s.labels["stage"] == "stage1")
    total = next(s.value for s in samples if s.name.endswith("_sum") and s.labels["stage"] == "stage1")
    assert count == len(values) and abs(total - sum(values)) < 1e-9
    stage2 = {s.labels["le"]: s.value for s in samples if s.name.endswith("_bucket") and s.labels["stage"] == "stage2"}
    assert stage2["0.1"] == 0 and stage2["0.25"] == 1 and stage2["+Inf"] == 1
    (hits,) = [s.value for s in families["alva_cache_lookups"].samples if s.name.endswith("_total")]
    assert hits == 3

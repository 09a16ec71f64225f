"""The shared VLM limiter's rate window and key expiry, against a real Redis (in-process)."""

from __future__ import annotations

import uuid

import pytest
from redis import Redis

from worker.limits import KEY_TTL_MARGIN_S, RATE_WINDOW_S, LimitTimeout, SharedLimiter


@pytest.fixture
def redis(redis_url):
    client = Redis.from_url(redis_url)
    yield client
    client.close()


def test_rate_limit_counts_the_window_and_expires_its_keys(redis):
    scope = f"test-limits-{uuid.uuid4().hex[:8]}"
    limiter = SharedLimiter(redis, scope, max_concurrency=2, max_rpm=2, lease_s=30, max_wait_s=0.1)
    with limiter.slot():
        inflight_ttl = redis.ttl(limiter.inflight_key)
    with limiter.slot():
        pass
    assert redis.zcard(limiter.window_key) == 2  # both starts are inside the window
    assert redis.ttl(limiter.window_key) == pytest.approx(RATE_WINDOW_S + KEY_TTL_MARGIN_S, abs=2)
    assert inflight_ttl == pytest.approx(30 + KEY_TTL_MARGIN_S, abs=2)
    with pytest.raises(LimitTimeout, match="rpm"):
        with limiter.slot():
            pass
    # Starts older than the window no longer count.
    redis.zadd(limiter.window_key, {m: 0 for m in redis.zrange(limiter.window_key, 0, -1)})
    with limiter.slot():
        pass
    assert redis.zcard(limiter.window_key) == 1
    redis.delete(limiter.window_key, limiter.inflight_key)

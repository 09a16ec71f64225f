"""VLM limits shared by every worker through Redis: a concurrency cap and requests per minute.

A fleet of workers must never exceed what the provider allows, wherever the workers run. Each
VLM request (every attempt, retries included) takes a slot:

- concurrency: a sorted set of leases (token -> expiry); a lease of a crashed worker expires
  after `lease_s`, so a slot is never lost for good;
- rate: a sorted set of the start times of the last minute's requests (a sliding window).

Both checks and the bookkeeping happen in one Lua script, so they are atomic across workers.
Waiting is polling with a short sleep, bounded by `max_wait_s`; waits are recorded as metrics.
"""

from __future__ import annotations

import time
import uuid
from contextlib import contextmanager

from redis import Redis

from alva.shared_metrics import LIMIT_WAIT, SharedMetrics

# The rate limit counts the requests started in the last RATE_WINDOW_S seconds: a limit per minute.
RATE_WINDOW_S = 60
# Both sorted sets expire this long after their newest entry could matter, so the keys of a scope
# no worker uses any more leave Redis on their own.
KEY_TTL_MARGIN_S = 60

ACQUIRE = """
local inflight, window = KEYS[1], KEYS[2]
local now, lease, cap, rpm, token = tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3]), tonumber(ARGV[4]), ARGV[5]
local window_s, margin_s = tonumber(ARGV[6]), tonumber(ARGV[7])
redis.call('ZREMRANGEBYSCORE', inflight, '-inf', now)
redis.call('ZREMRANGEBYSCORE', window, '-inf', now - window_s)
if cap > 0 and redis.call('ZCARD', inflight) >= cap then return 'concurrency' end
if rpm > 0 and redis.call('ZCARD', window) >= rpm then return 'rpm' end
if cap > 0 then
  redis.call('ZADD', inflight, now + lease, token); redis.call('EXPIRE', inflight, math.ceil(lease) + margin_s)
end
if rpm > 0 then redis.call('ZADD', window, now, token); redis.call('EXPIRE', window, window_s + margin_s) end
return 'ok'
"""


class LimitTimeout(Exception):
    """No slot within max_wait_s: treated as a transient VLM error by the provider."""


class SharedLimiter:
    def __init__(
        self,
        redis: Redis,
        scope: str,
        max_concurrency: int = 0,
        max_rpm: int = 0,
        lease_s: float = 120.0,
        max_wait_s: float = 300.0,
        metrics: SharedMetrics | None = None,
        poll_s: float = 0.02,
    ):
        self.redis = redis
        self.inflight_key = f"{scope}:inflight"
        self.window_key = f"{scope}:window"
        self.max_concurrency = max_concurrency
        self.max_rpm = max_rpm
        self.lease_s = lease_s
        self.max_wait_s = max_wait_s
        self.metrics = metrics
        self.poll_s = poll_s
        self._acquire = redis.register_script(ACQUIRE)

    @property
    def enabled(self) -> bool:
        return self.max_concurrency > 0 or self.max_rpm > 0

    @contextmanager
    def slot(self):
        """Hold one request slot for the duration of the block."""
        if not self.enabled:
            yield
            return
        token = uuid.uuid4().hex
        began = time.monotonic()
        waited_for = None
        while True:
            answer = self._acquire(
                keys=[self.inflight_key, self.window_key],
                args=[
                    time.time(),
                    self.lease_s,
                    self.max_concurrency,
                    self.max_rpm,
                    token,
                    RATE_WINDOW_S,
                    KEY_TTL_MARGIN_S,
                ],
            )
            answer = answer.decode() if isinstance(answer, bytes) else answer
            if answer == "ok":
                break
            waited_for = answer
            if time.monotonic() - began > self.max_wait_s:
                raise LimitTimeout(f"no VLM slot within {self.max_wait_s} s (limit: {answer})")
            time.sleep(self.poll_s)
        if self.metrics and waited_for:
            self.metrics.observe(LIMIT_WAIT, time.monotonic() - began, limit=waited_for)
        try:
            yield
        finally:
            if self.max_concurrency > 0:
                self.redis.zrem(self.inflight_key, token)

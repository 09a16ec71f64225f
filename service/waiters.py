"""The long poll of `GET ...?wait=S`: one Redis subscription per API process, shared by every waiter.

Workers publish one message on `{p}:done:{id}` (assessments) or `{p}:cdone:{id}` (comparisons)
when a record turns final. A waiter used to hold a pub/sub connection of its own, so a few
hundred waiters exhausted the connection pool (503s with Redis healthy). Here one task per
process pattern-subscribes to both channel families on one connection and wakes the waiters of
the id it names (an in-process fan-out); a waiter holds no connection while it waits.

No completion is missed: a waiter registers, then re-reads the record, then sleeps. While the
subscription is down (Redis restarting) waiters re-read every second, and a waiter rides out the
outage until its own deadline (then 503); when the subscription is back, every waiter re-reads at
once, since a message published meanwhile is gone.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

import redis.asyncio as aioredis
from redis.exceptions import RedisError

from alva.store import FINAL_STATUSES, Keys

log = logging.getLogger("alva.api")
T = TypeVar("T", bound=dict)

RECHECK_SUBSCRIBED_S = 10.0  # a backstop only: a message wakes the waiter first
RECHECK_UNSUBSCRIBED_S = 1.0  # polling while the subscription is being re-made
RESUBSCRIBE_BACKOFF_S = (0.1, 2.0)


def _glob_escape(text: str) -> str:
    return re.sub(r"([\\*?\[\]])", r"\\\1", text)


class CompletionWaiters:
    """Holds the process's one subscription and the waiters keyed by channel name."""

    def __init__(self, redis: aioredis.Redis, keys: Keys):
        self.redis = redis
        # Pattern subscription: the channel names are `{p}:done:{id}` and `{p}:cdone:{id}`.
        self.patterns = [
            _glob_escape(keys.done_channel("")) + "*",
            _glob_escape(keys.comparison_done_channel("")) + "*",
        ]
        self._waiters: dict[str, set[asyncio.Event]] = {}
        self._subscribed = asyncio.Event()
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._listen(), name="alva-completion-listener")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    @property
    def subscribed(self) -> bool:
        return self._subscribed.is_set()

    async def _listen(self) -> None:
        backoff = RESUBSCRIBE_BACKOFF_S[0]
        while True:
            try:
                async with self.redis.pubsub() as pubsub:
                    await pubsub.psubscribe(*self.patterns)
                    self._subscribed.set()
                    self._wake_all()  # anything published while we were not subscribed is gone: re-read
                    backoff = RESUBSCRIBE_BACKOFF_S[0]
                    while True:
                        # Under the client's socket timeout, so a quiet channel is not mistaken for a dead one.
                        message = await pubsub.get_message(ignore_subscribe_messages=True, timeout=5.0)
                        if message and message["type"] == "pmessage":
                            channel = message["channel"]
                            self._wake(channel.decode() if isinstance(channel, bytes) else channel)
            except (RedisError, OSError) as exc:
                if self._subscribed.is_set():
                    log.warning(
                        "completion subscription lost (%s); waiters poll until it is back", exc.__class__.__name__
                    )
                self._subscribed.clear()
                self._wake_all()
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, RESUBSCRIBE_BACKOFF_S[1])

    def _wake(self, channel: str) -> None:
        for event in self._waiters.get(channel, ()):
            event.set()

    def _wake_all(self) -> None:
        for events in self._waiters.values():
            for event in events:
                event.set()

    async def wait_final(self, channel: str, load: Callable[[], Awaitable[T | None]], wait_s: float) -> T | None:
        """`load()` once it returns a final record (or None: gone), or its last value after `wait_s`."""
        deadline = time.monotonic() + wait_s
        event = asyncio.Event()
        self._waiters.setdefault(channel, set()).add(event)
        try:
            while True:
                event.clear()
                # Read after registering, so a finish between an earlier read and now is not missed.
                try:
                    result = await load()
                except RedisError:
                    if time.monotonic() + RECHECK_UNSUBSCRIBED_S >= deadline:
                        raise  # Redis down until the end of the wait: the route's 503
                    await asyncio.sleep(RECHECK_UNSUBSCRIBED_S)  # ride out a Redis restart
                    continue
                left = deadline - time.monotonic()
                if result is None or result["status"] in FINAL_STATUSES or left <= 0:
                    return result
                recheck = RECHECK_SUBSCRIBED_S if self.subscribed else RECHECK_UNSUBSCRIBED_S
                try:
                    await asyncio.wait_for(event.wait(), timeout=min(left, recheck))
                except TimeoutError:
                    pass
        finally:
            events = self._waiters.get(channel)
            if events is not None:
                events.discard(event)
                if not events:
                    del self._waiters[channel]


async def long_poll(
    waiters: CompletionWaiters, channel: str, load: Callable[[], Awaitable[T | None]], wait_s: float
) -> T | None:
    """The one long poll every `?wait=` route uses: the record, held until it is final or `wait_s`
    seconds have passed (None when there is no such record)."""
    result = await load()
    if result is None or result["status"] in FINAL_STATUSES or wait_s <= 0:
        return result
    return await waiters.wait_final(channel, load, wait_s)

"""Bench only: counts this process's Redis round trips, for bench/perf.py's per-assessment figures.

bench/perf.py puts this folder first on the PYTHONPATH of the processes it starts (the API, the
workers) and sets BENCH_REDIS_RTT_DIR; Python then imports this module at start-up. Every call of
redis-py's `send_packed_command` (sync and asyncio) is one round trip: a single command, or a
whole pipeline or MULTI/EXEC block, is written in one call and its replies read after it. The
count goes to `$BENCH_REDIS_RTT_DIR/<pid>.json` every 50 ms. Without the variable it does nothing.
"""

from __future__ import annotations

import os

RTT_DIR = os.environ.get("BENCH_REDIS_RTT_DIR")


def _install(directory: str) -> None:
    import json
    import threading

    import redis.asyncio.connection as async_connection
    import redis.connection as sync_connection

    lock = threading.Lock()
    count = [0]

    def bump() -> None:
        with lock:
            count[0] += 1

    sync_send = sync_connection.AbstractConnection.send_packed_command
    async_send = async_connection.AbstractConnection.send_packed_command

    def counted_send(self, command, check_health=True):
        bump()
        return sync_send(self, command, check_health)

    async def counted_async_send(self, command, check_health=True):
        bump()
        return await async_send(self, command, check_health)

    sync_connection.AbstractConnection.send_packed_command = counted_send  # type: ignore[method-assign]
    async_connection.AbstractConnection.send_packed_command = counted_async_send  # type: ignore[method-assign]

    def write() -> None:
        path = os.path.join(directory, f"{os.getpid()}.json")
        last = -1
        while True:
            with lock:
                now = count[0]
            if now != last:
                with open(path + ".tmp", "w") as f:
                    json.dump({"round_trips": now}, f)
                os.replace(path + ".tmp", path)
                last = now
            threading.Event().wait(0.05)

    def start() -> None:
        threading.Thread(target=write, name="bench-redis-rtt", daemon=True).start()

    def forked() -> None:  # a forked child (RQ's work horse) counts its own round trips
        count[0] = 0
        start()

    os.register_at_fork(after_in_child=forked)
    start()


if RTT_DIR:
    _install(RTT_DIR)

"""Redis SIGKILLed and started again, with the persistence the compose file uses (append-only
file, fsync every second): every assessment acknowledged with 202 before the fault reaches a
final status after it; while Redis is down the API answers 503, never a 5xx of its own or a hang.

What the fsync policy leaves (docs/reliability.md): Redis write(2)s the append-only file before
it sends the replies of each event-loop turn, so a killed redis-server *process* loses no
acknowledged write (the kernel's page cache survives it); `test_killed_process_loses_no_acknowledged_write`
checks exactly that, with `aof_delayed_fsync` showing that Redis did not postpone a write. A
*machine* crash loses what was not yet fsynced: up to ~1 s of acknowledged writes (2 s when a slow
disk made Redis postpone the write), which no test on one machine can show.
"""

from __future__ import annotations

import time

import httpx
import pytest
from redis import Redis
from relsupport import ALVA, final_stats, start_stack, statuses_in_redis, submit, trajectory, wait_final
from support import ROOT, wait_until

from alva.redis_server import EmbeddedRedis

FAST_RECOVERY = {"ALVA_JOB_HEARTBEAT_S": "1", "ALVA_MAINTENANCE_INTERVAL_S": "2"}


def compose_redis_flags() -> list[str]:
    """The persistence flags of docker-compose.yml's redis command (the tests run the same)."""
    text = (ROOT / "docker-compose.yml").read_text()
    line = next(line for line in text.splitlines() if '"redis-server"' in line)
    return [flag for flag in ("--appendonly", "yes", "--appendfsync", "everysec") if f'"{flag}"' in line]


@pytest.fixture
def persistent_redis(tmp_path):
    assert compose_redis_flags() == ["--appendonly", "yes", "--appendfsync", "everysec"]
    servers = [EmbeddedRedis(tmp_path / "redis", persist=True).start()]  # the same flags
    yield servers
    for server in servers:
        server.stop()


def kill_and_restart(servers: list[EmbeddedRedis], down_s: float, while_down=None) -> EmbeddedRedis:
    old = servers[-1]
    old.process.kill()
    old.process.wait(10)
    began = time.monotonic()
    if while_down:
        while_down()
    time.sleep(max(0.0, down_s - (time.monotonic() - began)))
    new = EmbeddedRedis(old.data_dir, port=old.port, persist=True).start()
    servers.append(new)
    return new


def test_killed_process_loses_no_acknowledged_write(persistent_redis):
    server = persistent_redis[0]
    r = Redis.from_url(server.url)
    acked = 0
    for _ in range(5000):
        acked = r.incr("counter")  # each reply is an acknowledgement
    r.rpush("log", *range(1000))
    info = r.info("persistence")
    assert info["aof_enabled"] == 1 and info["aof_delayed_fsync"] == 0
    restarted = kill_and_restart(persistent_redis, down_s=0)  # SIGKILL well inside the fsync second
    r = Redis.from_url(restarted.url)
    assert int(r.get("counter")) == acked == 5000
    assert r.llen("log") == 1000


class RestartPolicy:
    """What compose's `restart: unless-stopped` does for the worker containers: a worker process
    that exited is started again (bounded: at most `limit` restarts)."""

    def __init__(self, stack, limit: int = 8):
        self.stack, self.limit, self.restarts = stack, limit, 0

    def poll(self) -> None:
        for i, (name, process) in enumerate(self.stack.supervisor.children):
            if name.startswith("worker") and process.poll() is not None and self.restarts < self.limit:
                self.restarts += 1
                self.stack.supervisor.start(f"{name} (restarted)", ALVA + ["worker", "-n", "1"], self.stack.env)
                self.stack.supervisor.children[i] = (f"exited {name}", process)


def restart_scenario(server, persistent_redis, fake_vlm, tmp_path, restart_workers: bool) -> tuple[dict, list, int]:
    """12 assessments acknowledged, Redis SIGKILLed 2 s with work queued and running, restarted:
    the final results, what clients saw while it was down, and how many workers were restarted."""
    fake_vlm.stage1_latency_s = 0.3
    log = open(tmp_path / "stack.log", "w")
    stack = start_stack(server.url, fake_vlm, workers=2, env=FAST_RECOVERY, log=log, separate_workers=True)
    policy = RestartPolicy(stack)
    try:
        with httpx.Client(base_url=stack.url, timeout=10) as client:
            accepted = [submit(client, trajectory(12, instruction=f"task {i}", seed=i)) for i in range(12)]
            wait_until(lambda: any(s != "queued" for s in statuses_in_redis(server.url, stack.prefix).values()), 20)
            before = statuses_in_redis(server.url, stack.prefix)
            assert set(before) == set(accepted) and "queued" in before.values()
            refused = []

            def while_down():  # clients get a clear 503, at once, and nothing is stored
                r = client.post("/assess", files={"trajectory": ("t.npz", trajectory(3))})
                refused.append((r.status_code, r.json()["detail"]))
                r = client.get(f"/assess/{accepted[0]}")
                refused.append((r.status_code, r.json()["detail"]))

            kill_and_restart(persistent_redis, down_s=2.0, while_down=while_down)
            if not restart_workers:  # on their own, the workers must still be there a little later
                time.sleep(3)
                exited = [
                    name for name, p in stack.supervisor.children if name.startswith("worker") and p.poll() is not None
                ]
                assert not exited, f"{exited} exited when Redis went away"
            results = {}
            deadline = time.monotonic() + 60
            for aid in accepted:
                while aid not in results:
                    if restart_workers:
                        policy.poll()
                    try:
                        results[aid] = wait_final(
                            client, aid, timeout_s=min(2.0, max(0.1, deadline - time.monotonic()))
                        )
                    except AssertionError:
                        if time.monotonic() > deadline:
                            raise
            assert statuses_in_redis(server.url, stack.prefix).keys() == set(accepted)  # the refused POST left nothing
            assert final_stats(server.url, stack.prefix) == {"done": len(accepted)}
            if restart_workers:
                policy.poll()
            assert wait_final(client, submit(client, trajectory(3)), 30)["status"] == "done"  # and it goes on working
        return results, refused, policy.restarts
    finally:
        stack.supervisor.stop()
        log.close()


def test_every_acknowledged_assessment_ends_final_after_a_redis_restart(persistent_redis, fake_vlm, tmp_path):
    results, refused, restarts = restart_scenario(
        persistent_redis[0], persistent_redis, fake_vlm, tmp_path, restart_workers=True
    )
    assert [code for code, _ in refused] == [503, 503] and all("Redis" in detail for _, detail in refused)
    assert {r["status"] for r in results.values()} == {"done"} and {r["score"] for r in results.values()} == {3}
    print(f"worker processes restarted after the Redis restart: {restarts}")


def test_workers_ride_out_a_redis_restart_by_themselves(persistent_redis, fake_vlm, tmp_path):
    results, _, _ = restart_scenario(persistent_redis[0], persistent_redis, fake_vlm, tmp_path, restart_workers=False)
    assert {r["status"] for r in results.values()} == {"done"}


def test_assessment_acknowledged_just_before_the_kill_survives(persistent_redis, fake_vlm, tmp_path):
    server = persistent_redis[0]
    stack = start_stack(server.url, fake_vlm, workers=0)  # no worker yet: the record is all there is
    try:
        with httpx.Client(base_url=stack.url, timeout=10) as client:
            aid = submit(client, trajectory(12))
            restarted = kill_and_restart(persistent_redis, down_s=0)  # within milliseconds of the 202
            assert statuses_in_redis(restarted.url, stack.prefix) == {aid: "queued"}
            with httpx.Client() as probe:
                wait_until(lambda: probe.get(f"{stack.url}/assess/{aid}").status_code == 200, 10)
            stack.supervisor.start("workers", ALVA + ["worker", "-n", "1"], stack.env)
            result = wait_final(client, aid, timeout_s=30)
        assert result["status"] == "done" and len(result["segments"]) == 2
    finally:
        stack.supervisor.stop()

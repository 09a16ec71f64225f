"""Soak: many trajectories from many concurrent clients against a fake VLM that fails a set share
of its calls, with a worker, Redis and the API killed (SIGKILL) and restarted along the way. Every
assessment is counted: the final statuses must add up to the number accepted, none lost or stuck.

    python bench/soak.py                                  # the full soak: 1,000 trajectories, 32 clients
    python bench/soak.py --trajectories 150 --clients 12  # the bounded form tests/reliability runs

Starts, on loopback only: a redis-server with the compose file's persistence (append-only file,
fsync every second), the fake OpenAI-compatible VLM of the tests (alva/testing/fakevlm.py), `alva serve`
and W single `alva worker` processes, with a restart policy like compose's `restart:
unless-stopped` for the workers (a worker that exits is started again). Each client posts a
trajectory, waits for its result, then posts the next, as a trainer does; a POST that fails on a
transport error or a 503 is retried (bounded), as a trainer would. Faults are injected once the
given share of trajectories has been accepted:

- `worker`: one worker process SIGKILLed (its job is found abandoned and runs again);
- `redis`: redis-server SIGKILLed, started again 1 s later on the same files;
- `api`: the API SIGKILLed, started again 1 s later on the same port.

Writes bench/results/soak.json (or --out) and prints a summary. Stops everything it started.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import httpx

from alva.processes import Supervisor
from alva.redis_server import EmbeddedRedis
from alva.store import FINAL_STATUSES
from alva.testing import ALVA, FakeVLM, Fault, action_names, clean_env, make_frames, npz_bytes, start_api, start_stack

ROOT = Path(__file__).resolve().parent.parent
FAULTS = {"worker": 0.25, "redis": 0.5, "api": 0.75}  # fault -> share of trajectories accepted before it
VLM_FAULTS = [
    Fault(status=503),
    Fault(status=500),
    Fault(status=429, retry_after="0.2"),
    Fault(status=429),
    Fault(reset=True),
]


class Soak:
    def __init__(
        self,
        trajectories: int,
        clients: int,
        workers: int,
        fail_share: float,
        faults: list[str],
        vlm_latency_s: float,
        data_dir: Path,
        timeout_s: float,
        seed: int = 0,
    ):
        self.n, self.clients, self.workers, self.faults = trajectories, clients, workers, faults
        self.timeout_s, self.data_dir = timeout_s, data_dir
        self.fake = FakeVLM(stage1_latency_s=vlm_latency_s, stage2_latency_s=vlm_latency_s, seed=seed)
        self.fake.fail_share, self.fake.share_fault = fail_share, VLM_FAULTS
        self.redis: EmbeddedRedis | None = None
        self.supervisor = Supervisor(grace_s=10)  # replaced by the stack's own once started
        self.url = ""
        self.lock = threading.Lock()
        self.next_index = 0
        self.accepted: dict[str, int] = {}  # id -> trajectory index
        self.results: dict[str, str] = {}  # id -> final status seen by its client
        self.latencies: list[float] = []  # seconds from the 202 to the final status, as a client saw it
        self.client_errors: Counter = Counter()
        self.post_retries = 0
        self.worker_restarts = 0
        self.injected: list[dict] = []

    # --- processes ------------------------------------------------------------------------
    def env(self) -> dict:
        env = clean_env()
        env.update(
            ALVA_REDIS_URL=self.redis.url,
            ALVA_KEY_PREFIX=self.prefix,
            ALVA_VLM_PROVIDER="openai",
            ALVA_VLM_BASE_URL=self.fake.base_url,
            ALVA_VLM_MODEL="fake-vlm",
            ALVA_VLM_TIMEOUT_S="5",
            ALVA_VLM_MAX_ATTEMPTS="5",
            ALVA_VLM_BACKOFF_S="0.05",
            ALVA_VLM_BACKOFF_MAX_S="0.5",
            ALVA_JOB_HEARTBEAT_S="1",
            ALVA_MAINTENANCE_INTERVAL_S="2",
            ALVA_LOG_LEVEL="WARNING",
            PYTHONUNBUFFERED="1",
            PYTHONWARNINGS="ignore",
        )
        return env

    def start(self) -> None:
        self.prefix = f"soak{uuid.uuid4().hex[:8]}"
        self.fake.start()
        self.redis = EmbeddedRedis(self.data_dir / "redis", persist=True).start()
        self.log = open(self.data_dir / "stack.log", "w")
        stack = start_stack(self.env(), workers=self.workers, separate_workers=True, log=self.log)
        self.supervisor, self.url, self.port = stack.supervisor, stack.url, int(stack.url.rsplit(":", 1)[1])

    def start_api(self) -> None:
        start_api(self.supervisor, self.env(), self.port, log=self.log)

    def restart_exited_workers(self) -> None:
        for i, (name, process) in enumerate(self.supervisor.children):
            if name.startswith("worker") and process.poll() is not None:
                self.worker_restarts += 1
                self.supervisor.children[i] = (f"exited {name}", process)
                self.supervisor.start(name, ALVA + ["worker", "-n", "1"], self.env(), log=self.log)

    def stop(self) -> None:
        self.supervisor.stop()
        if self.redis:
            self.redis.stop()
        self.fake.stop()
        self.log.close()

    # --- faults ---------------------------------------------------------------------------
    def inject(self, fault: str) -> None:
        began = time.monotonic()
        with self.lock:
            at = len(self.accepted)
        if fault == "worker":
            (name, victim) = next(
                (n, p) for n, p in self.supervisor.children if n.startswith("worker") and p.poll() is None
            )
            os.kill(victim.pid, signal.SIGKILL)
            victim.wait(10)
        elif fault == "redis":
            old = self.redis
            old.process.kill()
            old.process.wait(10)
            time.sleep(1.0)
            self.redis = EmbeddedRedis(old.data_dir, port=old.port, persist=True).start()
        elif fault == "api":
            (api,) = [p for n, p in self.supervisor.children if n == "api" and p.poll() is None]
            os.kill(api.pid, signal.SIGKILL)
            api.wait(10)
            time.sleep(1.0)
            self.supervisor.children = [(("exited api" if p is api else n), p) for n, p in self.supervisor.children]
            self.start_api()
        self.injected.append({"fault": fault, "after_accepted": at, "took_s": round(time.monotonic() - began, 2)})

    # --- clients --------------------------------------------------------------------------
    def take(self) -> int | None:
        with self.lock:
            if self.next_index >= self.n:
                return None
            self.next_index += 1
            return self.next_index - 1

    def post(self, client: httpx.Client, index: int) -> str | None:
        npz = npz_bytes(make_frames(12, seed=index), action_names(11), f"trajectory {index}: pick up the ball")
        for _attempt in range(120):  # ~1 min of retries at most, then the trajectory is given up
            try:
                r = client.post("/assess", files={"trajectory": ("t.npz", npz)}, data={"options": '{"cache": false}'})
                if r.status_code == 202:
                    return r.json()["id"]
                kind = f"POST {r.status_code}"
            except httpx.TransportError as exc:
                kind = f"POST {type(exc).__name__}"
            with self.lock:
                self.client_errors[kind] += 1
                self.post_retries += 1
            time.sleep(0.5)
        return None

    def wait(self, client: httpx.Client, aid: str) -> str:
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            try:
                r = client.get(f"/assess/{aid}", params={"wait": 20})
                if r.status_code == 200 and r.json()["status"] in FINAL_STATUSES:
                    return r.json()["status"]
                if r.status_code != 200:
                    with self.lock:
                        self.client_errors[f"GET {r.status_code}"] += 1
            except httpx.TransportError as exc:
                with self.lock:
                    self.client_errors[f"GET {type(exc).__name__}"] += 1
            time.sleep(0.2)
        return "not final"

    def client_loop(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30) as client:
            while (index := self.take()) is not None:
                aid = self.post(client, index)
                if aid is None:
                    continue
                accepted_at = time.monotonic()
                with self.lock:
                    self.accepted[aid] = index
                status = self.wait(client, aid)
                with self.lock:
                    self.results[aid] = status
                    self.latencies.append(time.monotonic() - accepted_at)

    # --- the run --------------------------------------------------------------------------
    def run(self) -> dict:
        self.start()
        began = time.monotonic()
        try:
            threads = [threading.Thread(target=self.client_loop, daemon=True) for _ in range(self.clients)]
            for t in threads:
                t.start()
            pending = sorted(((FAULTS[f], f) for f in self.faults), reverse=True)
            while any(t.is_alive() for t in threads) and time.monotonic() - began < self.timeout_s:
                with self.lock:
                    progress = len(self.accepted) / self.n
                if pending and progress >= pending[-1][0]:
                    self.inject(pending.pop()[1])
                self.restart_exited_workers()
                time.sleep(0.1)
            for t in threads:
                t.join(5)
            wall = time.monotonic() - began
            return self.count(wall)
        finally:
            self.stop()

    def count(self, wall_s: float) -> dict:
        from redis import Redis

        from alva import records as alva_records
        from alva.store import Keys

        r, keys = Redis.from_url(self.redis.url), Keys(self.prefix)
        records = alva_records.all_statuses(r, keys)
        stats = alva_records.final_counts(r, keys)
        seen = Counter(self.results.values())
        lost = sorted(set(self.accepted) - set(records))
        stuck = sorted(aid for aid, s in records.items() if s not in FINAL_STATUSES)
        calls = self.fake.calls
        latency = sorted(self.latencies) or [0.0]
        return {
            "trajectories": self.n,
            "clients": self.clients,
            "workers": self.workers,
            "vlm_fail_share": self.fake.fail_share,
            "faults": self.injected,
            "accepted": len(self.accepted),
            "given_up": self.n - len(self.accepted),
            "final_seen_by_clients": dict(seen),
            "final_statuses_in_redis": dict(Counter(records.values())),
            "final_counter_stats_final": stats,
            "records_in_redis": len(records),
            "accepted_with_202_lost": len(set(records) - set(self.accepted)),
            "lost": len(lost),
            "stuck": len(stuck),
            "not_final_for_client": seen.get("not final", 0),
            "client_errors": dict(self.client_errors),
            "post_retries": self.post_retries,
            "worker_restarts": self.worker_restarts,
            "vlm_calls": len(calls),
            "vlm_faults_injected": sum(1 for c in calls if c.fault is not None),
            "accepted_to_final_s": {
                "p50": round(latency[len(latency) // 2], 2),
                "p99": round(latency[int(len(latency) * 0.99)], 2),
                "max": round(latency[-1], 2),
            },
            "wall_s": round(wall_s, 1),
            "assessments_per_s": round(len(self.accepted) / wall_s, 2),
            "lost_ids": lost[:20],
            "stuck_ids": stuck[:20],
        }


def run_soak(
    trajectories: int = 1000,
    clients: int = 32,
    workers: int = 4,
    fail_share: float = 0.1,
    faults: list[str] | None = None,
    vlm_latency_s: float = 0.05,
    timeout_s: float = 1800,
    seed: int = 0,
) -> dict:
    with tempfile.TemporaryDirectory(prefix="alva-soak-") as tmp:
        soak = Soak(
            trajectories,
            clients,
            workers,
            fail_share,
            list(FAULTS) if faults is None else faults,
            vlm_latency_s,
            Path(tmp),
            timeout_s,
            seed,
        )
        return soak.run()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=1000)
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument(
        "--fail-share", type=float, default=0.1, help="share of VLM calls that fail (503, 500, 429, reset)"
    )
    parser.add_argument("--faults", default="worker,redis,api", help="comma-separated: worker, redis, api (or none)")
    parser.add_argument("--vlm-latency", type=float, default=0.05, help="seconds per fake VLM call")
    parser.add_argument("--timeout", type=float, default=1800)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = parser.parse_args()
    faults = [] if args.faults == "none" else args.faults.split(",")
    result = run_soak(
        args.trajectories, args.clients, args.workers, args.fail_share, faults, args.vlm_latency, args.timeout
    )
    result["command"] = "python bench/soak.py " + " ".join(sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k not in ("lost_ids", "stuck_ids")}, indent=2))
    ok = (
        result["lost"] == 0
        and result["stuck"] == 0
        and sum(result["final_statuses_in_redis"].values()) == result["records_in_redis"]
    )
    print("PASS: every accepted assessment reached a final status" if ok else "FAIL: assessments lost or stuck")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()

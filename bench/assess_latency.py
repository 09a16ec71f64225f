"""POST-to-result time of one trajectory, for several worker counts, against a fake VLM.

Starts a Redis, the fake OpenAI-compatible VLM (L1 seconds per Stage-1 call, L2 per Stage-2
call), `alva serve` and `alva worker -n W`, then submits the trajectory `--repeats` times, one
after another, and reports the time from POST to a final result (p50 and max). Everything runs
on loopback and is stopped at the end.

    python bench/assess_latency.py --workers 1 8 --l1 1 --l2 1

Writes bench/results/assess_latency.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from alva.processes import Supervisor  # noqa: E402
from alva.redis_server import EmbeddedRedis, free_port  # noqa: E402
from fakevlm import FakeVLM  # noqa: E402


def wait_ready(url: str, workers: int, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            r = httpx.get(url + "/readyz", timeout=1)
            if r.status_code == 200 and r.json()["workers"] >= workers:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("the stack did not become ready")


def run_one(redis_url: str, fake: FakeVLM, workers: int, trajectory: bytes, repeats: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    env.update(
        ALVA_REDIS_URL=redis_url, ALVA_KEY_PREFIX=f"bench{uuid.uuid4().hex[:8]}", ALVA_VLM_PROVIDER="openai",
        ALVA_VLM_BASE_URL=fake.base_url, ALVA_VLM_MODEL="fake-vlm",
    )
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    supervisor = Supervisor(grace_s=10)
    try:
        supervisor.start("api", [sys.executable, "-m", "alva", "serve", "--port", str(port), "--log-level", "warning"], env)
        supervisor.start("workers", [sys.executable, "-m", "alva", "worker", "-n", str(workers)], env | {"PYTHONWARNINGS": "ignore"})
        wait_ready(url, workers)
        times, posts = [], []
        with httpx.Client(base_url=url, timeout=120) as client:
            for _ in range(repeats):
                began = time.perf_counter()
                r = client.post("/assess", files={"trajectory": ("t.npz", trajectory)})
                posts.append(time.perf_counter() - began)
                r.raise_for_status()
                result = client.get(f"/assess/{r.json()['id']}", params={"wait": 110}).json()
                times.append(time.perf_counter() - began)
                assert result["status"] == "done", result
        return {
            "workers": workers, "segments": len(result["segments"]), "repeats": repeats,
            "p50_s": round(statistics.median(times), 3), "max_s": round(max(times), 3),
            "post_p50_ms": round(statistics.median(posts) * 1000, 1),
        }
    finally:
        supervisor.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--l1", type=float, default=1.0, help="seconds per Stage-1 call")
    parser.add_argument("--l2", type=float, default=1.0, help="seconds per Stage-2 call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--trajectory", type=Path, default=ROOT / "examples" / "pickup_key_random.npz")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "assess_latency.json")
    args = parser.parse_args()

    trajectory = args.trajectory.read_bytes()
    fake = FakeVLM(stage1_latency_s=args.l1, stage2_latency_s=args.l2).start()
    redis = EmbeddedRedis(Path(tempfile.mkdtemp()), persist=False).start()
    try:
        rows = [run_one(redis.url, fake, w, trajectory, args.repeats) for w in args.workers]
    finally:
        redis.stop()
        fake.stop()
    report = {"l1_s": args.l1, "l2_s": args.l2, "trajectory": args.trajectory.name, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"trajectory {args.trajectory.name}, L1 = {args.l1} s, L2 = {args.l2} s\n")
    print("| workers | segments | POST to result p50 (s) | max (s) | POST p50 (ms) |")
    print("|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['workers']} | {row['segments']} | {row['p50_s']} | {row['max_s']} | {row['post_p50_ms']} |")


if __name__ == "__main__":
    main()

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
import statistics
import tempfile
import time
import uuid
from pathlib import Path

import httpx

from alva.redis_server import EmbeddedRedis
from alva.testing import FakeVLM, clean_env, start_stack

ROOT = Path(__file__).resolve().parent.parent


def run_one(redis_url: str, fake: FakeVLM, workers: int, trajectory: bytes, repeats: int) -> dict:
    env = clean_env() | {"ALVA_KEY_PREFIX": f"bench{uuid.uuid4().hex[:8]}", "PYTHONWARNINGS": "ignore"}
    with start_stack(env, redis_url=redis_url, vlm=fake, workers=workers) as stack:
        url = stack.url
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
            "workers": workers,
            "segments": len(result["segments"]),
            "repeats": repeats,
            "p50_s": round(statistics.median(times), 3),
            "max_s": round(max(times), 3),
            "post_p50_ms": round(statistics.median(posts) * 1000, 1),
        }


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

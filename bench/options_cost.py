"""The wall-clock cost of each Stage-2 option over a plain assessment, against the fake VLM.

Starts a Redis, the fake OpenAI-compatible VLM (a simulated VLM: L1 seconds per Stage-1 call, L2
per Stage-2 request, whatever its `n`), `alva serve` and `alva worker -n W`, then assesses one
trajectory of K segments under each option, `--repeats` times one after another with the cache
off (`cache: false`, so every call is made), and reports the time from POST to the final result
(p50), its excess over the plain assessment, and the Stage-2 requests the fake VLM answered.
Everything runs on loopback and is stopped at the end.

    python bench/options_cost.py --l1 0.5 --l2 0.2

Writes bench/results/options_cost.json and prints a Markdown table (also saved as options_cost.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
import uuid
from pathlib import Path

import httpx

from alva.redis_server import EmbeddedRedis
from alva.testing import FakeVLM, action_names, clean_env, make_frames, npz_bytes, start_stack

ROOT = Path(__file__).resolve().parent.parent

CONFIGS: list[tuple[str, dict, dict]] = [  # (name, options, fake VLM settings)
    ("plain", {}, {}),
    ("samples: 5 (one request, n = 5)", {"samples": 5}, {}),
    ("samples: 5 (n refused: 5 requests)", {"samples": 5}, {"accept_n": False}),
    ("distribution", {"distribution": True}, {}),
    ("progress", {"progress": True}, {}),
    ("explain", {"explain": True}, {}),
    ("influence", {"influence": True}, {}),
    (
        "all five",
        {"samples": 5, "distribution": True, "progress": True, "explain": True, "influence": True},
        {},
    ),
]


def run(client: httpx.Client, fake: FakeVLM, trajectory: bytes, options: dict, repeats: int) -> tuple[list, int]:
    times = []
    before = len(fake.stage_calls(2))
    for _ in range(repeats):
        began = time.perf_counter()
        data = {"options": json.dumps(options | {"cache": False})}
        r = client.post("/assess", files={"trajectory": ("t.npz", trajectory)}, data=data)
        r.raise_for_status()
        result = client.get(f"/assess/{r.json()['id']}", params={"wait": 110}).json()
        times.append(time.perf_counter() - began)
        assert result["status"] == "done", result
    return times, (len(fake.stage_calls(2)) - before) // repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--l1", type=float, default=0.5, help="seconds per Stage-1 call")
    parser.add_argument("--l2", type=float, default=0.2, help="seconds per Stage-2 request")
    parser.add_argument("--segments", type=int, default=4, help="K (F = 10 frames a segment)")
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "options_cost.json")
    args = parser.parse_args()

    num_frames = 9 * args.segments + 1
    trajectory = npz_bytes(make_frames(num_frames), action_names(num_frames - 1), "pick up the ball")
    fake = FakeVLM(stage1_latency_s=args.l1, stage2_latency_s=args.l2).start()
    redis = EmbeddedRedis(Path(tempfile.mkdtemp()), persist=False).start()
    rows = []
    try:
        env = clean_env() | {"ALVA_KEY_PREFIX": f"bench{uuid.uuid4().hex[:8]}", "PYTHONWARNINGS": "ignore"}
        with start_stack(env, redis_url=redis.url, vlm=fake, workers=args.workers) as stack:
            with httpx.Client(base_url=stack.url, timeout=120) as client:
                run(client, fake, trajectory, {}, 1)  # warm-up: imports, connections
                for name, options, fake_settings in CONFIGS:
                    fake.accept_n = fake_settings.get("accept_n", True)
                    times, requests = run(client, fake, trajectory, options, args.repeats)
                    rows.append(
                        {
                            "config": name,
                            "options": options,
                            "p50_s": round(statistics.median(times), 3),
                            "max_s": round(max(times), 3),
                            "stage2_requests": requests,
                        }
                    )
    finally:
        redis.stop()
        fake.stop()
    plain = rows[0]["p50_s"]
    for row in rows:
        row["over_plain_s"] = round(row["p50_s"] - plain, 3)
    report = {
        "vlm": "simulated (alva.testing.fakevlm: fixed latencies, scripted answers)",
        "l1_s": args.l1,
        "l2_s": args.l2,
        "segments": args.segments,
        "workers": args.workers,
        "repeats": args.repeats,
        "cpus": os.cpu_count(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    lines = [
        f"Simulated VLM (fake, L1 = {args.l1} s, L2 = {args.l2} s), K = {args.segments} segments, "
        f"{args.workers} workers, p50 of {args.repeats}, cache off, on a shared {os.cpu_count()}-CPU machine.",
        "",
        "| option | POST to result p50 (s) | over plain (s) | Stage-2 requests |",
        "|---|---|---|---|",
    ]
    lines += [f"| {r['config']} | {r['p50_s']} | {r['over_plain_s']:+} | {r['stage2_requests']} |" for r in rows]
    text = "\n".join(lines)
    args.out.with_suffix(".md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

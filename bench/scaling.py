"""The scaling model's figures: what one Redis and one API process can carry, from measurements.

    python bench/perf.py --only latency post   # first: the per-assessment costs (results/perf.json)
    python bench/scaling.py                    # then: redis-benchmark on this machine, and the model

Reads from bench/results/perf.json the costs that bench/perf.py measured for one 51-frame
assessment (Redis commands, round trips and bytes; the API's CPU per POST and per GET), runs
`redis-benchmark` (from the redis-tools package) against a fresh local redis-server, and prints
and writes (bench/results/scaling.json) the ceilings that follow. docs/scaling.md explains the
model.

Redis time per assessment is modelled as commands x t_cmd + round trips x t_rt + bytes x t_byte,
with t_cmd and t_rt solved from small SETs unpipelined (one command a round trip) and pipelined
16 deep, and t_byte from SETs of a frame's size. redis-benchmark's client runs on the same cores
as the server here, so these rates are a lower bound for a Redis on its own machine.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from alva.redis_server import EmbeddedRedis, redis_binary
from alva.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
DAY_S = 24 * 3600


def benchmark(port: int, *args: str, requests: int = 200_000, clients: int = 32, runs: int = 3) -> float:
    """Requests per second of one redis-benchmark test (the first CSV row), the best of `runs`:
    the machine is shared, and the ceiling is what Redis can do when it gets the cores."""
    best = 0.0
    for _ in range(runs):
        out = subprocess.run(
            ["redis-benchmark", "-p", str(port), "-n", str(requests), "-c", str(clients), "--csv", *args],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        best = max(best, float(next(csv.DictReader(io.StringIO(out)))["rps"]))
    return best


def measure_redis(requests: int) -> dict:
    server = EmbeddedRedis(Path(tempfile.mkdtemp(prefix="alva-scaling-redis-")), persist=False).start()
    try:
        version = subprocess.run([redis_binary(), "--version"], capture_output=True, text=True).stdout.split()[2]
        small_p1 = benchmark(server.port, "-t", "set", "-d", "32", "-P", "1", requests=requests)
        small_p16 = benchmark(server.port, "-t", "set", "-d", "32", "-P", "16", requests=requests)
        frame_p16 = benchmark(server.port, "-t", "set", "-d", "8600", "-P", "16", requests=requests // 4)
        hset_p16 = benchmark(server.port, "-t", "hset", "-P", "16", requests=requests)
        rpush_p16 = benchmark(server.port, "-t", "rpush", "-P", "16", requests=requests)
    finally:
        server.stop()
        shutil.rmtree(server.data_dir, ignore_errors=True)
    # 1/p1 = t_cmd + t_rt; 1/p16 = t_cmd + t_rt / 16
    t_rt = (1 / small_p1 - 1 / small_p16) * 16 / 15
    t_cmd = 1 / small_p16 - t_rt / 16
    t_byte = max(0.0, (1 / frame_p16 - 1 / small_p16) / (8600 - 32))
    return {
        "redis_server": version,
        "set_32B_unpipelined_per_s": round(small_p1),
        "set_32B_pipelined16_per_s": round(small_p16),
        "set_8600B_pipelined16_per_s": round(frame_p16),
        "hset_pipelined16_per_s": round(hset_p16),
        "rpush_pipelined16_per_s": round(rpush_p16),
        "t_cmd_us": round(t_cmd * 1e6, 3),
        "t_round_trip_us": round(t_rt * 1e6, 3),
        "t_byte_ns": round(t_byte * 1e9, 4),
        "bytes_per_s": round(frame_p16 * 8600),
    }


def model(perf: dict, redis: dict, settings: Settings) -> dict:
    rows = {r["name"]: r for r in perf["rows"]}
    one = rows["latency"]["uploads"]["frames"]
    counts, stored = one["redis_per_assessment"], one["redis_bytes_per_assessment"]
    post = rows["post"]
    written = stored["total"]  # every byte stored is written once (frames by the API, composites by workers)
    read = stored["frames"] + 2 * stored["frames"] / 10  # each segment reads its frames (boundaries twice)
    redis_s = (
        counts["commands"] * redis["t_cmd_us"] * 1e-6
        + counts["round_trips"] * redis["t_round_trip_us"] * 1e-6
        + (written + read) * redis["t_byte_ns"] * 1e-9
    )
    ttl = settings.data_ttl_s
    in_flight = stored["frames"] + stored["record"] + stored["rq_jobs"]  # before the composites exist
    cpu_post = post["api_cpu_per_post_ms"] / 1000
    cpu_get = post.get("api_cpu_per_get_ms", 0) / 1000
    return {
        "per_assessment": {
            "commands": counts["commands"],
            "round_trips": counts["round_trips"],
            "redis_bytes_stored": stored,
            "redis_time_ms": round(redis_s * 1000, 3),
        },
        "redis_ceiling_assessments_per_s": round(1 / redis_s, 1),
        "redis_ceiling_by_commands_only_per_s": round(1 / (counts["commands"] * redis["t_cmd_us"] * 1e-6), 1),
        "memory": {
            "data_ttl_s": ttl,
            "bytes_per_assessment_kept": stored["total"],
            "bytes_per_in_flight_assessment": in_flight,
            "kept_gb_at_1_per_s": round(stored["total"] * ttl / 1e9, 1),
            # What 64 GB of Redis sustains at this TTL, and at one day and one hour.
            "assessments_per_s_in_64_gb": {
                f"{ttl} s (ALVA_DATA_TTL_S)": round(64e9 / (stored["total"] * ttl), 3),
                "86400 s": round(64e9 / (stored["total"] * DAY_S), 2),
                "3600 s": round(64e9 / (stored["total"] * 3600), 1),
            },
        },
        "api": {
            "cpu_per_post_ms": post["api_cpu_per_post_ms"],
            "cpu_per_get_ms": post.get("api_cpu_per_get_ms"),
            # POST plus one GET ?wait= that returns the result: the cheapest a client can be.
            "cores_per_1000_trajectories_per_s": round(1000 * (cpu_post + cpu_get), 1),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=200_000, help="redis-benchmark requests per test")
    args = parser.parse_args()
    if shutil.which("redis-benchmark") is None:
        sys.exit("redis-benchmark is not on PATH: install redis-tools (apt-get install redis-tools)")
    perf = json.loads((RESULTS / "perf.json").read_text())
    redis = measure_redis(args.requests)
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "perf_json_date": perf["date"],
        "redis_benchmark": redis,
        "model": model(perf, redis, Settings()),
    }
    (RESULTS / "scaling.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

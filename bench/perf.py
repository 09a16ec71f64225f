"""The performance benchmark: latency, throughput, POST time, streaming and cache, each against its limit.

One command starts everything on loopback (a Redis, the fake OpenAI-compatible VLM of the tests
as its own process with L1 s per Stage-1 call and L2 s per Stage-2 call, `alva serve`,
`alva worker -n W`), runs the workloads, compares with a sequential reference (one process
summarising the segments one after another, then scoring, as the paper's script did) run in the
same run against the same fake VLM, and prints and writes the results:

    python bench/perf.py                      # every workload
    python bench/perf.py --only latency cache # some of them

Writes bench/results/perf.json and bench/results/perf.md.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
from PIL import Image

from alva.client import FINAL_STATUSES, write_npz
from alva.processes import Supervisor, descendants
from alva.redis_server import EmbeddedRedis, free_port
from alva.testing import Stack, clean_env, start_stack

ROOT = Path(__file__).resolve().parent.parent

EXAMPLE = ROOT / "examples" / "pickup_key_random.npz"  # 50 actions, 51 frames of 224x224: 6 segments
# The fake VLM's summaries name only the frame range, so Stage-2 prompts repeat across
# trajectories: every workload but `cache` turns the cache off to time real calls.
NO_CACHE = {"cache": False}


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024


def trajectory(seed: int, actions: int = 50) -> tuple[np.ndarray, list[str], str]:
    """The example episode, its length adjusted, every frame marked with the seed and its index, so
    no two trajectories (and no two segments) share a cache entry unless they are meant to."""
    data = np.load(EXAMPLE)
    frames = data["frames"]
    reps = -(-(actions + 1) // len(frames))
    frames = np.concatenate([frames] * reps)[: actions + 1].copy()
    for t in range(len(frames)):  # an 8x8 mark in the middle, away from the timestep label
        frames[t, 108:116, 108:116] = [seed % 256, (seed // 256) % 256, t % 256]
    names = (list(data["actions"]) * reps)[:actions]
    return frames, [str(a) for a in names], str(data["instruction"])


def npz(frames, actions, instruction) -> bytes:
    return write_npz(frames, actions, instruction, compress=False)  # uncompressed, as the figures were measured


def jpegs(frames) -> list[bytes]:
    out = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="JPEG", quality=90)
        out.append(buf.getvalue())
    return out


class Bench:
    def __init__(self, args):
        self.args = args
        self.redis = EmbeddedRedis(Path(tempfile.mkdtemp()), persist=False).start()
        self.fake_port = free_port()
        self.fake = None

    def fake_vlm(self, l1: float, l2: float) -> str:
        if self.fake:
            self.fake.stop()
        self.fake = Supervisor(grace_s=5)
        port = free_port()
        self.fake.start(
            "fake vlm",
            [
                sys.executable,
                "-m",
                "alva.testing.fakevlm",
                "--port",
                str(port),
                "--stage1-latency",
                str(l1),
                "--stage2-latency",
                str(l2),
            ],
            log=open(os.devnull, "w"),
        )
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                httpx.post(
                    f"http://127.0.0.1:{port}/v1/chat/completions",
                    json={"model": "x", "messages": [{"role": "user", "content": "ping"}]},
                    timeout=5,
                )
                break
            except httpx.HTTPError:
                time.sleep(0.1)
        return f"http://127.0.0.1:{port}/v1"

    def stack(self, workers: int, vlm_url: str, env: dict | None = None, api_processes: int = 1) -> Stack:
        """The API and W workers as P processes x T threads (`alva worker -n P --threads T`)."""
        environment = (
            clean_env() | {"ALVA_KEY_PREFIX": f"bench{uuid.uuid4().hex[:8]}", "ALVA_LOG_LEVEL": "WARNING"} | (env or {})
        )
        processes = min(self.args.worker_processes, workers) if workers else 0
        return start_stack(
            environment,
            redis_url=self.redis.url,
            vlm=vlm_url,
            workers=processes,
            worker_threads=-(-workers // processes) if workers else None,
            api_processes=api_processes,
            log=open(os.devnull, "w"),
            ready_timeout_s=90,
            grace_s=20,
        )

    def close(self):
        if self.fake:
            self.fake.stop()
        self.redis.stop()


def sequential_reference(vlm_url: str, frames, actions, instruction) -> float:
    """The paper's script: each segment summarised in turn, then the score; one process, no queue."""
    from alva.segments import split_segments
    from worker.composite import build_composite, encode_image
    from worker.prompts import stage1_prompt, stage2_prompt
    from worker.vlm.openai import OpenAIVLM

    vlm = OpenAIVLM(vlm_url, "fake-vlm")
    began = time.perf_counter()
    segments = split_segments(len(frames), 10)
    summaries = []
    for s in segments:
        bgr = [np.ascontiguousarray(f[..., ::-1]) for f in frames[s.frame_start : s.frame_end + 1]]
        image = encode_image(build_composite(bgr, list(range(s.frame_start, s.frame_end + 1)), 1536), "jpeg")
        prompt = stage1_prompt(instruction, actions[s.frame_start : s.frame_end], s.frame_start, s.frame_end, s.index)
        summaries.append((s.frame_start, s.frame_end, vlm.complete(prompt, [image], 512)))
    vlm.complete(stage2_prompt(instruction, summaries), [], 16)
    return time.perf_counter() - began


def post_npz(client: httpx.Client, payload: bytes, options: dict | None = None) -> dict:
    data = {"options": json.dumps(options)} if options else {}
    r = client.post("/assess", files={"trajectory": ("t.npz", payload)}, data=data)
    r.raise_for_status()
    return r.json()


def wait_final(client: httpx.Client, aid: str, timeout: float = 300) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = client.get(f"/assess/{aid}", params={"wait": 30}, timeout=40).json()
        if result["status"] in FINAL_STATUSES:
            return result
    raise RuntimeError(f"{aid} not final after {timeout} s")


# --- workloads -----------------------------------------------------------------------------


def latency(b: Bench) -> dict:
    l1, l2, workers, repeats = 2.0, 0.2, 8, b.args.repeats
    vlm = b.fake_vlm(l1, l2)
    frames, actions, instruction = trajectory(1)
    reference = statistics.median(sequential_reference(vlm, frames, actions, instruction) for _ in range(2))
    stack = b.stack(workers, vlm)
    times = []
    try:
        with httpx.Client(base_url=stack.url, timeout=60) as client:
            for i in range(repeats):
                payload = npz(*trajectory(100 + i))
                began = time.perf_counter()
                result = wait_final(client, post_npz(client, payload, NO_CACHE)["id"])
                times.append(time.perf_counter() - began)
                assert result["status"] == "done", result
    finally:
        stack.supervisor.stop()
    p50 = percentile(times, 50)
    return {
        "name": "latency",
        "workers": workers,
        "l1_s": l1,
        "l2_s": l2,
        "segments": 6,
        "repeats": repeats,
        "p50_s": round(p50, 3),
        "p95_s": round(percentile(times, 95), 3),
        "limit_s": round(1.15 * (l1 + l2), 3),
        "critical_path_s": l1 + l2,
        "sequential_reference_s": round(reference, 3),
        "speedup": round(reference / p50, 2),
        "speedup_target": 4.5,
        "met": p50 <= 1.15 * (l1 + l2) and reference / p50 >= 4.5,
    }


def throughput(b: Bench) -> dict:
    l1, l2, workers, count = 1.0, 0.2, 32, b.args.trajectories
    vlm = b.fake_vlm(l1, l2)
    payloads = [npz(*trajectory(1000 + i)) for i in range(count)]
    stack = b.stack(workers, vlm)
    try:
        pids = descendants(stack.pid("workers"))
        with httpx.Client(base_url=stack.url, timeout=120) as client:
            began = time.perf_counter()
            with ThreadPoolExecutor(8) as pool:
                ids = [a["id"] for a in pool.map(lambda p: post_npz(client, p, NO_CACHE), payloads)]
            peak_rss = rss_mb([stack.pid("workers"), *pids])
            results = [wait_final(client, aid, 900) for aid in ids]
            elapsed = time.perf_counter() - began
            peak_rss = max(peak_rss, rss_mb([stack.pid("workers"), *pids]))
    finally:
        stack.supervisor.stop()
    calls = sum(len(r["segments"]) + 1 for r in results)
    stage1_calls = sum(len(r["segments"]) for r in results)
    rate = calls / elapsed
    return {
        "name": "throughput",
        "workers": workers,
        "worker_processes": min(b.args.worker_processes, workers),
        "l1_s": l1,
        "l2_s": l2,
        "trajectories": count,
        "done": sum(r["status"] == "done" for r in results),
        "vlm_calls": calls,
        "elapsed_s": round(elapsed, 2),
        "calls_per_s": round(rate, 2),
        "limit_calls_per_s": round(workers / l1, 2),
        # Stage-2 calls are shorter than L1, so the ceiling is W / mean call time, not W / L1.
        "ceiling_calls_per_s": round(workers / ((stage1_calls * l1 + (calls - stage1_calls) * l2) / calls), 2),
        "share_of_limit": round(rate / (workers / l1), 3),
        "target_share": 0.85,
        "workers_rss_mb": round(peak_rss, 1),
        "rss_limit_mb": 3072,
        "met": rate >= 0.85 * workers / l1 and peak_rss <= 3072,
    }


def post_time(b: Bench) -> dict:
    clients, posts = 16, b.args.posts
    vlm = b.fake_vlm(0.0, 0.0)
    frames, actions, instruction = trajectory(5)
    files = [("frames", (f"{i:03d}.jpg", data, "image/jpeg")) for i, data in enumerate(jpegs(frames))]
    form = {"instruction": instruction, "actions": json.dumps(actions)}
    stack = b.stack(0, vlm, api_processes=b.args.api_processes)  # the API alone: what a POST costs it
    # The multipart body is built once, so the load generator (on the same cores) costs little.
    request = httpx.Client().build_request("POST", stack.url + "/assess", files=files, data=form)
    body, headers = request.read(), {"content-type": request.headers["content-type"]}
    times: list[float] = []
    try:
        with httpx.Client(base_url=stack.url, timeout=60) as client:
            serial = []
            for _ in range(20):
                began = time.perf_counter()
                client.post("/assess", content=body, headers=headers).raise_for_status()
                serial.append(time.perf_counter() - began)

        def one(_):
            with httpx.Client(base_url=stack.url, timeout=60) as client:
                mine = []
                for _ in range(posts // clients):
                    began = time.perf_counter()
                    r = client.post("/assess", content=body, headers=headers)
                    mine.append(time.perf_counter() - began)
                    assert r.status_code == 202, r.text
                return mine

        with ThreadPoolExecutor(clients) as pool:
            for mine in pool.map(one, range(clients)):
                times.extend(mine)
    finally:
        stack.supervisor.stop()
    p50, p99 = percentile(times, 50) * 1000, percentile(times, 99) * 1000
    return {
        "name": "post",
        "clients": clients,
        "posts": len(times),
        "frames": len(frames),
        "api_processes": b.args.api_processes,
        "serial_p50_ms": round(percentile(serial, 50) * 1000, 1),
        # With every client always waiting on a POST, a request queues behind the others:
        # p50 is bounded below by about clients x serial time / cores.
        "queueing_bound_ms": round(clients * percentile(serial, 50) * 1000 / (os.cpu_count() or 1), 1),
        "p50_ms": round(p50, 1),
        "p99_ms": round(p99, 1),
        "limit_p50_ms": 25,
        "limit_p99_ms": 100,
        "met": p50 <= 25 and p99 <= 100,
    }


def streaming(b: Bench) -> dict:
    l1, l2, workers, step_s = 2.0, 0.2, 8, 0.05
    vlm = b.fake_vlm(l1, l2)
    stack = b.stack(workers, vlm)
    rows = {}
    try:
        with httpx.Client(base_url=stack.url, timeout=60) as client:
            for length in (50, 200):
                times = []
                for repeat in range(b.args.stream_repeats):
                    frames, actions, instruction = trajectory(5000 + 10 * length + repeat, length)
                    encoded = jpegs(frames)
                    aid = client.post("/assess/stream", json={"instruction": instruction, "options": NO_CACHE}).json()[
                        "id"
                    ]
                    client.post(
                        f"/assess/{aid}/steps", files=[("frames", ("0.jpg", encoded[0], "image/jpeg"))]
                    ).raise_for_status()
                    for t, action in enumerate(actions):  # the episode runs: one step every step_s
                        began = time.perf_counter()
                        client.post(
                            f"/assess/{aid}/steps",
                            files=[("frames", (f"{t + 1}.jpg", encoded[t + 1], "image/jpeg"))],
                            data={"actions": json.dumps([action])},
                        ).raise_for_status()
                        time.sleep(max(0.0, step_s - (time.perf_counter() - began)))
                    began = time.perf_counter()
                    client.post(f"/assess/{aid}/close").raise_for_status()
                    result = wait_final(client, aid)
                    times.append(time.perf_counter() - began)
                    assert result["status"] == "done", result
                rows[length] = times
    finally:
        stack.supervisor.stop()
    limit = 1.2 * (l1 + l2)
    p50 = {n: round(percentile(t, 50), 3) for n, t in rows.items()}
    return {
        "name": "streaming",
        "workers": workers,
        "l1_s": l1,
        "l2_s": l2,
        "step_s": step_s,
        "repeats": b.args.stream_repeats,
        "close_to_result_p50_s": p50,
        "close_to_result_max_s": {n: round(max(t), 3) for n, t in rows.items()},
        "limit_s": round(limit, 3),
        "met": all(v <= limit for v in p50.values()),
    }


def metric_sum(text: str, prefix: str) -> float:
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(prefix))


def cache(b: Bench) -> dict:
    l1, l2, workers = 2.0, 0.2, 8
    vlm = b.fake_vlm(l1, l2)
    stack = b.stack(workers, vlm)
    frames, actions, instruction = trajectory(77)
    files = [("frames", (f"{i:03d}.jpg", data, "image/jpeg")) for i, data in enumerate(jpegs(frames))]
    request = httpx.Client().build_request(
        "POST", stack.url + "/assess", files=files, data={"instruction": instruction, "actions": json.dumps(actions)}
    )
    body, headers = request.read(), {"content-type": request.headers["content-type"]}
    post_to_done, accepted_to_done = [], []
    try:
        with httpx.Client(base_url=stack.url, timeout=60) as client:
            first = wait_final(client, client.post("/assess", content=body, headers=headers).json()["id"])
            before = client.get("/metrics").text
            for _ in range(b.args.repeats):
                began = time.perf_counter()
                aid = client.post("/assess", content=body, headers=headers).json()["id"]
                accepted = time.perf_counter()
                result = wait_final(client, aid)
                done = time.perf_counter()
                post_to_done.append(done - began)
                accepted_to_done.append(done - accepted)
                assert (
                    result["status"] == "done"
                    and all(s["cached"] for s in result["segments"])
                    and result["stage2"]["cached"]
                )
                assert result["score"] == first["score"]
            after = client.get("/metrics").text
    finally:
        stack.supervisor.stop()
    calls = metric_sum(after, "alva_vlm_call_duration_seconds_count") - metric_sum(
        before, "alva_vlm_call_duration_seconds_count"
    )
    p50 = percentile(post_to_done, 50) * 1000
    return {
        "name": "cache",
        "workers": workers,
        "repeats": b.args.repeats,
        "vlm_calls_on_resubmit": calls,
        "post_to_done_p50_ms": round(p50, 1),
        "accepted_to_done_p50_ms": round(percentile(accepted_to_done, 50) * 1000, 1),
        "limit_ms": 50,
        "met": calls == 0 and p50 <= 50,
    }


WORKLOADS = {"latency": latency, "throughput": throughput, "post": post_time, "streaming": streaming, "cache": cache}


def _row(workload: str, figure: str, measured: str, limit: str, met: bool | str) -> str:
    """One row of the figures table; `met` a bool (yes/no) or a text such as "—"."""
    shown = ("yes" if met else "no") if isinstance(met, bool) else met
    return f"| {workload} | {figure} | {measured} | {limit} | {shown} |"


def markdown(rows: list[dict]) -> str:
    lines = ["| workload | figure | measured | limit | met |", "|---|---|---|---|---|"]
    for r in rows:
        if r["name"] == "latency":
            lines.append(
                _row(
                    f"latency (6 segments, W={r['workers']}, L1={r['l1_s']} s, L2={r['l2_s']} s)",
                    "p50 / p95",
                    f"{r['p50_s']} / {r['p95_s']} s",
                    f"p50 ≤ {r['limit_s']} s",
                    r["p50_s"] <= r["limit_s"],
                )
            )
            lines.append(
                _row(
                    "latency",
                    f"speedup over the sequential reference ({r['sequential_reference_s']} s)",
                    f"{r['speedup']}×",
                    "≥ 4.5×",
                    r["speedup"] >= 4.5,
                )
            )
        elif r["name"] == "throughput":
            lines.append(
                _row(
                    f"throughput ({r['trajectories']} × 50 actions, W={r['workers']}, L1={r['l1_s']} s)",
                    "VLM calls/s",
                    f"{r['calls_per_s']} ({r['share_of_limit']:.0%} of W/L1)",
                    f"≥ 85% of {r['limit_calls_per_s']}",
                    r["share_of_limit"] >= 0.85,
                )
            )
            lines.append(
                _row(
                    "throughput",
                    "workers' resident memory",
                    f"{r['workers_rss_mb']} MB",
                    "≤ 3072 MB",
                    r["workers_rss_mb"] <= 3072,
                )
            )
        elif r["name"] == "post":
            lines.append(
                _row(
                    f"POST of {r['frames']} JPEG frames, {r['clients']} clients, {r['api_processes']} API process(es)",
                    "p50 / p99",
                    f"{r['p50_ms']} / {r['p99_ms']} ms",
                    "25 / 100 ms",
                    bool(r["met"]),
                )
            )
            lines.append(
                _row(
                    "POST, one client at a time",
                    "p50 (service time)",
                    f"{r['serial_p50_ms']} ms",
                    f"(16 clients × this / {os.cpu_count()} cores = {r['queueing_bound_ms']} ms)",
                    "—",
                )
            )
        elif r["name"] == "streaming":
            for n, v in r["close_to_result_p50_s"].items():
                lines.append(
                    _row(
                        f"streaming, {n} actions (a step every {r['step_s']} s, W={r['workers']})",
                        "close to result p50",
                        f"{v} s",
                        f"≤ {r['limit_s']} s",
                        v <= r["limit_s"],
                    )
                )
        elif r["name"] == "cache":
            lines.append(
                _row(
                    "cache: identical trajectory resubmitted",
                    "VLM calls",
                    f"{r['vlm_calls_on_resubmit']:.0f}",
                    "0",
                    r["vlm_calls_on_resubmit"] == 0,
                )
            )
            lines.append(
                _row(
                    "cache",
                    "POST to done p50 (accepted to done)",
                    f"{r['post_to_done_p50_ms']} ms ({r['accepted_to_done_p50_ms']} ms)",
                    "≤ 50 ms",
                    bool(r["met"]),
                )
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=list(WORKLOADS), default=list(WORKLOADS))
    parser.add_argument("--repeats", type=int, default=5, help="latency, cache: sequential submissions")
    parser.add_argument("--stream-repeats", type=int, default=2, help="streaming: episodes per length")
    parser.add_argument("--trajectories", type=int, default=200, help="throughput: trajectories")
    parser.add_argument("--posts", type=int, default=320, help="post: POSTs in all")
    parser.add_argument("--api-processes", type=int, default=2, help="post: uvicorn processes")
    parser.add_argument(
        "--worker-processes", type=int, default=2, help="W workers run as this many processes x W/P threads"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "perf")
    args = parser.parse_args()
    bench = Bench(args)
    rows = []
    try:
        for name in args.only:
            print(f"running {name} ...", file=sys.stderr, flush=True)
            rows.append(WORKLOADS[name](bench))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    finally:
        bench.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    previous = args.out.with_suffix(".json")
    if previous.exists() and set(args.only) != set(WORKLOADS):  # a partial run replaces its own rows only
        kept = [r for r in json.loads(previous.read_text())["rows"] if r["name"] not in args.only]
        rows = sorted(kept + rows, key=lambda r: list(WORKLOADS).index(r["name"]))
    report = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(), "rows": rows}
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    table = markdown(rows)
    args.out.with_suffix(".md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()

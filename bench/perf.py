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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from PIL import Image
from redis import Redis

from alva import records
from alva.client import FINAL_STATUSES, write_npz
from alva.processes import Supervisor, descendants
from alva.redis_server import EmbeddedRedis, free_port
from alva.store import Keys
from alva.testing import Stack, clean_env, start_fake_vlm_process, start_stack

ROOT = Path(__file__).resolve().parent.parent
# Put first on the children's PYTHONPATH: its sitecustomize counts their Redis round trips.
PROBE = ROOT / "bench" / "redis_probe"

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


def cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds the processes have used (Linux /proc)."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime
        except (OSError, IndexError, ValueError):
            pass
    return total / ticks


def wall(iso: str) -> float:
    """A record's UTC timestamp ("...Z") as Unix time."""
    from datetime import datetime

    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def jpegs(frames) -> list[bytes]:
    out = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="JPEG", quality=90)
        out.append(buf.getvalue())
    return out


@dataclass
class Side:
    """One stack's code and its own Redis and round-trip counts: this tree, or a baseline commit
    (--baseline) run beside it, each assessment of one interleaved with the other's."""

    label: str
    code: Path | None  # the source tree the stack runs; None: this one
    redis: EmbeddedRedis
    rtt_dir: Path


class Bench:
    def __init__(self, args):
        self.args = args
        self.fake_port = free_port()
        self.fake = None
        self.sides = [self._side("this tree", None)]
        if args.baseline:
            self.sides.insert(0, self._side(args.baseline, checkout(args.baseline)))
        self.redis = self.sides[-1].redis  # this tree's

    @staticmethod
    def _side(label: str, code: Path | None) -> Side:
        redis = EmbeddedRedis(Path(tempfile.mkdtemp()), persist=False).start()
        return Side(label, code, redis, Path(tempfile.mkdtemp(prefix="alva-bench-rtt-")))

    @property
    def this(self) -> Side:
        return self.sides[-1]

    def fake_vlm(self, l1: float, l2: float) -> str:
        if self.fake:
            self.fake.stop()
        self.fake = Supervisor(grace_s=5)
        return start_fake_vlm_process(self.fake, l1, l2)

    def stack(
        self, workers: int, vlm_url: str, env: dict | None = None, api_processes: int = 1, side: Side | None = None
    ) -> Stack:
        """The API and W workers as P processes x T threads (`alva worker -n P --threads T`), of
        `side` (default: this tree)."""
        side = side or self.this
        environment = (
            clean_env()
            | {
                "ALVA_KEY_PREFIX": f"bench{uuid.uuid4().hex[:8]}",
                "ALVA_LOG_LEVEL": "WARNING",
                "BENCH_REDIS_RTT_DIR": str(side.rtt_dir),
                "PYTHONPATH": os.pathsep.join(
                    p for p in (str(PROBE), str(side.code) if side.code else os.environ.get("PYTHONPATH")) if p
                ),
            }
            | (env or {})
        )
        processes = min(self.args.worker_processes, workers) if workers else 0
        # `python -m alva` puts the working directory first on sys.path: the children start in the tree they run.
        here = os.getcwd()
        os.chdir(side.code or ROOT)
        try:
            return self._start(environment, side.redis.url, vlm_url, workers, processes, api_processes)
        finally:
            os.chdir(here)

    def _start(
        self, environment: dict, redis_url: str, vlm_url: str, workers: int, processes: int, api_processes: int
    ) -> Stack:
        return start_stack(
            environment,
            redis_url=redis_url,
            vlm=vlm_url,
            workers=processes,
            worker_threads=-(-workers // processes) if workers else None,
            api_processes=api_processes,
            log=open(os.devnull, "w"),
            ready_timeout_s=90,
            grace_s=20,
        )

    def redis_counts(self, api_pids: set[int] = frozenset(), side: Side | None = None) -> dict:
        """Commands the side's Redis has run, by command (INFO commandstats, the bench's own INFO
        left out), and the round trips the side's processes have made (bench/redis_probe):
        those of `api_pids` and of the rest (the workers)."""
        side = side or self.this
        stats = Redis.from_url(side.redis.url).info("commandstats")
        commands = {k.removeprefix("cmdstat_"): v["calls"] for k, v in stats.items() if k != "cmdstat_info"}
        api = workers = 0
        for path in side.rtt_dir.glob("*.json"):
            try:
                n = json.loads(path.read_text())["round_trips"]
            except (OSError, ValueError):
                continue
            if int(path.stem) in api_pids:
                api += n
            else:
                workers += n
        return {"commands": commands, "api_round_trips": api, "worker_round_trips": workers}

    def close(self):
        if self.fake:
            self.fake.stop()
        for side in self.sides:
            side.redis.stop()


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


IDLE_S = 6.0  # how long the idle stack's own Redis traffic is measured, to take it out of the counts
SETTLE_S = 0.5  # after the last result: the workers' bookkeeping of the last job, and the probes' writes
OVERHEAD_LIMIT_S = 0.1


def count_delta(before: dict, after: dict) -> dict:
    return {
        "commands": {k: v - before["commands"].get(k, 0) for k, v in after["commands"].items()},
        "api_round_trips": after["api_round_trips"] - before["api_round_trips"],
        "worker_round_trips": after["worker_round_trips"] - before["worker_round_trips"],
    }


def per_item(delta: dict, idle: dict, idle_s: float, window_s: float, n: int) -> dict:
    """Counts per item (an assessment, a POST): the window's, less what the idle stack does in as
    long (blocking dequeues timing out, heartbeats), divided by n."""
    scale = window_s / idle_s

    def each(value: float, idle_value: float) -> float:
        return round((value - scale * idle_value) / n, 1)

    commands = {k: each(v, idle["commands"].get(k, 0)) for k, v in delta["commands"].items()}
    commands = {k: v for k, v in sorted(commands.items(), key=lambda kv: -kv[1]) if v > 0}
    api = each(delta["api_round_trips"], idle["api_round_trips"])
    workers = each(delta["worker_round_trips"], idle["worker_round_trips"])
    return {
        "commands": round(sum(commands.values()), 1),
        "round_trips": round(api + workers, 1),
        "api_round_trips": api,
        "worker_round_trips": workers,
        "by_command": commands,
    }


def upload_body(url: str, frames, actions, instruction, form: str, options: dict | None) -> tuple[bytes, dict]:
    """A POST /assess body: 51 JPEG frame parts ("frames") or one uncompressed .npz ("npz")."""
    if form == "frames":
        files: Any = [("frames", (f"{i:03d}.jpg", data, "image/jpeg")) for i, data in enumerate(jpegs(frames))]
        data = {"instruction": instruction, "actions": json.dumps(actions)}
    else:
        files, data = {"trajectory": ("t.npz", npz(frames, actions, instruction))}, {}
    if options:
        data["options"] = json.dumps(options)
    request = httpx.Client().build_request("POST", url + "/assess", files=files, data=data)
    return request.read(), {"content-type": request.headers["content-type"]}


def breakdown(began: float, accepted: float, received: float, result: dict, timeline, l1: float, l2: float) -> dict:
    """Where an assessment's time beyond L1 + L2 went, along its critical path (the segment that
    finished last, then Stage 2), from the record's timestamps (ms) and the client's clock."""
    ends = [wall(finished) for _, finished in timeline]
    last = max(range(len(ends)), key=ends.__getitem__)
    start_last, end_last = wall(timeline[last][0]), ends[last]
    vlm_last = result["segments"][last]["latency_s"]
    stage2_vlm = result["stage2"]["latency_s"]
    finished = wall(result["finished_at"])
    return {
        "post": accepted - began,  # the POST, as the client sees it
        "queue_to_last_segment": start_last - accepted,  # until the last-finishing segment's job starts
        "last_segment_work": end_last - start_last - vlm_last,  # its reads, composite and writes
        "stage1_vlm_excess": vlm_last - l1,  # HTTP to the fake VLM beyond its L1 sleep
        "stage2_handoff": finished - end_last - stage2_vlm,  # RQ's release of Stage 2, its dequeue, reads, finalize
        "stage2_vlm_excess": stage2_vlm - l2,
        "wake_up": received - finished,  # the published final status to the ?wait= answer
        "vlm_calls": vlm_last + stage2_vlm,  # the critical path's two VLM calls, as the workers timed them
    }


def assessment_memory(redis: Redis, prefix: str, aid: str) -> dict[str, int]:
    """Redis bytes (MEMORY USAGE, every element counted) of one assessment's keys, by kind: its
    frames, its composites, its record and segment hashes, and RQ's keys for its jobs."""
    kinds = {"frames": 0, "composites": 0, "record": 0, "rq_jobs": 0}
    for key in redis.scan_iter(match=f"*{aid}*", count=1000):
        name = key.decode()
        if name.endswith(":frames"):
            kind = "frames"
        elif ":img:" in name:
            kind = "composites"
        elif name.startswith(f"{prefix}:"):
            kind = "record"
        else:
            kind = "rq_jobs"
        kinds[kind] += int(redis.memory_usage(key, samples=0) or 0)
    return kinds | {"total": sum(kinds.values())}


def latency(b: Bench) -> dict:
    """With a baseline, both stacks run at once and take turns: each assessment of one is
    followed by the same assessment on the other, so both see the same load."""
    l1, l2, workers, repeats = 2.0, 0.2, 8, b.args.repeats
    vlm = b.fake_vlm(l1, l2)
    frames, actions, instruction = trajectory(1)
    reference = statistics.median(sequential_reference(vlm, frames, actions, instruction) for _ in range(2))
    stacks: dict[str, Stack] = {}
    results: dict[str, dict[str, dict]] = {side.label: {} for side in b.sides}
    try:
        for side in b.sides:
            stacks[side.label] = b.stack(workers, vlm, side=side)
        api = {label: {st.pid("api"), *descendants(st.pid("api"))} for label, st in stacks.items()}
        warm_up, warm_headers = upload_body("http://x", *trajectory(99), "frames", NO_CACHE)
        for st in stacks.values():  # a first job pays the workers' lazy imports: not measured
            with httpx.Client(base_url=st.url, timeout=60) as client:
                aid = client.post("/assess", content=warm_up, headers=warm_headers).json()["id"]
                wait_final(client, aid)
        idle_began = {side.label: b.redis_counts(api[side.label], side) for side in b.sides}
        time.sleep(IDLE_S)
        idle = {
            side.label: count_delta(idle_began[side.label], b.redis_counts(api[side.label], side)) for side in b.sides
        }
        clients = {label: httpx.Client(base_url=st.url, timeout=60) for label, st in stacks.items()}
        try:
            for n, form in enumerate(("frames", "npz")):
                bodies = [
                    upload_body("http://x", *trajectory(100 + 50 * n + i), form, NO_CACHE) for i in range(repeats)
                ]
                before = {side.label: b.redis_counts(api[side.label], side) for side in b.sides}
                window_began = time.monotonic()
                marks: dict[str, list] = {side.label: [] for side in b.sides}
                for body, headers in bodies:
                    for side in b.sides:
                        client = clients[side.label]
                        began = time.time()
                        r = client.post("/assess", content=body, headers=headers)
                        accepted = time.time()
                        r.raise_for_status()
                        aid = r.json()["id"]
                        result = wait_final(client, aid)
                        received = time.time()
                        assert result["status"] == "done", result
                        marks[side.label].append((aid, began, accepted, received, result))
                time.sleep(SETTLE_S)
                window_s = time.monotonic() - window_began
                for side in b.sides:
                    delta = count_delta(before[side.label], b.redis_counts(api[side.label], side))
                    counts = per_item(delta, idle[side.label], IDLE_S, window_s, repeats)
                    # Read after the counting window, so the bench's own reads are not counted.
                    stack, redis = stacks[side.label], Redis.from_url(side.redis.url)
                    results[side.label][form] = upload_figures(
                        marks[side.label], Keys(stack.prefix), redis, stack.prefix, counts, l1, l2
                    )
        finally:
            for client in clients.values():
                client.close()
    finally:
        for stack in stacks.values():
            stack.supervisor.stop()
    rows = [
        latency_row(results[side.label], side, workers, l1, l2, repeats, len(frames), reference) for side in b.sides
    ]
    row = rows[-1]
    if len(rows) > 1:
        row["baseline"] = rows[0]
    return row


def upload_figures(marks: list, keys: Keys, redis: Redis, prefix: str, counts: dict, l1: float, l2: float) -> dict:
    """One upload form's figures on one side: latencies, overheads, their breakdown, Redis costs."""
    times = [received - began for _, began, _, received, _ in marks]
    parts = [
        breakdown(began, accepted, received, result, records.read_timeline(redis, keys, aid), l1, l2)
        for aid, began, accepted, received, result in marks
    ]
    overhead = [t - (l1 + l2) for t in times]
    # Beyond the critical path's VLM calls as timed: the fake VLM's own HTTP time left out.
    beyond_vlm = [t - p.pop("vlm_calls") for t, p in zip(times, parts, strict=True)]
    return {
        "p50_s": round(percentile(times, 50), 3),
        "p95_s": round(percentile(times, 95), 3),
        "overhead_p50_ms": round(percentile(overhead, 50) * 1000, 1),
        "overhead_max_ms": round(max(overhead) * 1000, 1),
        "overhead_beyond_vlm_calls_p50_ms": round(percentile(beyond_vlm, 50) * 1000, 1),
        "breakdown_p50_ms": {k: round(percentile([p[k] for p in parts], 50) * 1000, 1) for k in parts[0]},
        "redis_per_assessment": counts,
        "redis_bytes_per_assessment": assessment_memory(redis, prefix, marks[-1][0]),  # the last one, done
    }


def latency_row(
    forms: dict, side: Side, workers: int, l1: float, l2: float, repeats: int, frames: int, reference
) -> dict:
    p50 = forms["frames"]["p50_s"]
    row = {
        "name": "latency",
        "workers": workers,
        "l1_s": l1,
        "l2_s": l2,
        "segments": 6,
        "repeats": repeats,
        "frames": frames,
        "p50_s": p50,
        "p95_s": forms["frames"]["p95_s"],
        "limit_s": round(1.15 * (l1 + l2), 3),
        "critical_path_s": l1 + l2,
        "overhead_limit_ms": OVERHEAD_LIMIT_S * 1000,
        "uploads": forms,
        "met": forms["frames"]["overhead_p50_ms"] <= OVERHEAD_LIMIT_S * 1000,
    }
    if side.code is not None:
        return row | {"code": side.label}
    return row | {
        "sequential_reference_s": round(reference, 3),
        "speedup": round(reference / p50, 2),
        "speedup_target": 4.5,
        "met": row["met"] and reference / p50 >= 4.5,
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


SERIAL_POSTS = 100
POST_CPU_LIMIT_MS = 4.0


def post_time(b: Bench) -> dict:
    """With a baseline, both APIs run at once; the one-client POSTs and GETs take turns in
    batches of 10, each batch's CPU counted to its API, then each API gets the 16 clients alone."""
    clients, posts = 16, b.args.posts
    vlm = b.fake_vlm(0.0, 0.0)
    frames, actions, instruction = trajectory(5)
    files = [("frames", (f"{i:03d}.jpg", data, "image/jpeg")) for i, data in enumerate(jpegs(frames))]
    form = {"instruction": instruction, "actions": json.dumps(actions)}
    # The multipart body is built once, so the load generator (on the same cores) costs little.
    request = httpx.Client().build_request("POST", "http://x/assess", files=files, data=form)
    body, headers = request.read(), {"content-type": request.headers["content-type"]}
    stacks: dict[str, Stack] = {}
    figures: dict[str, dict] = {side.label: {"serial": [], "cpu_post": 0.0, "cpu_get": 0.0} for side in b.sides}
    try:
        for side in b.sides:  # the API alone: what a POST costs it
            stacks[side.label] = b.stack(0, vlm, api_processes=b.args.api_processes, side=side)
        api = {label: [st.pid("api"), *descendants(st.pid("api"))] for label, st in stacks.items()}
        http = {label: httpx.Client(base_url=st.url, timeout=60) for label, st in stacks.items()}
        try:
            for side in b.sides:
                for _ in range(10):  # warm up: imports, connections, first-call caches
                    http[side.label].post("/assess", content=body, headers=headers).raise_for_status()
            polled = {label: c.post("/assess", content=body, headers=headers).json()["id"] for label, c in http.items()}
            before = {side.label: b.redis_counts(set(api[side.label]), side) for side in b.sides}
            window_began = time.monotonic()
            for _ in range(SERIAL_POSTS // 10):
                for side in b.sides:
                    mine, client, pids = figures[side.label], http[side.label], api[side.label]
                    cpu_before = cpu_s(pids)
                    for _ in range(10):
                        began = time.perf_counter()
                        client.post("/assess", content=body, headers=headers).raise_for_status()
                        mine["serial"].append(time.perf_counter() - began)
                    mine["cpu_post"] += cpu_s(pids) - cpu_before
            time.sleep(SETTLE_S)
            no_idle = {"commands": {}, "api_round_trips": 0, "worker_round_trips": 0}  # the API alone is quiet
            for side in b.sides:
                delta = count_delta(before[side.label], b.redis_counts(set(api[side.label]), side))
                window_s = time.monotonic() - window_began
                figures[side.label]["counts"] = per_item(delta, no_idle, 1, window_s, SERIAL_POSTS)
            # A poll (GET /assess/{id}, no wait): what a client checking costs the API.
            for _ in range(SERIAL_POSTS // 10):
                for side in b.sides:
                    cpu_before = cpu_s(api[side.label])
                    for _ in range(10):
                        http[side.label].get(f"/assess/{polled[side.label]}").raise_for_status()
                    figures[side.label]["cpu_get"] += cpu_s(api[side.label]) - cpu_before
        finally:
            for client in http.values():
                client.close()
        for side in b.sides:
            figures[side.label]["concurrent"] = concurrent_posts(stacks[side.label].url, body, headers, clients, posts)
    finally:
        for stack in stacks.values():
            stack.supervisor.stop()
    rows = [post_row(figures[side.label], side, clients, len(frames), b.args.api_processes) for side in b.sides]
    row = rows[-1]
    if len(rows) > 1:
        row["baseline"] = rows[0]
    return row


def concurrent_posts(url: str, body: bytes, headers: dict, clients: int, posts: int) -> list[float]:
    def one(_):
        with httpx.Client(base_url=url, timeout=60) as client:
            mine = []
            for _ in range(posts // clients):
                began = time.perf_counter()
                r = client.post("/assess", content=body, headers=headers)
                mine.append(time.perf_counter() - began)
                assert r.status_code == 202, r.text
            return mine

    times: list[float] = []
    with ThreadPoolExecutor(clients) as pool:
        for mine in pool.map(one, range(clients)):
            times.extend(mine)
    return times


def post_row(figures: dict, side: Side, clients: int, frames: int, api_processes: int) -> dict:
    times, serial = figures["concurrent"], figures["serial"]
    p50, p99 = percentile(times, 50) * 1000, percentile(times, 99) * 1000
    row = {
        "name": "post",
        "clients": clients,
        "posts": len(times),
        "frames": frames,
        "api_processes": api_processes,
        "serial_p50_ms": round(percentile(serial, 50) * 1000, 1),
        "serial_posts": len(serial),
        "api_cpu_per_post_ms": round(figures["cpu_post"] / len(serial) * 1000, 2),
        "api_cpu_limit_ms": POST_CPU_LIMIT_MS,
        "api_cpu_per_get_ms": round(figures["cpu_get"] / SERIAL_POSTS * 1000, 2),
        "redis_per_post": figures["counts"],
        # With every client always waiting on a POST, a request queues behind the others:
        # p50 is bounded below by about clients x serial time / cores.
        "queueing_bound_ms": round(clients * percentile(serial, 50) * 1000 / (os.cpu_count() or 1), 1),
        "p50_ms": round(p50, 1),
        "p99_ms": round(p99, 1),
        "limit_p50_ms": 25,
        "limit_p99_ms": 100,
        "met": p50 <= 25 and p99 <= 100,
    }
    return row | ({"code": side.label} if side.code is not None else {})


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
    limit = l1 + l2 + OVERHEAD_LIMIT_S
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
            frames = r["uploads"]["frames"]
            lines.append(
                _row(
                    f"latency ({r['frames']} JPEG frames multipart, 6 segments, W={r['workers']}, "
                    f"L1={r['l1_s']} s, L2={r['l2_s']} s)",
                    "p50 / p95",
                    f"{r['p50_s']} / {r['p95_s']} s",
                    f"p50 ≤ {r['limit_s']} s",
                    r["p50_s"] <= r["limit_s"],
                )
            )
            for form, u in r["uploads"].items():
                lines.append(
                    _row(
                        f"latency, {'JPEG frame parts' if form == 'frames' else 'one .npz'}",
                        "overhead p50 (latency − (L1 + L2)); max; p50 beyond the two VLM calls as timed",
                        f"{u['overhead_p50_ms']} ms; {u['overhead_max_ms']} ms; "
                        f"{u.get('overhead_beyond_vlm_calls_p50_ms', '?')} ms",
                        f"≤ {r['overhead_limit_ms']:.0f} ms" if form == "frames" else "—",
                        u["overhead_p50_ms"] <= r["overhead_limit_ms"] if form == "frames" else "—",
                    )
                )
            parts = ", ".join(f"{k} {v}" for k, v in frames["breakdown_p50_ms"].items())
            lines.append(_row("latency, JPEG frame parts", "overhead by step, p50 (ms)", parts, "—", "—"))
            counts = frames["redis_per_assessment"]
            lines.append(
                _row(
                    "latency, JPEG frame parts",
                    "Redis per assessment: commands; round trips (API + workers)",
                    f"{counts['commands']:.0f}; {counts['round_trips']:.0f} "
                    f"({counts['api_round_trips']:.0f} + {counts['worker_round_trips']:.0f})",
                    "minimised",
                    "—",
                )
            )
            memory = frames["redis_bytes_per_assessment"]
            lines.append(
                _row(
                    "latency, JPEG frame parts",
                    "Redis bytes per assessment, once done",
                    f"{memory['total'] / 1e3:.0f} kB ("
                    + ", ".join(f"{k} {v / 1e3:.0f}" for k, v in memory.items() if k != "total")
                    + ")",
                    "—",
                    "—",
                )
            )
            if "speedup" in r:  # a baseline's row has no reference of its own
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
            if "api_cpu_per_post_ms" in r:
                lines.append(
                    _row(
                        f"POST, one client at a time ({r['serial_posts']} POSTs)",
                        "API CPU per POST (user + system, all API processes)",
                        f"{r['api_cpu_per_post_ms']} ms (a GET of the record: {r.get('api_cpu_per_get_ms', '?')} ms)",
                        f"≤ {r['api_cpu_limit_ms']} ms",
                        r["api_cpu_per_post_ms"] <= r["api_cpu_limit_ms"],
                    )
                )
                counts = r["redis_per_post"]
                lines.append(
                    _row(
                        "POST, one client at a time",
                        "Redis per POST: commands; round trips",
                        f"{counts['commands']:.0f}; {counts['round_trips']:.0f}",
                        "minimised",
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


def checkout(ref: str) -> Path:
    """The tree of commit `ref`, extracted to a temporary folder (its stack is run from there)."""
    import subprocess

    folder = Path(tempfile.mkdtemp(prefix="alva-bench-baseline-"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    return folder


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
    parser.add_argument(
        "--baseline",
        metavar="GIT_REF",
        help="also run the latency and post workloads with the stack of this commit (e.g. main), beside this "
        "tree's and taking turns with it, for before/after figures under the same load",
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
    baseline_rows = [row.pop("baseline") for row in rows if "baseline" in row]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    previous = args.out.with_suffix(".json")
    if previous.exists() and set(args.only) != set(WORKLOADS):  # a partial run replaces its own rows only
        kept = [r for r in json.loads(previous.read_text())["rows"] if r["name"] not in args.only]
        rows = sorted(kept + rows, key=lambda r: list(WORKLOADS).index(r["name"]))
    report = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(), "rows": rows}
    if baseline_rows:
        report["baseline"] = {"ref": args.baseline, "rows": baseline_rows}
    elif previous.exists() and "baseline" in json.loads(previous.read_text()):
        report["baseline"] = json.loads(previous.read_text())["baseline"]
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    table = markdown(rows)
    if "baseline" in report:
        ref = report["baseline"]["ref"]
        table += f"\n\nThe same workloads with the stack of {ref}, run beside the rows above, taking turns:\n\n"
        table += markdown(report["baseline"]["rows"])
    args.out.with_suffix(".md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()

"""The closed loop against the service: does `alva train --evaluator alva` keep the VLM busy?

Starts everything on loopback: a Redis, the fake OpenAI-compatible VLM of the tests as its own
process (L1 s per Stage-1 call, L2 s per Stage-2 call: a *simulated* VLM, sleeping, not a
model), `alva serve` and W worker slots (`alva worker -n P --threads W/P`); then trains in this
process (trainer.loop.Trainer, what `alva train` runs) for a bounded wall clock per run (with
streaming, with one-shot uploads), while a sampler reads the service's `/metrics` and the
evaluator's counters every `--sample-s` seconds. Prints each figure beside its target:

- utilisation: the VLM call duration histogram's sum (`alva_vlm_call_duration_seconds_sum`)
  over the collection window ÷ (W × the window), from the service's own metrics;
- idle while waiting: the samples in which work waited to be sent (an upload not yet accepted,
  a stream's full segment not yet appended, an ended stream not yet closed) while fewer than W
  jobs ran;
- reward latency: episode end to reward in the buffer, p50 (target with streaming:
  1.2 × (L1 + L2));
- episodes assessed per second (Stage-2 completions over the window, from /metrics) against the
  service's limit W ÷ (VLM calls per episode × L1), and the exact ceiling
  W ÷ ((calls − 1) × L1 + L2);
- where the trainer's time goes (Trainer.time_breakdown).

    python bench/closed_loop.py                    # the five runs below, 45 s of training each
    python bench/closed_loop.py --runs stream/8/8 upload/0/8 --seconds 30

Each run is MODE/SEGMENTS/UPDATES: `stream` or `upload`, `max_segments_in_flight` (0: no bound),
and `update_period` (8: the paper's; 0: collection alone, which tells the loop's machinery from
the learner's CPU on a loaded machine), and `/batched` for the loop as it was before (no bound,
all of an iteration's updates at its end, every env from step 0). The default:
stream/0/8/batched, stream/8/8, stream/9/8, upload/16/8, stream/8/0 (W = 8: streamed, the bound
at W and at W + 1; an upload brings a whole episode's segments at once, so 2W).

Writes bench/results/closed_loop.json and .md. The CPU is shared (2 cores here, other jobs
beside it): the figures say so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

from alva.processes import Supervisor, descendants
from alva.redis_server import EmbeddedRedis
from alva.testing import clean_env, start_fake_vlm_process, start_stack

ROOT = Path(__file__).resolve().parent.parent


def metric_sum(text: str, name: str, label: str = "") -> float:
    """The sum of every sample of `name` (whose labels contain `label`) in a Prometheus text page."""
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and (line[len(name)] in " {") and label in line:
            total += float(line.rsplit(" ", 1)[1])
    return total


def start_fake_vlm(l1: float, l2: float) -> tuple[Supervisor, str]:
    supervisor = Supervisor(grace_s=5)
    return supervisor, start_fake_vlm_process(supervisor, l1, l2)


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds of these processes so far (/proc/PID/stat), those gone left out."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def stack_pids(stack) -> list[int]:
    roots = [p.pid for _, p in stack.supervisor.children]
    return roots + [d for r in roots for d in descendants(r)]


def trainer_cpu_seconds() -> float:
    usage = os.times()
    return usage.user + usage.system


class Sampler:
    """Reads /metrics and the evaluator's counters every `period` s, in a thread, until stop()."""

    def __init__(self, url: str, period: float):
        self.url, self.period = url, period
        self.samples: list[dict] = []
        self.evaluator: Any = None  # the run's AlvaEvaluator, once it exists
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Sampler:
        self._thread.start()
        return self

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as client:
            while not self._stop.is_set():
                try:
                    text = client.get("/metrics").text
                except httpx.HTTPError:
                    text = ""
                stats: dict = self.evaluator.stats() if self.evaluator is not None else {}
                self.samples.append(
                    {
                        "t": time.monotonic(),
                        "vlm_s": metric_sum(text, "alva_vlm_call_duration_seconds_sum"),
                        "vlm_calls": metric_sum(text, "alva_vlm_call_duration_seconds_count"),
                        "stage2_done": metric_sum(text, "alva_stage_duration_seconds_count", 'stage="stage2"'),
                        "running": metric_sum(text, "alva_jobs_running"),
                        "queued": metric_sum(text, "alva_queue_depth"),
                        "ready_to_send": stats.get("ready_to_send", 0),
                    }
                )
                self._stop.wait(self.period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=15)

    def at(self, t: float, key: str) -> float:
        """`key` linearly interpolated at time t."""
        s = self.samples
        for a, b in zip(s, s[1:], strict=False):
            if a["t"] <= t <= b["t"]:
                w = (t - a["t"]) / max(b["t"] - a["t"], 1e-9)
                return a[key] + w * (b[key] - a[key])
        return s[0][key] if t < s[0]["t"] else s[-1][key]


def parse_run(text: str) -> tuple[str, int | None, int, bool]:
    """`MODE/SEGMENTS/UPDATES[/batched]`: stream or upload, max_segments_in_flight (0: no bound),
    update_period, and `batched`: the loop as it was (batched updates, every env from step 0)."""
    mode, segments, updates, *rest = text.split("/")
    if mode not in ("stream", "upload") or rest not in ([], ["batched"]):
        raise argparse.ArgumentTypeError(f"{text}: MODE/SEGMENTS/UPDATES[/batched], MODE stream or upload")
    return mode, int(segments) or None, int(updates), bool(rest)


def run_mode(args, run: tuple[str, int | None, int, bool], redis_url: str, vlm_url: str, fake_pid: int) -> dict:
    mode, max_segments, update_period, batched = run
    stream = mode == "stream"
    from trainer.config import build_config
    from trainer.loop import Trainer

    env = clean_env() | {"ALVA_KEY_PREFIX": f"cl{uuid.uuid4().hex[:8]}", "ALVA_LOG_LEVEL": "WARNING"}
    processes = min(args.worker_processes, args.workers)
    stack = start_stack(
        env,
        redis_url=redis_url,
        vlm=vlm_url,
        workers=processes,
        worker_threads=-(-args.workers // processes),
        log=open(os.devnull, "w"),
        ready_timeout_s=90,
        grace_s=20,
    )
    sampler = Sampler(stack.url, args.sample_s).start()
    settings = [
        f"num_envs={args.num_envs}",
        f"max_in_flight={args.max_in_flight}",
        f"max_segments_in_flight={json.dumps(max_segments)}",
        "demos_per_task=0",  # the closed loop proper: no burst of demonstration labels first
        "learning_starts=500",
        "eval_every_steps=1000000000",  # one evaluation point at the start and one at the end
        "checkpoint_every_steps=1000000000",
        "progress=false",
        "cache=false",  # the fake VLM's summaries repeat: cached answers would hide episodes from it
        f"stream={'true' if stream else 'false'}",
        f"segment_length={args.segment_length}",
        f"update_period={update_period}",
        f"update_schedule={'batched' if batched else 'spread'}",
        f"stagger_starts={'false' if batched else 'true'}",
        "final_drain_s=60",
    ]
    cfg = build_config(
        None,
        settings,
        evaluator="alva",
        workspace=args.workspace,
        seed=0,
        time_budget_s=args.seconds,
        service_url=stack.url,
    )
    run_dir = Path(tempfile.mkdtemp(prefix="closed-loop-")) / "run"
    trainer = Trainer(cfg, run_dir=run_dir)
    sampler.evaluator = trainer.evaluator
    pids = stack_pids(stack) + [fake_pid]
    load_before = os.getloadavg()[0]
    cpu_before = (cpu_seconds(pids), trainer_cpu_seconds(), time.monotonic())
    try:
        out = trainer.run()
        ev_stats = trainer.evaluator.stats()
        cpu_after = (cpu_seconds(stack_pids(stack) + [fake_pid]), trainer_cpu_seconds(), time.monotonic())
    finally:
        trainer.close()
        sampler.stop()
        stack.supervisor.stop()
    t0, t1 = trainer.collection_started_at, trainer.collection_ended_at
    assert t0 is not None and t1 is not None
    window = t1 - t0
    busy = sampler.at(t1, "vlm_s") - sampler.at(t0, "vlm_s")
    calls = sampler.at(t1, "vlm_calls") - sampler.at(t0, "vlm_calls")
    assessed = sampler.at(t1, "stage2_done") - sampler.at(t0, "stage2_done")
    inside = [s for s in sampler.samples if t0 <= s["t"] <= t1]
    waiting = [s for s in inside if s["ready_to_send"] > 0]
    idle_waiting = [s for s in waiting if s["running"] < args.workers]
    calls_per_episode = calls / assessed if assessed else float("nan")
    l1, l2, w = args.l1, args.l2, args.workers
    latency_p50 = out["reward_latency_p50_s"]
    return {
        "mode": mode,
        "run": f"{mode}, {max_segments or 'no'} segments bound, {update_period} updates/64 steps"
        + (", batched, unstaggered" if batched else ""),
        "max_segments_in_flight": max_segments,
        "update_period": update_period,
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],  # before, after
        "collection_s": round(window, 2),
        "env_steps": out["env_steps"],
        "updates": out["updates"],
        "updates_prepaid": out["updates_prepaid"],
        "episodes": trainer.episodes,
        "stored": out["stored"],
        "invalid": out["invalid"],
        "failed": out["failed"],
        "utilisation": round(busy / (w * window), 4),
        "utilisation_target": 0.9,
        "vlm_busy_s": round(busy, 2),
        "vlm_calls": int(round(calls)),
        "episodes_assessed": int(round(assessed)),
        "episodes_per_s": round(assessed / window, 3),
        "vlm_calls_per_episode": round(calls_per_episode, 2),
        "limit_episodes_per_s": round(w / (calls_per_episode * l1), 3),
        "ceiling_episodes_per_s": round(w / ((calls_per_episode - 1) * l1 + l2), 3),
        "reward_latency_p50_s": latency_p50,
        "reward_latency_p95_s": round(
            statistics.quantiles(trainer.buffer_latencies, n=20)[-1] if len(trainer.buffer_latencies) > 1 else 0, 3
        ),
        "reward_latency_target_s": round(1.2 * (l1 + l2), 3) if stream else None,
        # what the trainer could feed when it was not held back: its env steps per second of
        # collection not spent waiting, in segments per second, against the W / L1 the slots take
        "trainer_feed_segments_per_s": round(
            out["env_steps"] / max(window - out["time_breakdown_s"]["waiting"], 1e-9) / (args.segment_length - 1), 2
        ),
        "slots_take_segments_per_s": round(w / l1, 2),
        "samples": len(inside),
        "samples_with_episodes_waiting": len(waiting),
        "samples_idle_while_waiting": len(idle_waiting),
        "mean_jobs_running": round(statistics.fmean(s["running"] for s in inside), 2) if inside else None,
        "mean_jobs_queued": round(statistics.fmean(s["queued"] for s in inside), 2) if inside else None,
        "time_breakdown_s": out["time_breakdown_s"],
        "evaluator": ev_stats,
        # CPU over the whole run (demos none; evaluation points and the final drain included)
        "cpu_cores_used_by_service": round((cpu_after[0] - cpu_before[0]) / (cpu_after[2] - cpu_before[2]), 2),
        "cpu_cores_used_by_trainer": round((cpu_after[1] - cpu_before[1]) / (cpu_after[2] - cpu_before[2]), 2),
    }


def markdown(result: dict) -> str:
    a = result["args"]
    lines = [
        "# Closed loop against the service (`bench/closed_loop.py`)",
        "",
        f"Simulated VLM (the fake OpenAI-compatible server, sleeping L1 = {a['l1']} s per Stage-1 call, "
        f"L2 = {a['l2']} s per Stage-2 call), {a['workers']} worker slots ({a['worker_processes']} processes), "
        f"`{a['workspace']}`, {a['num_envs']} envs, max_in_flight {a['max_in_flight']} episodes, segment_length "
        f"{a['segment_length']}, {a['seconds']} s of training per mode, no demonstrations, cache off. "
        f"Machine: {result['machine']}; the trainer, the API, the workers, Redis and the fake VLM share it, "
        "with other jobs beside them.",
        "",
        "| figure | " + " | ".join(r["run"] for r in result["runs"]) + " | target |",
        "|---|" + "---|" * len(result["runs"]) + "---|",
    ]

    def row(name: str, key: str, target: str, fmt=lambda v: f"{v}") -> None:
        lines.append(f"| {name} | " + " | ".join(fmt(r[key]) for r in result["runs"]) + f" | {target} |")

    l1, l2 = a["l1"], a["l2"]
    row("VLM utilisation (busy ÷ slots × window)", "utilisation", "≥ 90%", lambda v: f"{100 * v:.1f}%")
    row("samples idle while episodes waited to be sent", "samples_idle_while_waiting", "0")
    row("samples with episodes waiting to be sent", "samples_with_episodes_waiting", "—")
    row("samples in the window", "samples", "—")
    row("reward latency p50 (s), episode end to buffer", "reward_latency_p50_s", f"≤ {1.2 * (l1 + l2):.2f} (stream)")
    row("reward latency p95 (s)", "reward_latency_p95_s", "—")
    row("episodes assessed per s", "episodes_per_s", "limit below")
    row("limit W ÷ (calls per episode × L1)", "limit_episodes_per_s", "—")
    row("exact ceiling W ÷ ((calls−1) L1 + L2)", "ceiling_episodes_per_s", "—")
    row("VLM calls per episode", "vlm_calls_per_episode", "—")
    row(
        "segments/s the trainer could feed (not waiting)",
        "trainer_feed_segments_per_s",
        f"≥ W/L1 = {a['workers'] / l1:g}",
    )
    row("mean jobs running / queued", "mean_jobs_running", "—")
    row("collection window (s)", "collection_s", "—")
    row("env steps", "env_steps", "—")
    row("gradient steps", "updates", "—")
    row("of them taken while collection waited (prepaid)", "updates_prepaid", "—")
    row("CPU cores used: service (API, workers, Redis, fake VLM)", "cpu_cores_used_by_service", "—")
    row("CPU cores used: trainer", "cpu_cores_used_by_trainer", "—")
    row("load average (1 min) before, after, on 2 cores", "load_average_1min", "—")
    lines += ["", "Where the trainer's time goes (s of wall clock, `Trainer.time_breakdown`):", ""]
    keys = list(result["runs"][0]["time_breakdown_s"])
    lines.append("| activity | " + " | ".join(r["run"] for r in result["runs"]) + " |")
    lines.append("|---|" + "---|" * len(result["runs"]))
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(str(r["time_breakdown_s"].get(k)) for r in result["runs"]) + " |")
    lines += ["", f"Run {result['date']}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--runs",
        nargs="+",
        type=parse_run,
        default=[parse_run(r) for r in ("stream/0/8/batched", "stream/8/8", "stream/9/8", "upload/16/8", "stream/8/0")],
        help="MODE/SEGMENTS/UPDATES each: stream|upload, max_segments_in_flight (0: no bound), update_period "
        "(8: the paper's; 0: collection alone, which tells the loop's machinery from the learner's CPU)",
    )
    parser.add_argument("--seconds", type=float, default=45, help="training wall clock per run")
    parser.add_argument("--l1", type=float, default=1.0)
    parser.add_argument("--l2", type=float, default=0.2)
    parser.add_argument("--workers", type=int, default=8, help="worker slots W")
    parser.add_argument("--worker-processes", type=int, default=2)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--max-in-flight", type=int, default=16, help="episodes")
    parser.add_argument("--segment-length", type=int, default=10)
    parser.add_argument("--workspace", default="KeyUnlock")
    parser.add_argument("--sample-s", type=float, default=0.5)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "closed_loop")
    args = parser.parse_args()

    redis = EmbeddedRedis(Path(tempfile.mkdtemp()), persist=False).start()
    fake, vlm_url = start_fake_vlm(args.l1, args.l2)
    runs = []
    try:
        for run in args.runs:
            fake_pid = fake.children[0][1].pid
            runs.append(run_mode(args, run, redis.url, vlm_url, fake_pid))
            print(json.dumps(runs[-1]), flush=True)
    finally:
        fake.stop()
        redis.stop()
    result = {
        "args": vars(args)
        | {"out": str(args.out), "runs": [r[:3] + (("batched",) if r[3] else ()) for r in args.runs]},
        "machine": f"{os.cpu_count()} CPU cores ({platform.machine()}), shared with other jobs",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "vlm": "simulated (alva/testing/fakevlm.py: sleeps L1 / L2, answers '3')",
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    args.out.with_suffix(".md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()

"""`alva reproduce`: the paper's protocol in one command, and one report beside the paper's numbers.

The steps, in order (each one leaves a done-marker in OUT/steps/, so a rerun resumes where the
last one stopped; OUT/.lock keeps a second process out):

1. `train-oracle`: oracle training runs, workspace × seed, keeping the policy of every evaluation
   point (`--set snapshots=true`). They are Table 2's oracle row and the controllers of step 2.
2. `collect`: the data set, from those policies at several training stages (`alva eval collect
   --from-checkpoints`: about 500 per workspace in the paper, the natural mix of outcomes), or the
   balanced set of graded controllers with `--balanced`.
3. `sweep`: evaluation runs of the data set through the service: the segment lengths, the four
   ablations at the base segment length, and the preference mode on the base run.
4. `train`: the other evaluators' runs (alva through the service; clip, r3m, roboclip where
   `trainer.baselines` exists), workspace × seed.
5. the report, rewritten from whatever is there at the end of every invocation.

`--smoke` runs the whole path on this machine in minutes: its own service stack on the `mock`
provider (a simulated VLM: made-up answers drawn from a hash of the prompt), tiny training
budgets and tiny random baseline models; the report says so in every section.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from contextlib import AbstractContextManager, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from evaluation import paper
from evaluation.runner import folder_lock, now

WORKSPACES = ("PickupPutNext", "OpenPickup", "KeyUnlock", "GoToPickup")
BASELINES = ("clip", "r3m", "roboclip")
EVALUATORS = ("oracle", "alva") + BASELINES

# The smoke run's training: a few evaluation points of a tiny budget (minutes for the whole grid).
SMOKE_TRAIN = [
    "--steps",
    "1024",
    "--set",
    "eval_every_steps=512",
    "--set",
    "demos_per_task=1",
    "--set",
    "learning_starts=128",
    "--set",
    "num_envs=4",
    "--set",
    "batch_size=32",
    "--set",
    "final_drain_s=20",
    "--set",
    "torch_threads=1",
]
SMOKE_NOTE = (
    "**Smoke run** (`alva reproduce --smoke`): simulated VLM (the service's `mock` provider, whose answers are "
    "drawn from a hash of the prompt: no model is called), tiny training budgets ({steps} env steps) and tiny "
    "random baseline models. It shows that the whole protocol runs end to end; its numbers say nothing about "
    "ALVA, any VLM or any baseline."
)
SMOKE_LINE = (
    "Smoke run: simulated VLM (`mock` provider), tiny budgets and models: these numbers test the path, not the paper."
)


class ReproduceError(ValueError):
    """A bad option or run folder; the message says what to change."""


@dataclass
class Plan:
    """What a reproduce run does; written to OUT/plan.json, and a rerun must ask the same."""

    smoke: bool = False
    preset: str = "paper"
    workspaces: list[str] = field(default_factory=lambda: list(WORKSPACES))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    evaluators: list[str] = field(default_factory=lambda: list(EVALUATORS))
    evaluator_models: dict[str, str] = field(default_factory=dict)
    per_workspace: int = paper.DATA_PER_ENVIRONMENT
    tasks: int | None = None
    max_stages: int | None = None
    balanced: bool = False
    segment_lengths: list[int] = field(default_factory=lambda: [5, 10, 20])
    base_length: int = paper.SEGMENT_LENGTH
    opponents: int | None = 8
    seed: int = 0

    def train_runs(self, evaluators: list[str]) -> list[tuple[str, str, int]]:
        return [(e, w, s) for e in evaluators for w in self.workspaces for s in self.seeds]


def smoke_plan() -> Plan:
    return Plan(smoke=True, preset="quick", seeds=[0, 1], per_workspace=8, tasks=2, opponents=None)


def run_name(evaluator: str, workspace: str, seed: int) -> str:
    return f"{evaluator}-{workspace}-s{seed}"


# --- the run folder ---------------------------------------------------------------------------


class RunFolder:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.steps = self.root / "steps"

    def locked(self) -> AbstractContextManager[None]:
        return folder_lock(self.root, "`alva reproduce`", ReproduceError)

    def check_plan(self, plan: Plan) -> None:
        path = self.root / "plan.json"
        if path.exists():
            saved = json.loads(path.read_text())
            differ = [k for k, v in asdict(plan).items() if saved.get(k) != v]
            if differ:
                raise ReproduceError(
                    f"{self.root} was started with other options ({', '.join(differ)} differ); "
                    "rerun with the same options to resume, or give another folder"
                )
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(asdict(plan), indent=2) + "\n")

    def marker(self, name: str) -> Path:
        return self.steps / f"{name}.done"

    def done(self, name: str) -> dict | None:
        m = self.marker(name)
        return json.loads(m.read_text()) if m.exists() else None

    def mark(self, name: str, info: dict) -> None:
        self.steps.mkdir(parents=True, exist_ok=True)
        tmp = self.marker(name).with_suffix(".tmp")
        tmp.write_text(json.dumps({"finished_at": now(), **info}, indent=2) + "\n")
        os.replace(tmp, self.marker(name))
        failed = self.steps / f"{name}.failed"
        if failed.exists():
            failed.unlink()

    def fail(self, name: str, info: dict) -> None:
        self.steps.mkdir(parents=True, exist_ok=True)
        (self.steps / f"{name}.failed").write_text(json.dumps({"at": now(), **info}, indent=2) + "\n")

    def failures(self) -> dict[str, dict]:
        return (
            {p.stem: json.loads(p.read_text()) for p in sorted(self.steps.glob("*.failed"))}
            if self.steps.is_dir()
            else {}
        )


# --- the service stack ------------------------------------------------------------------------


@contextmanager
def service_stack(env: dict[str, str], workers: int = 2, log_dir: Path | None = None) -> Iterator[str]:
    """Embedded Redis (loopback, no persistence), the API and `workers` worker processes, as
    `alva up` starts them; yields the API's URL and stops everything on the way out."""
    from alva.testing.stack import StackError, start_stack

    tmp = Path(tempfile.mkdtemp(prefix="alva-reproduce-"))
    env = {**env, "ALVA_KEY_PREFIX": f"repro{os.getpid()}", "PYTHONUNBUFFERED": "1"}
    env.pop("ALVA_REDIS_URL", None)  # an embedded Redis of its own, started and stopped with the stack
    try:
        stack = start_stack(env, workers=workers, log_dir=log_dir or tmp, ready_timeout_s=90)
    except StackError as error:
        raise ReproduceError(f"the service did not start: {error}") from None
    with stack:
        yield stack.url


# --- the steps --------------------------------------------------------------------------------


def train_cli_options() -> set[str]:
    """The options `alva train` has in this installation (--preset and --evaluator-model are newer)."""
    import typer

    from trainer.cli import app

    command = typer.main.get_command(app)
    return {opt for p in command.params for opt in getattr(p, "opts", [])}


def baselines_available() -> Callable[[Path], dict[str, Path]] | None:
    """`trainer.baselines.write_tiny_models`, when the baselines are installed; else None."""
    try:
        from trainer.baselines import write_tiny_models  # type: ignore[import-not-found,unused-ignore]  # optional part
    except ImportError:
        return None
    return write_tiny_models


def train_command(
    plan: Plan,
    evaluator: str,
    workspace: str,
    seed: int,
    run_dir: Path,
    url: str | None,
    options: set[str],
    models: dict[str, str],
) -> tuple[list[str], list[str]]:
    """The `alva train` command of one run, and notes on what it could not ask for."""
    notes = []
    cmd = [
        sys.executable,
        "-m",
        "alva",
        "train",
        "--evaluator",
        evaluator,
        "--workspace",
        workspace,
        "--seed",
        str(seed),
        "--run-dir",
        str(run_dir),
        "--no-progress",
        "--set",
        "snapshots=true",
    ]
    if "--preset" in options:
        cmd += ["--preset", plan.preset]
    elif plan.preset == "paper":
        cmd += ["--steps", "500000"]
        notes.append(
            "this `alva train` has no --preset: the paper budget was asked as --steps 500000 for every workspace"
        )
    else:
        notes.append("this `alva train` has no --preset: its default budget was used")
    if evaluator in models:
        cmd += ["--evaluator-model", models[evaluator]]
    if evaluator == "alva" and url:
        cmd += ["--service-url", url]
    if plan.smoke:
        cmd += SMOKE_TRAIN
    if (run_dir / "checkpoint.pt").exists():
        cmd += ["--resume"]
    return cmd, notes


class Reproduction:
    def __init__(
        self,
        plan: Plan,
        out: Path,
        url: str | None = None,
        api_key: str | None = None,
        concurrency: int = 8,
        timeout_s: float = 900.0,
        train_jobs: int = 1,
        report_dir: Path | None = None,
        command: str | None = None,
        log: Callable[[str], None] | None = None,
        progress: bool = False,
    ):
        self.plan, self.out, self.url, self.api_key = plan, Path(out), url, api_key
        self.folder = RunFolder(self.out)
        self.concurrency, self.timeout_s, self.train_jobs = concurrency, timeout_s, train_jobs
        self.report_dir = Path(report_dir) if report_dir else self.out / "report"
        self.command = command
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.progress = progress
        self.started = time.monotonic()
        self.started_at = now()
        self.notes: list[str] = []

    # -- helpers -------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        self.log(f"[reproduce {time.monotonic() - self.started:6.0f} s] {text}")

    def evaluators_to_run(self) -> tuple[list[str], dict[str, str]]:
        """The evaluators this installation can run, the model of each baseline, and notes on the rest."""
        plan = self.plan
        wanted = [e for e in plan.evaluators if e in EVALUATORS]
        models = dict(plan.evaluator_models)
        baselines = [e for e in wanted if e in BASELINES]
        if baselines:
            write_tiny = baselines_available()
            if write_tiny is None:
                self.notes.append(
                    f"skipped {', '.join(baselines)}: `trainer.baselines` is not in this installation "
                    "(the baseline evaluators are not installed here), so Table 2 has no rows for them"
                )
                wanted = [e for e in wanted if e not in BASELINES]
            elif plan.smoke:
                tiny = write_tiny(self.out / "tiny-models")
                for e in baselines:
                    if e in tiny:
                        models.setdefault(e, str(tiny[e]))
                self.notes.append(
                    "baselines on tiny random models (`trainer.baselines.write_tiny_models`): "
                    + ", ".join(f"{e}: `{Path(models[e]).name}`" for e in baselines if e in models)
                )
        return wanted, models

    # -- steps ---------------------------------------------------------------------------------
    def train(
        self, runs: list[tuple[str, str, int]], url: str | None, models: dict[str, str], options: set[str]
    ) -> None:
        todo = [r for r in runs if not self.folder.done("train-" + run_name(*r))]
        done = len(runs) - len(todo)
        if not todo:
            return
        self.say(f"training: {len(todo)} of {len(runs)} runs to do ({self.train_jobs} at a time)")
        live: list[tuple[tuple, subprocess.Popen, float, Any]] = []
        queue = list(todo)
        while queue or live:
            while queue and len(live) < self.train_jobs:
                ev, ws, seed = queue.pop(0)
                name = run_name(ev, ws, seed)
                run_dir = self.out / "train" / name
                cmd, notes = train_command(self.plan, ev, ws, seed, run_dir, url, options, models)
                for n in notes:
                    if n not in self.notes:
                        self.notes.append(n)
                run_dir.parent.mkdir(parents=True, exist_ok=True)
                logf = open(self.out / "train" / f"{name}.log", "a")
                logf.write(f"$ {shlex.join(cmd)}\n")
                logf.flush()
                env = {**os.environ, "PYTHONUNBUFFERED": "1"}
                if self.api_key and self.url:  # the key of the service given by --url (the trainer reads ALVA_API_KEY)
                    env["ALVA_API_KEY"] = self.api_key
                live.append(
                    (
                        (ev, ws, seed),
                        subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env),
                        time.monotonic(),
                        logf,
                    )
                )
            time.sleep(0.5)
            for item in list(live):
                (ev, ws, seed), proc, began, logf = item
                if proc.poll() is None:
                    continue
                live.remove(item)
                logf.close()
                name = run_name(ev, ws, seed)
                wall = time.monotonic() - began
                tail = (self.out / "train" / f"{name}.log").read_text().strip().splitlines()
                done += 1
                if proc.returncode == 0:
                    try:
                        result = json.loads(tail[-1])
                    except (ValueError, IndexError):
                        result = {}
                    self.folder.mark("train-" + name, {"wall_s": round(wall, 1), "result": result})
                    best = result.get("best_success_rate")
                    self.say(
                        f"train {done}/{len(runs)} {name}: done in {wall:.0f} s"
                        + (f", max task completion {100 * best:.0f}%" if best is not None else "")
                    )
                else:
                    self.folder.fail("train-" + name, {"returncode": proc.returncode, "log_tail": tail[-15:]})
                    self.say(
                        f"train {done}/{len(runs)} {name}: FAILED (exit {proc.returncode}); see "
                        f"{self.out / 'train' / (name + '.log')}; a rerun tries it again"
                    )

    def collect(self) -> Path:
        data = self.out / "data"
        if self.folder.done("collect"):
            return data
        plan = self.plan
        if plan.balanced:
            from evaluation.collect import collect

            self.say("collecting the balanced set of graded controllers")
            entries, warnings = collect(
                data,
                plan.workspaces,
                plan.tasks or 3,
                max(1, plan.per_workspace // (3 * (plan.tasks or 3))),
                plan.seed,
                progress=self.progress,
                name="reproduce",
            )
        else:
            from evaluation.collect import collect_from_checkpoints

            runs = [
                self.out / "train" / run_name("oracle", ws, s)
                for ws in plan.workspaces
                for s in plan.seeds
                if self.folder.done("train-" + run_name("oracle", ws, s))
            ]
            if not runs:
                raise ReproduceError("no finished oracle run to collect from (see the train-oracle failures above)")
            self.say(
                f"collecting {plan.per_workspace} trajectories per workspace "
                f"from the policies of {len(runs)} oracle runs"
            )
            entries, warnings = collect_from_checkpoints(
                data,
                runs,
                plan.per_workspace,
                plan.seed,
                plan.max_stages,
                self.progress,
                name="reproduce",
                tasks=plan.tasks,
            )
        for w in warnings:
            self.say("collect warning: " + w)
        self.folder.mark("collect", {"trajectories": len(entries), "warnings": warnings})
        return data

    def sweep(self, data: Path, url: str) -> None:
        if self.folder.done("sweep"):
            return
        from alva.client import Client
        from evaluation.cli import sweep_configs
        from evaluation.dataset import load_dataset
        from evaluation.runner import RunConfig, run_assessments, run_pairs

        plan = self.plan
        ds = load_dataset(data)
        configs = sweep_configs(plan.segment_lengths, plan.base_length, ablations=True)
        client = Client(url, api_key=self.api_key, max_connections=self.concurrency + 4)
        pending = False
        try:
            for i, config in enumerate(configs, start=1):
                out = self.out / "sweep" / config.name
                s = run_assessments(
                    ds,
                    out,
                    client,
                    config,
                    self.concurrency,
                    self.timeout_s,
                    progress=self.progress,
                    poll_s=2.0,
                    log=self.say,
                )
                self.say(f"sweep {i}/{len(configs)} {config.name}: {s.line()}")
                self._check(s)
                pending |= bool(s.timed_out)
                if config == RunConfig(plan.base_length):
                    p = run_pairs(
                        out,
                        client,
                        self.concurrency,
                        self.timeout_s,
                        plan.seed,
                        plan.opponents,
                        progress=self.progress,
                        poll_s=2.0,
                        log=self.say,
                    )
                    self.say(f"sweep {i}/{len(configs)} {config.name} preference: {p.line('pairs')}")
                    self._check(p)
                    pending |= bool(p.timed_out)
        finally:
            client.close()
        if pending:
            self.say("sweep: some trajectories are still pending; rerun the same command to collect them")
            return
        self.folder.mark("sweep", {"runs": [c.name for c in configs]})

    @staticmethod
    def _check(summary) -> None:
        if summary.aborted:
            raise ReproduceError(f"the evaluation sweep stopped: {summary.aborted}")

    # -- the whole protocol --------------------------------------------------------------------
    def run(self, stack_env: dict[str, str] | None) -> Path:
        plan = self.plan
        with self.folder.locked():
            self.folder.check_plan(plan)
            evaluators, models = self.evaluators_to_run()
            options = train_cli_options()
            oracle = plan.train_runs(["oracle"]) if "oracle" in evaluators else []
            others = plan.train_runs([e for e in evaluators if e != "oracle"])
            if not oracle and not plan.balanced:
                raise ReproduceError(
                    "the paper's data comes from the oracle runs' policies: keep oracle in --evaluators, "
                    "or pass --balanced"
                )
            try:
                self.say(f"step 1/5 train-oracle: {len(oracle)} runs")
                self.train(oracle, None, models, options)
                self.say("step 2/5 collect")
                data = self.collect()
                need_service = not self.folder.done("sweep") or any(
                    not self.folder.done("train-" + run_name(*r)) for r in others if r[0] == "alva"
                )
                if need_service and self.url is None and stack_env is None:
                    raise ReproduceError("no service: pass --url, or let reproduce start one (set ALVA_VLM_PROVIDER)")
                own = need_service and self.url is None
                with service_stack(stack_env or {}, log_dir=self.out) if own else _given(self.url) as url:
                    if own:
                        self.say(
                            f"service stack up at {url} (embedded Redis, API, 2 workers; provider "
                            f"{(stack_env or {}).get('ALVA_VLM_PROVIDER')})"
                        )
                    self.say("step 3/5 sweep")
                    if url is not None:  # None only when neither the sweep nor an alva run is left to do
                        self.sweep(data, url)
                    trained = ", ".join(e for e in evaluators if e != "oracle") or "no other evaluator"
                    self.say(f"step 4/5 train: {len(others)} runs of {trained}")
                    self.train(others, url, models, options)
            finally:
                self.say("step 5/5 report")
                path = self.report(evaluators)
        self.say(f"report: {path}")
        return path

    def report(self, evaluators: list[str]) -> Path:
        from evaluation.reproduce_report import write_report

        return write_report(self, evaluators)


@contextmanager
def _given(url: str | None) -> Iterator[str | None]:
    yield url

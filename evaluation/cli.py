"""`alva eval`: collect labelled trajectories, run them through the service, sweep, report.

Mounted by alva/cli.py as `app.add_typer(evaluation.cli.app, name="eval")`; also runnable as
`python -m evaluation`. gymnasium/minigrid (collect) and matplotlib (report) load inside the
commands only.

Exit codes: 0 done; 1 a bad data set, run folder or option; 2 a usage error; 3 the service
refused the API key; 5 some trajectories are still pending after --timeout (rerun to resume);
6 the service cannot be reached; 130 interrupted (rerun the same command to resume).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    help="The evaluation harness: labelled data sets, runs against the service, sweeps, reports (docs/evaluation.md).",
    no_args_is_help=True,
    add_completion=False,
)

EXIT_OK, EXIT_BAD, EXIT_AUTH, EXIT_PENDING, EXIT_UNREACHABLE, EXIT_INTERRUPTED = 0, 1, 3, 5, 6, 130

Url = typer.Option("http://127.0.0.1:8000", "--url", envvar="ALVA_URL", help="The service's base URL (ALVA_URL).")
ApiKey = typer.Option(None, "--api-key", envvar="ALVA_API_KEY", help="Bearer token, when the service needs one.")
Concurrency = typer.Option(8, "--concurrency", "-j", min=1, help="Trajectories (or pairs) in flight at once.")
Timeout = typer.Option(
    900.0, "--timeout", help="Seconds to wait for one trajectory's result before leaving it pending."
)
Progress = typer.Option(None, "--progress/--no-progress", help="Progress bars [default: when stderr is a terminal].")
Cache = typer.Option(
    None,
    "--cache/--no-cache",
    help="Send options.cache: --no-cache asks the service for fresh VLM answers, not its cached ones for identical "
    "inputs [default: the service's]. Cached answers are left out of the latencies either way.",
)
Opponents = typer.Option(
    None,
    "--opponents",
    min=1,
    help="Pairwise mode: compare each trajectory with about K others of its instruction, drawn without the labels "
    "[default: every pair of an instruction, n(n-1)/2 calls].",
)
Repeats = typer.Option(
    1,
    "--repeats",
    min=1,
    help="Test–retest: R independent assessments of every trajectory, the cache bypassed (options.cache=false).",
)
Mode = typer.Option("two-stage", "--mode", help="two-stage (the paper's) or one-stage (one VLM call per trajectory).")
PromptVariant = typer.Option(
    None, "--prompt-variant", help="options.prompt_variant: a paraphrase set of the prompts [the service's default]."
)
FrameSelection = typer.Option(
    "all",
    "--frame-selection",
    help="options.frame_selection: all (the paper's) or changed (frames with no visible change left out).",
)
Samples = typer.Option(
    None, "--samples", min=1, max=16, help="options.samples k: Stage 2 asked k times, majority vote."
)
Distribution = typer.Option(
    False, "--distribution", help="options.distribution: the digits' probabilities and expected_score."
)
Explain = typer.Option(False, "--explain", help="options.explain: which segment first went wrong (localisation).")
PollWait = typer.Option(
    5.0, "--poll-wait", min=0.1, help="Seconds each GET ?wait= holds (Ctrl-C waits for at most this)."
)


def _err(text: str) -> None:
    typer.echo(f"alva eval: {text}", err=True)


def _progress(flag: Optional[bool]) -> bool:
    return sys.stderr.isatty() if flag is None else flag


def _load(dataset: Path):
    from evaluation.dataset import DatasetError, load_dataset

    try:
        return load_dataset(dataset)
    except (DatasetError, OSError, ValueError) as exc:
        _err(str(exc))
        raise typer.Exit(EXIT_BAD) from None


def _need(what: str):
    """Import a module of an optional extra, or exit with how to install it."""
    import importlib

    try:
        return importlib.import_module(what)
    except ImportError:
        _err(f"this command needs {what}: pip install 'alva[trainer]' (gymnasium, minigrid, matplotlib)")
        raise typer.Exit(EXIT_BAD) from None


def _split_ints(text: str, what: str) -> list[int]:
    try:
        values = [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise typer.BadParameter(f"{what}: a comma-separated list of integers, e.g. 5,10,20") from None
    if not values:
        raise typer.BadParameter(f"{what}: give at least one value")
    return values


@app.command()
def collect(
    out: Path = typer.Argument(..., help="Folder to write the data set to (index.jsonl, trajectories/*.npz)."),
    workspaces: str = typer.Option(
        "PickupPutNext,OpenPickup,KeyUnlock,GoToPickup", "--workspaces", help="Comma-separated workspace names."
    ),
    tasks: Optional[int] = typer.Option(
        None,
        "--tasks",
        min=1,
        max=10,
        help="Tasks per workspace, of the ten fixed ones [3; --from-checkpoints: all ten].",
    ),
    per_outcome: int = typer.Option(
        2, "--per-outcome", min=1, help="Trajectories per task of each outcome: success, partial, failure."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of every roll-out (a collection is reproducible)."),
    max_attempts: int = typer.Option(
        40, "--max-attempts", min=1, help="Most roll-outs per task to fill the outcome classes."
    ),
    max_steps: Optional[int] = typer.Option(
        None, "--max-steps", min=1, help="Episode step limit [default: the workspace's, 48]."
    ),
    tile_size: int = typer.Option(
        32, "--tile-size", min=4, help="Pixels per grid tile; frames are 7 tiles square (32: 224x224)."
    ),
    name: Optional[str] = typer.Option(
        None, "--name", help="The data set's name in runs and reports [the folder's name]."
    ),
    force: bool = typer.Option(False, "--force", help="Write into a folder that already holds a data set."),
    from_checkpoints: Optional[list[Path]] = typer.Option(
        None,
        "--from-checkpoints",
        help="The paper's data: roll out the policies a trainer run kept at several training stages "
        "(RUN_DIR/snapshots/, or its checkpoint.pt), natural mix of outcomes. "
        "A run folder or a folder of run folders; repeatable. "
        "Without it: the balanced set of graded controllers.",
    ),
    per_workspace: int = typer.Option(
        500, "--per-workspace", min=1, help="--from-checkpoints: trajectories per workspace (the paper: about 500)."
    ),
    max_stages: Optional[int] = typer.Option(
        None,
        "--max-stages",
        min=1,
        help="--from-checkpoints: use at most this many snapshots per run, spread evenly [all].",
    ),
    action_failure: float = typer.Option(
        0.0,
        "--action-failure",
        min=0.0,
        max=1.0,
        help="Imperfect execution: each action silently does nothing with this probability (the frame "
        "repeats; the log still names the action). Seeded.",
    ),
    occlusion: float = typer.Option(
        0.0,
        "--occlusion",
        min=0.0,
        max=1.0,
        help="Each frame gets a grey rectangle over one random quarter with this probability. Seeded.",
    ),
    progress: Optional[bool] = Progress,
) -> None:
    """Roll out controllers on the BabyAI workspaces (graded, balanced; or trained policies at several
    stages); write .npz files and labels."""
    _need("minigrid")
    from evaluation.collect import collect as do_collect
    from evaluation.collect import collect_from_checkpoints, describe

    if (out / "index.jsonl").exists() and not force:
        _err(f"{out} already holds a data set (index.jsonl); pass --force to overwrite it")
        raise typer.Exit(EXIT_BAD)
    names = [w.strip() for w in workspaces.split(",") if w.strip()]
    if from_checkpoints and (action_failure or occlusion):
        _err("--action-failure and --occlusion apply to the graded controllers, not --from-checkpoints")
        raise typer.Exit(EXIT_BAD)
    try:
        if from_checkpoints:
            entries, warnings = collect_from_checkpoints(
                out,
                list(from_checkpoints),
                per_workspace,
                seed,
                max_stages,
                _progress(progress),
                name=name,
                tasks=tasks,
            )
        else:
            entries, warnings = do_collect(
                out,
                names,
                tasks or 3,
                per_outcome,
                seed,
                max_attempts,
                max_steps,
                tile_size,
                _progress(progress),
                name=name,
                action_failure=action_failure,
                occlusion=occlusion,
            )
    except ValueError as exc:
        _err(str(exc))
        raise typer.Exit(EXIT_BAD) from None
    typer.echo(f"{len(entries)} trajectories in {out}")
    typer.echo(describe(entries))
    for w in warnings:
        _err("warning: " + w)


@app.command()
def check(dataset: Path = typer.Argument(..., help="A data set folder.")) -> None:
    """Check a data set folder (your own, or a collected one) and print its outcome mix."""
    from evaluation.collect import describe
    from evaluation.dataset import read_trajectory

    ds = _load(dataset)
    for e in ds:
        try:
            t = read_trajectory(ds.path(e))
        except Exception as exc:  # noqa: BLE001 - report whatever numpy says
            _err(f"{e['file']}: not a readable .npz ({exc})")
            raise typer.Exit(EXIT_BAD) from None
        frames, actions = t["frames"], t["actions"]
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype.name != "uint8":
            _err(f"{e['file']}: frames must be uint8 [T+1,H,W,3], got {frames.dtype} {frames.shape}")
            raise typer.Exit(EXIT_BAD)
        if len(frames) != len(actions) + 1:
            _err(f"{e['file']}: {len(frames)} frames for {len(actions)} actions (need actions + 1)")
            raise typer.Exit(EXIT_BAD)
        if not (t["instruction"] or e.get("instruction")):
            _err(f"{e['file']}: no instruction in the .npz or the index line")
            raise typer.Exit(EXIT_BAD)
    typer.echo(f"{ds.root}: {len(ds)} trajectories, all readable")
    typer.echo(describe(ds.entries))


def _client(url: str, api_key: Optional[str], concurrency: int):
    from alva.client import Client

    return Client(url, api_key=api_key, max_connections=concurrency + 4)


def _finish(summaries: list, what: str = "trajectories") -> int:
    code = EXIT_OK
    for s in summaries:
        for e in s.errors[:20]:
            _err(e)
        if s.aborted:
            _err(s.aborted)
            if "API key" in s.aborted:
                return EXIT_AUTH
            if s.aborted.startswith("interrupted"):
                return EXIT_INTERRUPTED
            return EXIT_UNREACHABLE
        if s.timed_out:
            code = EXIT_PENDING
    return code


def _run_one(
    ds,
    out: Path,
    client,
    config,
    concurrency,
    timeout,
    retry_failed,
    pairwise,
    seed,
    progress,
    poll_wait,
    cache: Optional[bool] = None,
    opponents: Optional[int] = None,
    repeats: int = 1,
) -> int:
    from evaluation.runner import run_assessments, run_pairs

    extra = {
        k: v for k, v in {"cache": cache, "scene": ds.info.get("scene")}.items() if v is not None
    }  # scene: dataset.json
    try:
        summary = run_assessments(
            ds,
            out,
            client,
            config,
            concurrency,
            timeout,
            retry_failed,
            progress,
            poll_wait,
            log=_err,
            extra_options=extra,
            repeats=repeats,
        )
    except ValueError as exc:
        _err(str(exc))
        return EXIT_BAD
    typer.echo(f"{config.name}: {summary.line()}  ->  {out}")
    code = _finish([summary])
    if code not in (EXIT_OK, EXIT_PENDING) or not pairwise:
        return code
    try:
        pairs = run_pairs(
            out, client, concurrency, timeout, seed, opponents, retry_failed, progress, poll_wait, log=_err
        )
    except ValueError as exc:
        _err(str(exc))
        return EXIT_BAD
    typer.echo(f"{config.name} pairwise: {pairs.line('pairs')}")
    return max(code, _finish([pairs], "pairs"))


@app.command()
def run(
    dataset: Path = typer.Argument(..., help="A data set folder (index.jsonl + .npz files)."),
    url: str = Url,
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder [runs/eval/<data set>/<config>]."),
    segment_length: int = typer.Option(10, "--segment-length", "-F", min=2, help="Frames per segment F."),
    no_actions: bool = typer.Option(False, "--no-actions", help="Ablation: leave the action list out of Ψ_S."),
    no_timesteps: bool = typer.Option(False, "--no-timesteps", help="Ablation: no timestep labels on the composites."),
    pairwise: bool = typer.Option(False, "--pairwise", help="Then compare pairs of one instruction (POST /compare)."),
    seed: int = typer.Option(0, "--seed", help="Seed of which trajectory of a pair is shown as A."),
    concurrency: int = Concurrency,
    timeout: float = Timeout,
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Submit again what ended failed or was refused."),
    api_key: Optional[str] = ApiKey,
    progress: Optional[bool] = Progress,
    poll_wait: float = PollWait,
    cache: Optional[bool] = Cache,
    opponents: Optional[int] = Opponents,
    repeats: int = Repeats,
    mode: str = Mode,
    prompt_variant: Optional[str] = PromptVariant,
    frame_selection: str = FrameSelection,
    samples: Optional[int] = Samples,
    distribution: bool = Distribution,
    explain: bool = Explain,
) -> None:
    """Assess every trajectory of DATASET (resumable: rerun the same command after an interruption)."""
    from evaluation.runner import FRAME_SELECTIONS, MODES, RunConfig

    if mode not in MODES:
        raise typer.BadParameter(f"--mode: one of {', '.join(MODES)}")
    if frame_selection not in FRAME_SELECTIONS:
        raise typer.BadParameter(f"--frame-selection: one of {', '.join(FRAME_SELECTIONS)}")
    if repeats > 1 and cache:
        raise typer.BadParameter("--repeats bypasses the cache (fresh answers); leave --cache out")
    ds = _load(dataset)
    config = RunConfig(
        segment_length,
        not no_actions,
        not no_timesteps,
        mode=mode,
        prompt_variant=prompt_variant,
        frame_selection=frame_selection,
        samples=samples,
        distribution=distribution,
        explain=explain,
    )
    out = out or Path("runs") / "eval" / ds.name / config.name
    client = _client(url, api_key, concurrency)
    try:
        code = _run_one(
            ds,
            out,
            client,
            config,
            concurrency,
            timeout,
            retry_failed,
            pairwise,
            seed,
            _progress(progress),
            poll_wait,
            cache,
            opponents,
            repeats,
        )
    finally:
        client.close()
    raise typer.Exit(code)


def sweep_configs(
    segment_lengths: list[int],
    base_length: int,
    ablations: bool,
    prompt_variants: list[str] | None = None,
    one_stage: bool = False,
    frame_selections: list[str] | None = None,
):
    """The base configuration first, then the other segment lengths, then the ablations, then one
    run per prompt variant, the one-stage baseline and one run per frame selection (all at the base
    configuration; `all` is the base run itself)."""
    from evaluation.runner import ABLATIONS, RunConfig

    configs = [RunConfig(base_length)] + [RunConfig(f) for f in segment_lengths]
    if ablations:
        configs += [RunConfig(base_length, a, t) for a, t in ABLATIONS.values()]
    configs += [RunConfig(base_length, prompt_variant=v) for v in prompt_variants or []]
    if one_stage:
        configs.append(RunConfig(base_length, mode="one-stage"))
    configs += [RunConfig(base_length, frame_selection=f) for f in frame_selections or []]
    seen, unique = set(), []
    for c in configs:
        if c not in seen:
            seen.add(c)
            unique.append(c)
    return unique


@app.command()
def sweep(
    dataset: Path = typer.Argument(..., help="A data set folder."),
    url: str = Url,
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Sweep folder, one run folder per configuration [runs/eval/<data set>]."
    ),
    segment_lengths: str = typer.Option(
        "5,10,20", "--segment-lengths", help="Segment lengths F to sweep (with actions and timesteps)."
    ),
    base_length: int = typer.Option(10, "--base-segment-length", min=2, help="F of the base run and of the ablations."),
    ablations: bool = typer.Option(
        True, "--ablations/--no-ablations", help="Also video only, + timesteps, + actions at the base F."
    ),
    pairwise: bool = typer.Option(True, "--pairwise/--no-pairwise", help="Pairwise preferences on the base run."),
    seed: int = typer.Option(0, "--seed", help="Seed of which trajectory of a pair is shown as A."),
    report: bool = typer.Option(True, "--report/--no-report", help="Write the report to <out>/report when done."),
    concurrency: int = Concurrency,
    timeout: float = Timeout,
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Submit again what ended failed or was refused."),
    api_key: Optional[str] = ApiKey,
    progress: Optional[bool] = Progress,
    poll_wait: float = PollWait,
    cache: Optional[bool] = Cache,
    opponents: Optional[int] = Opponents,
    prompt_variants: Optional[str] = typer.Option(
        None,
        "--prompt-variants",
        help="Prompt paraphrases: one run per variant (options.prompt_variant) at the base configuration, "
        "comma-separated; the report gives the metrics per variant and their spread.",
    ),
    one_stage: bool = typer.Option(
        False, "--one-stage", help="Also the one-stage baseline (options.mode=one-stage) at the base configuration."
    ),
    frame_selections: Optional[str] = typer.Option(
        None,
        "--frame-selections",
        help="Frame selections (options.frame_selection), comma-separated, e.g. all,changed: one run each at the "
        "base configuration (all is the base run); the report gives the metrics and image bytes per setting.",
    ),
    repeats: int = typer.Option(
        1, "--repeats", min=1, help="Test–retest on the base run: R assessments per trajectory, cache bypassed."
    ),
) -> None:
    """Run the data set under every configuration of the sweep (each run resumable), then report."""
    from evaluation.runner import FRAME_SELECTIONS, RunConfig, now

    ds = _load(dataset)
    lengths = _split_ints(segment_lengths, "--segment-lengths")
    if min(lengths) < 2:
        raise typer.BadParameter("--segment-lengths: every F must be at least 2")
    variants = [v.strip() for v in (prompt_variants or "").split(",") if v.strip()]
    if prompt_variants is not None and not variants:
        raise typer.BadParameter("--prompt-variants: give at least one variant name, e.g. paper,plain,terse")
    selections = [f.strip() for f in (frame_selections or "").split(",") if f.strip()]
    if frame_selections is not None and (not selections or not set(selections) <= set(FRAME_SELECTIONS)):
        raise typer.BadParameter(f"--frame-selections: comma-separated, each one of {', '.join(FRAME_SELECTIONS)}")
    if repeats > 1 and cache:
        raise typer.BadParameter("--repeats bypasses the cache (fresh answers); leave --cache out")
    configs = sweep_configs(lengths, base_length, ablations, variants, one_stage, selections)
    out = out or Path("runs") / "eval" / ds.name
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(
        json.dumps(
            {
                "dataset": str(ds.root),
                "base": RunConfig(base_length).name,
                "runs": [c.name for c in configs],
                "updated_at": now(),
            },
            indent=2,
        )
        + "\n"
    )
    client = _client(url, api_key, concurrency)
    code = EXIT_OK
    try:
        for config in configs:
            is_base = config == RunConfig(base_length)
            with_pairs = pairwise and is_base
            code = max(
                code,
                _run_one(
                    ds,
                    out / config.name,
                    client,
                    config,
                    concurrency,
                    timeout,
                    retry_failed,
                    with_pairs,
                    seed,
                    _progress(progress),
                    poll_wait,
                    cache,
                    opponents,
                    repeats if is_base else 1,
                ),
            )
            if code not in (EXIT_OK, EXIT_PENDING):
                raise typer.Exit(code)
    finally:
        client.close()
    if report:
        _need("matplotlib")
        from evaluation.report import build_report

        path = build_report([out / c.name for c in configs], out / "report", base=RunConfig(base_length).name)
        typer.echo(f"report: {path}")
    raise typer.Exit(code)


@app.command("report")
def report_cmd(
    runs: list[Path] = typer.Argument(..., help="Run folders, or sweep folders holding run folders."),
    out: Path = typer.Option(Path("report"), "--out", "-o", help="Folder for report.md, metrics.json and figures/."),
    base: Optional[str] = typer.Option(
        None, "--base", help="The run of the per-workspace tables [F10-both, if present]."
    ),
    title: Optional[str] = typer.Option(None, "--title", help="The report's title."),
    note: Optional[list[str]] = typer.Option(None, "--note", help="A paragraph under the title (repeatable)."),
    all_confusions: bool = typer.Option(
        False, "--all-confusions", help="A confusion-matrix figure for every run, not only the base."
    ),
) -> None:
    """Write the Markdown report (tables of the paper), PNG figures and metrics.json."""
    _need("matplotlib")
    from evaluation.report import build_report

    try:
        path = build_report(
            list(runs), out, base=base, title=title, notes=list(note or []), all_confusions=all_confusions
        )
    except (FileNotFoundError, ValueError) as exc:
        _err(str(exc))
        raise typer.Exit(EXIT_BAD) from None
    typer.echo(f"report: {path}")


def reproduce(
    out: Path = typer.Argument(Path("runs/reproduce"), help="The run folder (resumable: rerun the same command)."),
    smoke: bool = typer.Option(
        False,
        "--smoke",
        help="The whole path in minutes, here: own stack on the simulated (mock) VLM, "
        "tiny budgets, tiny random baselines; the report says so everywhere.",
    ),
    url: Optional[str] = typer.Option(
        None,
        "--url",
        envvar="ALVA_URL",
        help="A running service (default: start one "
        "here, as `alva up` does, on the VLM that the ALVA_VLM_ variables configure).",
    ),
    api_key: Optional[str] = ApiKey,
    preset: Optional[str] = typer.Option(
        None,
        "--preset",
        help="Training budget: paper (500k env steps; 800k for the "
        "hardest workspace) or quick [paper; --smoke: its own tiny budget].",
    ),
    workspaces: Optional[str] = typer.Option(
        None, "--workspaces", help="Comma-separated [the four BabyAI workspaces]."
    ),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="Training seeds, comma-separated [0,1,2; --smoke: 0,1]."),
    evaluators: Optional[str] = typer.Option(None, "--evaluators", help="Of oracle, alva, clip, r3m, roboclip [all]."),
    evaluator_model: Optional[list[str]] = typer.Option(
        None,
        "--evaluator-model",
        help="A baseline's weights: NAME=HUB_ID_OR_PATH, e.g. clip=openai/clip-vit-base-patch32 (repeatable).",
    ),
    per_workspace: Optional[int] = typer.Option(
        None, "--per-workspace", min=1, help="Trajectories per workspace [500; --smoke: 12]."
    ),
    tasks: Optional[int] = typer.Option(
        None, "--tasks", min=1, max=10, help="Tasks per workspace in the data set [10; --smoke: 3]."
    ),
    max_stages: Optional[int] = typer.Option(
        None, "--max-stages", min=1, help="Policy snapshots per run to collect from [all]."
    ),
    balanced: bool = typer.Option(False, "--balanced", help="Collect the balanced set of graded controllers instead."),
    segment_lengths: str = typer.Option("5,10,20", "--segment-lengths", help="Segment lengths F of the sweep."),
    opponents: Optional[int] = typer.Option(
        None,
        "--opponents",
        min=1,
        help="Preference mode: comparisons per trajectory [8; --smoke: every pair of an instruction].",
    ),
    concurrency: int = Concurrency,
    timeout: float = Timeout,
    train_jobs: Optional[int] = typer.Option(
        None, "--train-jobs", min=1, help="Training runs at once [1; --smoke: 2]."
    ),
    report_dir: Optional[Path] = typer.Option(None, "--report-dir", help="Where the report goes [OUT/report]."),
    progress: Optional[bool] = Progress,
) -> None:
    """The paper's protocol in one command: collection, the evaluation sweep, the training runs; one report
    setting this run's Tables 2, 3, 4 and A2 beside the paper's (docs/evaluation.md)."""
    import os
    import shlex

    _need("minigrid")
    _need("matplotlib")
    from evaluation.reproduce import (
        BASELINES,
        EVALUATORS,
        Plan,
        ReproduceError,
        Reproduction,
        smoke_plan,
    )

    plan = smoke_plan() if smoke else Plan()
    if preset is not None:
        if preset not in ("quick", "paper"):
            raise typer.BadParameter("--preset: quick or paper")
        plan.preset = preset
    if workspaces:
        plan.workspaces = [w.strip() for w in workspaces.split(",") if w.strip()]
    if seeds:
        plan.seeds = _split_ints(seeds, "--seeds")
    if evaluators:
        plan.evaluators = [e.strip() for e in evaluators.split(",") if e.strip()]
        bad = [e for e in plan.evaluators if e not in EVALUATORS]
        if bad:
            raise typer.BadParameter(f"--evaluators: unknown {', '.join(bad)}; of {', '.join(EVALUATORS)}")
    for item in evaluator_model or []:
        name, _, model = item.partition("=")
        if name not in BASELINES or not model:
            raise typer.BadParameter(
                f"--evaluator-model {item!r}: NAME=HUB_ID_OR_PATH with NAME one of {', '.join(BASELINES)}"
            )
        plan.evaluator_models[name] = model
    plan.per_workspace = per_workspace or plan.per_workspace
    plan.tasks = tasks or plan.tasks
    plan.max_stages = max_stages
    plan.balanced = balanced
    plan.segment_lengths = _split_ints(segment_lengths, "--segment-lengths")
    plan.opponents = opponents if opponents is not None else plan.opponents
    stack_env = None
    if smoke:
        if url:
            raise typer.BadParameter("--smoke starts its own service on the simulated VLM; leave --url out")
        stack_env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
        stack_env["ALVA_VLM_PROVIDER"] = "mock"
    elif not url:
        if not os.environ.get("ALVA_VLM_PROVIDER"):
            _err(
                "no VLM: pass --url of a running service, or set ALVA_VLM_PROVIDER (and ALVA_VLM_MODEL, ...) so that "
                "reproduce starts the service itself; `--smoke` runs on a simulated VLM"
            )
            raise typer.Exit(EXIT_BAD)
        stack_env = dict(os.environ)
    command = "alva reproduce " + shlex.join(
        sys.argv[2:] if len(sys.argv) > 1 and sys.argv[1] == "reproduce" else sys.argv[1:]
    )
    repro = Reproduction(
        plan,
        out,
        url=url,
        api_key=api_key,
        concurrency=concurrency,
        timeout_s=timeout,
        train_jobs=train_jobs or (2 if smoke else 1),
        report_dir=report_dir,
        command=command,
        progress=_progress(progress),
    )
    try:
        repro.run(stack_env)
    except ReproduceError as exc:
        _err(str(exc))
        raise typer.Exit(EXIT_BAD) from None
    except KeyboardInterrupt:
        _err("interrupted: rerun the same command to resume")
        raise typer.Exit(EXIT_INTERRUPTED) from None

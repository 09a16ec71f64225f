"""`alva train` (the closed-loop trainer) and `alva train report RUN...`.

Mounted by alva/cli.py as `app.add_typer(trainer.cli.app, name="train")`; also runnable as
`python -m trainer`. torch, gymnasium and minigrid are imported inside the commands only.

Exit codes: 0 done; 1 a configuration or run error; 2 a usage error; 3 the evaluator refused
(e.g. a wrong API key); 130 interrupted (a checkpoint was written: rerun with --resume).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import typer

app = typer.Typer(
    help="Train a language-conditioned policy with IQL, the terminal reward coming from an evaluator "
    "(`oracle`: the env's ground truth; `alva`: the assessment service over HTTP; `clip`, `r3m`, "
    "`roboclip`: the paper's baselines). Every evaluator gets the same protocol: the same update "
    "schedule, and demonstrations labelled by the evaluator itself.",
    no_args_is_help=False,
    add_completion=False,
)


@app.callback(invoke_without_command=True)
def train(
    ctx: typer.Context,
    evaluator: str = typer.Option(
        None, "--evaluator", "-e", help="oracle | alva | clip | r3m | roboclip [config: oracle]"
    ),
    preset: str = typer.Option(
        None,
        "--preset",
        help="quick: the short default budget | paper: Table A1 of the paper (500k env steps, 800k on KeyUnlock, "
        "the stand-in for its hardest floor plan); docs/trainer.md lists what still differs [quick]",
    ),
    obs: str = typer.Option(
        None,
        "--obs",
        help="symbolic: the env's grid (default, not the paper's) | rgb: 224x224 frames through a frozen "
        "ResNet-18 to 512x7x7 (the paper's; needs --encoder-weights) | cnn: a small CNN on downsampled frames",
    ),
    encoder_weights: Path = typer.Option(
        None,
        "--encoder-weights",
        exists=True,
        dir_okay=False,
        help="--obs rgb: a ResNet-18 state dict in torchvision's format (e.g. resnet18-f37072fd.pth), never downloaded",
    ),
    train_while_waiting: bool = typer.Option(
        None,
        "--train-while-waiting/--no-train-while-waiting",
        help="also take gradient steps while collection waits for rewards (not the paper's protocol: a slow "
        "evaluator then gets more updates per env step) [off]",
    ),
    evaluator_model: str = typer.Option(
        None,
        "--evaluator-model",
        help="the baseline's weights, a hub name or a local path: clip (default openai/clip-vit-base-patch32), "
        "roboclip (default microsoft/xclip-base-patch32), r3m (required: R3M's ResNet-50 model.pt)",
    ),
    workspace: str = typer.Option(
        None,
        "--workspace",
        "-w",
        help="PickupPutNext | OpenPickup | KeyUnlock | GoToPickup, or any gymnasium id [config: PickupPutNext]",
    ),
    seed: int = typer.Option(None, "--seed", "-s", help="random seed [config: 0]"),
    config: Path = typer.Option(
        None,
        "--config",
        "-c",
        exists=True,
        dir_okay=False,
        help="a .toml/.json/.yaml file of config fields (docs/trainer.md)",
    ),
    overrides: list[str] = typer.Option(None, "--set", help="override one field: --set lr=3e-4 (repeatable)"),
    steps: int = typer.Option(None, "--steps", help="total environment steps (total_env_steps)"),
    time_budget: float = typer.Option(None, "--time-budget", help="stop after this many seconds (time_budget_s)"),
    runs_dir: str = typer.Option(None, "--runs-dir", help="parent folder of run folders [config: runs]"),
    run_name: str = typer.Option(None, "--run-name", help="run folder name [{evaluator}-{workspace}-s{seed}]"),
    run_dir: Path = typer.Option(None, "--run-dir", help="the run folder itself (overrides --runs-dir/--run-name)"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in the run folder from its checkpoint"),
    service_url: str = typer.Option(
        None,
        "--service-url",
        envvar="ALVA_URL",
        help="the ALVA API base URL (evaluator alva; ALVA_SERVICE_URL still works, deprecated)",
    ),
    api_key: str = typer.Option(
        None, "--api-key", envvar="ALVA_API_KEY", show_envvar=True, help="bearer token for the API"
    ),
    progress: bool = typer.Option(None, "--progress/--no-progress", help="show a progress bar [config: on]"),
    reward: str = typer.Option(
        None,
        "--reward",
        help="terminal: the score as the last step's reward (the paper's) | expected: the service's expected_score "
        "there (sends distribution: true) | progress: the increase of the per-prefix score at each segment's last "
        "step (sends progress: true; beyond the paper) [terminal]",
    ),
    samples: int = typer.Option(
        None, "--samples", help="alva: Stage 2 asked k times (1-16), the score their majority vote [once]"
    ),
    demos_per_task: int = typer.Option(
        None, "--demos-per-task", help="bot demonstrations per task in the buffer; 0: learn without any [config: 10]"
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log the evaluator's retries"),
) -> None:
    """Run (or resume) one training run; see `alva train report` for the curves and table."""
    if ctx.invoked_subcommand is not None:
        return
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from .config import build_config

    if service_url is None and os.environ.get("ALVA_SERVICE_URL"):  # the deprecated name of ALVA_URL
        from alva.client import default_url

        service_url = default_url(warn=lambda message: typer.echo(f"warning: {message}", err=True))
    try:
        cfg = build_config(
            str(config) if config else None,
            overrides or [],
            evaluator=evaluator,
            workspace=workspace,
            preset=preset,
            obs=obs,
            encoder_weights=str(encoder_weights) if encoder_weights else None,
            train_while_waiting=train_while_waiting,
            seed=seed,
            total_env_steps=steps,
            time_budget_s=time_budget,
            runs_dir=runs_dir,
            run_name=run_name,
            service_url=service_url,
            api_key=api_key,
            progress=progress,
            evaluator_model=evaluator_model,
            reward=reward,
            samples=samples,
            demos_per_task=demos_per_task,
        )
    except (ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None

    from .evaluators import EvaluatorError
    from .loop import train as run_training

    try:
        result = run_training(cfg, run_dir=str(run_dir) if run_dir else None, resume=resume)
    except KeyboardInterrupt:
        typer.echo("interrupted: checkpoint written; continue with --resume", err=True)
        raise typer.Exit(130) from None
    except EvaluatorError as exc:
        typer.echo(f"evaluator error: {exc}", err=True)
        raise typer.Exit(3) from None
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(json.dumps(result))


@app.command("report")
def report(
    runs: list[Path] = typer.Argument(..., help="run folders, or folders holding run folders"),
    out: Path = typer.Option(Path("train-report"), "--out", "-o", help="folder for curves.png, table.md, report.md"),
    metric: str = typer.Option("success_rate", "--metric", help="the metrics.csv column to report"),
    baseline: bool = typer.Option(False, "--random-baseline", help="add a random policy's rate per workspace"),
    title: str = typer.Option("Training report", "--title"),
    report_name: str = typer.Option("report.md", "--report-name", help="file name of the Markdown report"),
    preamble: Path = typer.Option(
        None, "--preamble", exists=True, dir_okay=False, help="a Markdown file put under the title"
    ),
) -> None:
    """Learning curves (mean ± std over seeds, one panel per workspace) and the max-rate table."""
    from .report import write_report

    try:
        res = write_report(
            runs,
            out,
            metric=metric,
            baseline=baseline,
            title=title,
            report_name=report_name,
            preamble=preamble.read_text().rstrip() + "\n\n" if preamble else "",
        )
    except FileNotFoundError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(res["table"])
    typer.echo(f"wrote {res['png']} and {res['report']}")

"""The `alva` command: up, serve, worker, assess (and train, eval from their own parts)."""

from __future__ import annotations

import ipaddress
import json
import os
import sys
from pathlib import Path
from typing import NoReturn, Optional

import typer

app = typer.Typer(help="ALVA: a two-stage VLM assessment service for embodied trajectories.", no_args_is_help=True)

Provider = typer.Option(None, "--provider", help="VLM provider (openai, hf, mock); overrides ALVA_VLM_PROVIDER.")


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _settings_with(provider: str | None):
    if provider:
        os.environ["ALVA_VLM_PROVIDER"] = provider
    from alva.settings import get_settings

    get_settings.cache_clear()
    try:
        return get_settings()
    except Exception as exc:  # pydantic's message names the variable
        typer.echo(f"alva: bad configuration: {exc}", err=True)
        raise typer.Exit(2) from None


def _require_provider(settings) -> None:
    if settings.vlm_provider is None:
        typer.echo(
            "alva: no VLM configured. Set ALVA_VLM_PROVIDER=openai (with ALVA_VLM_MODEL, ALVA_VLM_BASE_URL and a key), "
            "hf (with ALVA_VLM_MODEL), or mock for a dry run, or pass --provider.",
            err=True,
        )
        raise typer.Exit(2)


@app.command()
def up(
    host: str = typer.Option("127.0.0.1", help="Address the API binds to."),
    port: int = typer.Option(8000, help="Port of the API."),
    workers: int = typer.Option(2, "--workers", "-w", min=1, help="Number of worker processes."),
    provider: Optional[str] = Provider,
    data_dir: Path = typer.Option(Path(".alva"), help="Where the embedded Redis keeps its append-only file."),
) -> None:
    """API, workers and (when ALVA_REDIS_URL is unset) an embedded Redis, on one machine. Ctrl-C stops all."""
    from alva.processes import Supervisor
    from alva.redis_server import EmbeddedRedis

    settings = _settings_with(provider)
    _require_provider(settings)
    if settings.api_key is None and not _is_loopback(host):
        typer.echo(
            f"alva: ALVA_API_KEY is not set, so the API binds to 127.0.0.1 only (not {host}); set a key to expose it.",
            err=True,
        )
        host = "127.0.0.1"
    env = dict(os.environ)
    redis = None
    if not settings.redis_url:
        redis = EmbeddedRedis(data_dir / "redis").start()
        env["ALVA_REDIS_URL"] = redis.url
        typer.echo(f"alva: embedded Redis at {redis.url} (append-only file in {data_dir / 'redis'})")
    supervisor = Supervisor()
    try:
        me = [sys.executable, "-m", "alva"]
        supervisor.start("api", me + ["serve", "--host", host, "--port", str(port)], env)
        supervisor.start("workers", me + ["worker", "-n", str(workers)], env)
        typer.echo(
            f"alva: API at http://{host}:{port} (docs at /docs), {workers} worker(s), "
            f"VLM provider {settings.vlm_provider}. Ctrl-C stops."
        )
        code = supervisor.wait()
    finally:
        supervisor.stop()
        if redis:
            redis.stop()
    raise typer.Exit(code)


@app.command()
def serve(
    host: str = typer.Option("127.0.0.1", help="Address to bind."),
    port: int = typer.Option(8000, help="Port to bind."),
    log_level: str = typer.Option("info", help="uvicorn log level."),
    processes: int = typer.Option(
        1, "--processes", min=1, help="uvicorn worker processes (request metrics are per process)."
    ),
) -> None:
    """Run the HTTP API under uvicorn (needs ALVA_REDIS_URL)."""
    import uvicorn

    settings = _settings_with(None)
    if not settings.redis_url:
        typer.echo(
            "alva: ALVA_REDIS_URL is not set; point it at Redis, or use `alva up` for an embedded one.", err=True
        )
        raise typer.Exit(2)
    from alva.logs import configure_logging
    from service.http_protocol import protocol_path

    configure_logging(settings.log_format, log_level, "api")
    # `http=`: uvicorn's own protocol plus a deadline on request heads (ALVA_HEADER_TIMEOUT_S),
    # which uvicorn lacks; bodies have theirs in the app (ALVA_BODY_TIMEOUT_S).
    uvicorn.run(
        "service.app:create_app",
        factory=True,
        host=host,
        port=port,
        log_config=None,
        log_level=log_level,
        timeout_graceful_shutdown=10,
        workers=processes,
        http=protocol_path(),
    )


@app.command()
def worker(
    processes: int = typer.Option(1, "--processes", "-n", min=1, help="Number of worker processes."),
    threads: int = typer.Option(
        None, "--threads", "-t", min=1, help="RQ workers per process, in threads (default ALVA_WORKER_THREADS)."
    ),
    provider: Optional[str] = Provider,
    burst: bool = typer.Option(False, help="Exit when the queues are empty (one process only)."),
) -> None:
    """Run assessment workers (RQ, JSON serializer, Stage 2 before Stage 1): N processes x T threads."""
    settings = _settings_with(provider)
    _require_provider(settings)
    if not settings.redis_url:
        typer.echo("alva: ALVA_REDIS_URL is not set; workers need the Redis the API writes to.", err=True)
        raise typer.Exit(2)
    if processes == 1:
        from worker.run import run_worker
        from worker.vlm import VLMError

        try:
            run_worker(settings, burst=burst, threads=threads or settings.worker_threads)
        except VLMError as exc:
            typer.echo(f"alva: {exc}", err=True)
            raise typer.Exit(2) from None
        return
    from alva.processes import Supervisor

    supervisor = Supervisor()
    for i in range(processes):
        args = [sys.executable, "-m", "alva", "worker", "-n", "1"] + (["--threads", str(threads)] if threads else [])
        supervisor.start(f"worker {i}", args, dict(os.environ))
    raise typer.Exit(supervisor.wait())


# `alva assess` exit codes, for scripts.
EXIT_DONE, EXIT_REFUSED, EXIT_INVALID, EXIT_FAILED, EXIT_TIMEOUT, EXIT_UNREACHABLE = 0, 1, 3, 4, 5, 6
Url = typer.Option(
    None,
    "--url",
    envvar="ALVA_URL",
    show_default="http://127.0.0.1:8000",
    help="The service's base URL (ALVA_SERVICE_URL still works, deprecated).",
)


def _url(url: str | None) -> str:
    from alva.client import default_url

    return url or default_url(warn=lambda message: typer.echo(f"alva: {message}", err=True))


def render(result: dict) -> str:
    """The result of an assessment as `alva assess` prints it."""
    lines = [
        f"Assessment {result['id']}  ({result['provider']} / {result['model']}, prompts {result['prompt_version']})"
    ]
    one_stage = result["options"].get("mode") == "one-stage"
    for s in result["segments"]:
        latency = f", {s['latency_s']:.2f} s" if s["latency_s"] is not None else ""
        text = s["summary"] if s["status"] == "done" else s.get("error")
        if one_stage and s["status"] == "done":
            text = "(one-stage: composite only, no summary)"
        lines.append(
            f"\nSegment {s['index']} (frames {s['frame_start']}-{s['frame_end']}, {s['status']}{latency}):\n{text}"
        )
    lines.append("")
    if result["status"] == "done":
        call = "one-stage call" if one_stage else "Stage 2"
        lines.append(f"Score: {result['score']}  ({call} {result['stage2']['latency_s']:.2f} s)")
    elif result["status"] == "invalid":
        lines.append(f"Invalid evaluator output: {result['stage2']['response']!r}")
    else:
        lines.append(f"Failed: {result['error']}")
    lines.extend(_option_lines(result))
    return "\n".join(lines)


def _option_lines(result: dict) -> list[str]:
    """The Stage-2 options' fields, where their option was on."""
    lines = []
    if result.get("votes") is not None:
        lines.append(f"Votes: {result['votes']}  (agreement {result['agreement']})")
    if result.get("distribution") is not None:
        lines.append(f"Distribution: {result['distribution']}  (expected score {result['expected_score']})")
    elif result.get("distribution_error"):
        lines.append(f"No distribution: {result['distribution_error']}")
    if result.get("progress") is not None:
        lines.append(f"Progress by prefix: {result['progress']}")
    where = result.get("localisation")
    if where is not None:
        if not where["valid"]:
            lines.append(f"First went wrong: unknown (invalid answer {where['response']!r})")
        else:
            first = "none" if where["segment"] is None else f"segment {where['segment']}"
            lines.append(f"First went wrong: {first}")
    if result.get("influence") is not None:
        lines.append(f"Influence by segment: {result['influence']}")
    return lines


@app.command()
def assess(
    path: Path = typer.Argument(..., exists=True, help="A .npz, a video, or a folder of frames."),
    url: Optional[str] = Url,
    actions: Optional[str] = typer.Option(None, help="JSON array of action names, or @file.json (videos, folders)."),
    instruction: Optional[str] = typer.Option(None, help="The instruction (else from the .npz or instruction.txt)."),
    segment_length: Optional[int] = typer.Option(None, help="Frames per segment (default: the service's, 10)."),
    no_actions: bool = typer.Option(False, "--no-actions", help="Leave the action list out of the prompts."),
    no_timesteps: bool = typer.Option(
        False,
        "--no-timesteps",
        help="Leave every timestep out: no labels on the composites, no frame indices in the prompts.",
    ),
    scene: Optional[str] = typer.Option(
        None, help="The setting the prompts describe: household (the service's default) or gridworld."
    ),
    mode: Optional[str] = typer.Option(
        None, help="two-stage (the paper's, the default) or one-stage (one VLM call sees every composite)."
    ),
    prompt_variant: Optional[str] = typer.Option(
        None, help="The prompt templates: paper (the default) or a paraphrase set (prompts/README.md)."
    ),
    frame_selection: Optional[str] = typer.Option(
        None, help="all (the default) or changed (frames with no change from the one before are left out)."
    ),
    samples: Optional[int] = typer.Option(
        None, help="Ask Stage 2 k times (1-16): votes, majority score (ties to the lower), agreement."
    ),
    distribution: bool = typer.Option(
        False, "--distribution", help="The digits' probabilities from Stage 2's log-probabilities, expected score."
    ),
    prefix_scores: bool = typer.Option(False, "--progress", help="Also score each prefix of the segments (1..k)."),
    explain: bool = typer.Option(False, "--explain", help="Ask which segment first went wrong."),
    influence: bool = typer.Option(False, "--influence", help="Score with each segment left out in turn."),
    timeout: float = typer.Option(600, help="Seconds to wait for the result."),
    api_key: Optional[str] = typer.Option(
        None, envvar="ALVA_API_KEY", help="Bearer token, when the service needs one."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the raw result JSON."),
) -> None:
    """Upload a trajectory, wait with a progress bar, print the summaries and the score.

    PATH is a `.npz` (frames, actions, optional instruction), a video (with --actions and
    --instruction) or a folder of frame images sorted by name, with `actions.json` and
    `instruction.txt` beside them unless given as options.

    Exit code: 0 done, 1 refused (bad input), 3 invalid evaluator output, 4 failed, 5 timed out, 6 unreachable.
    """
    from tqdm import tqdm

    from alva import client as c

    if actions and actions.startswith("@"):
        actions = Path(actions[1:]).read_text()
    options: dict = {}
    if segment_length is not None:
        options["segment_length"] = segment_length
    if no_actions:
        options["use_actions"] = False
    if no_timesteps:
        options["use_timesteps"] = False
    # checked by the service (422 naming the allowed values)
    chosen = {
        "scene": scene,
        "mode": mode,
        "prompt_variant": prompt_variant,
        "frame_selection": frame_selection,
        "samples": samples,
    }
    options.update({name: value for name, value in chosen.items() if value is not None})
    switches = (
        ("distribution", distribution),
        ("progress", prefix_scores),
        ("explain", explain),
        ("influence", influence),
    )
    options |= {name: True for name, on in switches if on}

    def fail(exc: Exception, code: int) -> NoReturn:
        refused = isinstance(exc, (c.Refused, c.AuthError)) and code == EXIT_REFUSED
        typer.echo(f"alva: {'refused with ' if refused else ''}{exc}", err=True)
        raise typer.Exit(code)

    # Few, short retries: a person is waiting at the terminal.
    with c.Client(_url(url), api_key, attempts=3, backoff_s=0.5, backoff_max_s=5) as alva:
        try:
            accepted = alva.submit_path(path, actions, instruction, options)
        except (c.BadInput, c.Refused, c.AuthError) as exc:
            fail(exc, EXIT_REFUSED)
        except c.Unreachable as exc:
            fail(exc, EXIT_UNREACHABLE)
        typer.echo(
            f"accepted {accepted['id']}: {accepted['num_frames']} frames, {accepted['num_segments']} segments", err=True
        )
        with tqdm(
            total=accepted["num_segments"], unit="segment", desc="Stage 1", disable=not sys.stderr.isatty(), leave=False
        ) as bar:

            def progress(record: dict) -> None:
                done = sum(s["status"] in ("done", "failed") for s in record["segments"])
                bar.update(done - bar.n)
                if done == bar.total:
                    bar.set_description("Stage 2")

            try:
                result = alva.wait(accepted["id"], timeout, on_update=progress)
            except c.WaitTimeout:
                fail(c.WaitTimeout(f"assessment {accepted['id']} is not final after {timeout:.0f} s"), EXIT_TIMEOUT)
            except c.ClientError as exc:
                fail(exc, EXIT_UNREACHABLE)
    typer.echo(json.dumps(result, indent=2) if as_json else render(result))
    raise typer.Exit({"done": EXIT_DONE, "invalid": EXIT_INVALID}.get(result["status"], EXIT_FAILED))


@app.command()
def ready(
    url: Optional[str] = Url,
    api_key: Optional[str] = typer.Option(
        None, envvar="ALVA_API_KEY", help="Bearer token, when the service needs one."
    ),
    timeout: float = typer.Option(5.0, help="Seconds to wait for the answer."),
) -> None:
    """Exit 0 when GET /readyz says ready, 1 otherwise (a health check for containers and scripts)."""
    import httpx

    url = _url(url)
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    try:
        response = httpx.get(url.rstrip("/") + "/readyz", headers=headers, timeout=timeout)
    except httpx.HTTPError as exc:
        typer.echo(f"not ready: {url} cannot be reached ({exc})", err=True)
        raise typer.Exit(1) from None
    body = response.json() if response.headers.get("content-type", "").startswith("application/json") else {}
    if response.status_code != 200:
        typer.echo(f"not ready: HTTP {response.status_code}: {body.get('detail', response.text)}", err=True)
        raise typer.Exit(1)
    typer.echo(f"ready: {body.get('workers')} worker(s), VLM {', '.join(body.get('vlm', []))}")


# The optional commands: (name, module, attribute, third-party modules they need, what to install).
# The module is imported here (it imports only typer at the top); what it needs is looked up
# without importing it (torch takes seconds), so `alva --help` stays fast.
OPTIONAL_COMMANDS = [
    (
        "train",
        "trainer.cli",
        "app",
        ("torch", "gymnasium", "minigrid"),
        "the trainer extra is not installed: pip install 'alva[trainer]'",
    ),
    (
        "eval",
        "evaluation.cli",
        "app",
        (),
        "the evaluation package is not installed: install alva from its full source tree (pip install '.[trainer]')",
    ),
    (
        "reproduce",
        "evaluation.cli",
        "reproduce",
        (),
        "the evaluation package is not installed: install alva from its full source tree (pip install '.[trainer]')",
    ),
]


def _missing_module(modules: tuple[str, ...]) -> str | None:
    import importlib.util

    for name in modules:
        try:
            if importlib.util.find_spec(name) is None:
                return name
        except (ImportError, ValueError):  # ValueError: blocked in sys.modules
            return name
    return None


def _mount_unavailable(name: str, message: str) -> None:
    """A stand-in for a command whose package is missing: it says what to install and exits 2."""

    def unavailable() -> None:
        typer.echo(f"alva {name}: {message}", err=True)
        raise typer.Exit(2)

    settings = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}
    app.command(name, help=f"(unavailable: {message})", context_settings=settings)(unavailable)


def _mount_optional_parts() -> None:
    """`alva train` comes from trainer/, `alva eval` and `alva reproduce` from evaluation/ (heavy
    imports stay inside their commands); a missing one is mounted as a stand-in that says what to install."""
    import importlib

    for name, module, attr, needs, install in OPTIONAL_COMMANDS:
        try:
            part = getattr(importlib.import_module(module), attr)
        except ImportError as exc:
            _mount_unavailable(name, f"{install} (no module {exc.name or module!r})")
            continue
        missing = _missing_module(needs)
        if missing:
            _mount_unavailable(name, f"{install} (no module {missing!r})")
        elif isinstance(part, typer.Typer):
            app.add_typer(part, name=name)
        else:
            app.command(name)(part)


_mount_optional_parts()

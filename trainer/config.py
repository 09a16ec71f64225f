"""The trainer's configuration: one flat dataclass, read from a TOML/JSON/YAML file and overrides.

Precedence: defaults < the preset (`--preset paper`) < config file < `--set key=value` overrides
< the explicit command-line options (`--evaluator`, `--workspace`, `--seed`, ...).
docs/trainer.md describes every field and each deviation from the paper.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from .iql import IQLConfig
from .rewards import REWARD_MODES

EVALUATORS = ("oracle", "alva", "clip", "r3m", "roboclip")  # make_evaluator (trainer/evaluators.py) builds each
OBS_KINDS = ("symbolic", "rgb", "cnn")
DEMO_REWARDS = ("evaluator", "max", "oracle")
PRESETS = ("quick", "paper")
UPDATE_SCHEDULES = ("spread", "batched")

# The paper trains 500k steps per floor plan, 800k for Bedroom, its hardest (the lowest oracle and
# ALVA rates of its Table 2). KeyUnlock stands in for it: the lowest oracle rate of our benchmark
# (bench/trainer: 70%, the others 80-95%) and the only workspace whose first sub-task (fetch the
# key) only enables the second.
PAPER_HARDEST_WORKSPACE = "KeyUnlock"
PAPER_ENV_STEPS = 500_000
PAPER_ENV_STEPS_HARDEST = 800_000


def paper_env_steps(workspace: str) -> int:
    """The paper's step budget (Table A1 "training steps") for a workspace."""
    short = workspace.split("/")[-1].removesuffix("-v0")
    return PAPER_ENV_STEPS_HARDEST if short == PAPER_HARDEST_WORKSPACE else PAPER_ENV_STEPS


@dataclass
class TrainConfig(IQLConfig):
    """Every setting of a run, one field each. The IQL hyperparameters come from IQLConfig.

    `--preset quick` is these defaults; `--preset paper` sets `paper_preset()` over them.
    """

    # --- the run -------------------------------------------------------------------------
    preset: str = "quick"  # quick (these defaults: a short budget) | paper (Table A1's budget, see paper_preset)
    evaluator: str = "oracle"  # who gives the terminal reward: oracle | alva | clip | r3m | roboclip
    evaluator_model: str | None = (
        None  # the baseline's weights: hub name or path (None: the default, trainer/baselines)
    )
    workspace: str = "PickupPutNext"  # a workspace name, or any registered gymnasium id
    env_kwargs: dict = field(default_factory=dict)  # constructor arguments of the env
    seed: int = 0  # seeds torch, numpy and the envs
    runs_dir: str = "runs"  # parent of the run folder
    run_name: str | None = None  # the run folder's name; default {evaluator}-{workspace}-s{seed}
    total_env_steps: int = 200_000  # stop after this many training env steps (paper: 500k, 800k hardest)
    time_budget_s: float | None = None  # stop (and evaluate) once this much wall clock is spent
    num_envs: int = 8  # envs stepped in lock-step, one batched policy call per step
    # env i starts after i/num_envs of the step limit, so that episodes end one at a time (a steady
    # flow to a service of bounded concurrency); None: on for the alva evaluator, off for the others
    stagger_starts: bool | None = None
    torch_threads: int = 1  # torch.set_num_threads
    progress: bool = True  # a tqdm bar on stderr

    # --- the update schedule -------------------------------------------------------------
    update_period: int = 8  # gradient steps of Q/V and of π per training iteration (Table A1)
    iteration_env_steps: int = 64  # environment steps collected per training iteration (ours)
    # spread: the iteration's gradient steps evenly through it (one per iteration_env_steps / update_period
    # env steps) | batched: all at the iteration's end; the same count per env step either way
    update_schedule: str = "spread"
    train_while_waiting: bool = False  # also take gradient steps while collection waits for rewards
    # (not the paper's protocol: a slow evaluator would then get more updates per env step)

    # --- observations ----------------------------------------------------------------------
    # symbolic: the env's grid | rgb: frozen ResNet-18 features (paper) | cnn: small CNN on a downsampled frame
    obs: str = "symbolic"
    encoder_weights: str | None = None  # obs=rgb: a torchvision-format ResNet-18 state dict (.pth), required
    rgb_size: int = 56  # obs=cnn: side of the downsampled frame
    hash_buckets: int = 256  # extra token ids for mission words outside BabyAI's vocabulary

    # --- replay buffer and demonstrations ------------------------------------------------
    buffer_capacity: int = 200_000  # transitions kept (obs=rgb: 50 KB each)
    learning_starts: int = 1_000  # transitions in the buffer before the first update
    demos_per_task: int = 10  # bot demonstrations per task put in the buffer before training
    demo_noise: float = 0.1  # probability of a random action in a bot demo (the bot recovers)
    # evaluator: labelled by this run's evaluator (paper) | max: score_max | oracle: ground truth (oracle runs only)
    demo_reward: str = "evaluator"
    keep_demos: bool = True  # eviction never drops demonstrations
    sample_temperature: float = 1.0  # exploration: sample from softmax(logits / T)

    # --- evaluation points ---------------------------------------------------------------
    eval_every_steps: int = 10_000  # env steps between evaluation points (also one at 0 and one at the end)
    eval_episodes_per_task: int = 1  # greedy episodes per fixed task at each point
    eval_greedy: bool = True  # argmax actions when evaluating
    checkpoint_every_steps: int = 50_000  # env steps between checkpoints (also one at the end)
    snapshots: bool = (
        False  # keep the policy of every evaluation point in snapshots/ (for `alva eval collect --from-checkpoints`)
    )
    final_drain_s: float = 60.0  # at the end, wait this long for pending rewards

    # --- the evaluators --------------------------------------------------------------------
    score_max: float = 3.0  # the top of the score scale (oracle reward for success)
    service_url: str = "http://127.0.0.1:8000"  # alva: the API base URL
    api_key: str | None = None  # alva: bearer token; default $ALVA_API_KEY; never written to disk
    max_in_flight: int = 8  # most episodes pending at the evaluator at once
    # alva: most Stage-1 segments handed to the service and not known finished (None: no bound);
    # W (worker slots) streamed, 2W with uploads, keeps them busy with no queue (docs/trainer.md)
    max_segments_in_flight: int | None = None
    poll_wait_s: float = 2.0  # alva: ?wait= of the long poll when nothing finished
    request_timeout_s: float = 60.0  # alva: HTTP timeout (plus the wait)
    backoff_s: float = 1.0  # alva: first retry wait
    backoff_max_s: float = 30.0  # alva: longest retry wait
    segment_length: int | None = None  # alva: frames per Stage-1 segment; None: the service's default
    use_actions: bool = True  # alva: the action log goes to the VLM
    use_timesteps: bool = True  # alva: timestep labels go to the VLM
    cache: bool = True  # alva: the service's answer cache; false makes the VLM answer every episode afresh
    stream: bool = False  # alva: stream each episode while it runs (reward about one VLM call after the end)
    # terminal: the score on the last step (paper) | expected: expected_score there | progress: the
    # increase of the per-prefix score at each segment's last step (beyond the paper); trainer/rewards.py
    reward: str = "terminal"
    samples: int | None = None  # alva: Stage 2 asked k times (1-16), the score the majority vote; None: once

    def iql(self) -> IQLConfig:
        return IQLConfig(**{f.name: getattr(self, f.name) for f in fields(IQLConfig)})

    @property
    def name(self) -> str:
        if self.run_name:
            return self.run_name
        ws = self.workspace.split("/")[-1].removesuffix("-v0")
        return f"{self.evaluator}-{ws}-s{self.seed}"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["api_key"] = None  # never written to disk
        return d


def paper_preset(workspace: str) -> dict:
    """`--preset paper`: Table A1 of the paper, field by field (docs/trainer.md lists what differs).

    The IQL values are also the defaults; they are set here again so that a paper run is the
    paper's whatever the defaults become.
    """
    return {
        "total_env_steps": paper_env_steps(workspace),  # "training steps: 800k for Bedroom, 500k otherwise"
        "batch_size": 128,
        "lr": 1e-4,
        "dropout": 0.1,
        "weight_decay": 0.1,
        "gamma": 0.97,
        "polyak": 0.005,
        "update_period": 8,
        "adv_clip_min": 0.0,
        "adv_clip_max": 100.0,
        "beta": 5.0,
        "expectile": 0.5,
        "context_len": 8,
        "train_while_waiting": False,
        "demo_reward": "evaluator",
    }


def _coerce(raw: str, typ: Any) -> Any:
    """A `--set` value: JSON when it parses (numbers, true/false, null, lists), else the string."""
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if typ in (float, "float") and isinstance(value, int):
        value = float(value)
    return value


def read_file(path: str | os.PathLike) -> dict:
    p = Path(path)
    text = p.read_text()
    if p.suffix == ".toml":
        data = tomllib.loads(text)
    elif p.suffix == ".json":
        data = json.loads(text)
    elif p.suffix in (".yaml", ".yml"):
        import yaml  # optional

        data = yaml.safe_load(text) or {}
    else:
        raise ValueError(f"{p}: a config file is .toml, .json or .yaml")
    # allow [trainer] or [train] tables in a shared file
    for key in ("trainer", "train"):
        if isinstance(data.get(key), dict):
            data = data[key]
    return data


def build_config(file: str | None = None, overrides: list[str] | None = None, **explicit) -> TrainConfig:
    """Defaults < the preset < a config file < `--set` overrides < the explicit options."""
    known = {f.name: f for f in fields(TrainConfig)}
    values: dict[str, Any] = {}
    if file:
        for k, v in read_file(file).items():
            if k not in known:
                raise ValueError(f"{file}: unknown config field {k!r}")
            values[k] = v
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not key=value")
        k, raw = item.split("=", 1)
        k = k.strip().replace("-", "_")
        if k not in known:
            raise ValueError(f"unknown config field {k!r} in override {item!r}")
        values[k] = _coerce(raw.strip(), known[k].type)
    values.update({k: v for k, v in explicit.items() if v is not None})
    preset = values.get("preset", "quick")
    if preset not in PRESETS:
        raise ValueError(f"preset must be quick or paper, not {preset!r}")
    if preset == "paper":
        values = {**paper_preset(values.get("workspace", TrainConfig.workspace)), **values}
    cfg = TrainConfig(**values)
    if cfg.api_key is None:
        cfg.api_key = os.environ.get("ALVA_API_KEY") or None
    validate(cfg)
    return cfg


def validate(cfg: TrainConfig) -> None:
    """Refuse settings that cannot run or would break the protocol; each message names the fix."""
    if cfg.evaluator not in EVALUATORS:
        raise ValueError(f"evaluator must be one of {', '.join(EVALUATORS)}, not {cfg.evaluator!r}")
    if cfg.demo_reward not in DEMO_REWARDS:
        raise ValueError(f"demo_reward must be one of {', '.join(DEMO_REWARDS)}, not {cfg.demo_reward!r}")
    if cfg.demo_reward == "oracle" and cfg.evaluator != "oracle":
        raise ValueError(
            f"demo_reward=oracle would give the {cfg.evaluator} run ground-truth labels: "
            "use demo_reward=evaluator (the paper's protocol) or max"
        )
    if cfg.obs not in OBS_KINDS:
        raise ValueError(f"obs must be one of {', '.join(OBS_KINDS)}, not {cfg.obs!r}")
    if cfg.obs == "rgb" and not cfg.encoder_weights:
        raise ValueError(
            "--obs rgb needs --encoder-weights PATH: a ResNet-18 state dict in torchvision's format "
            "(e.g. ImageNet's resnet18-f37072fd.pth). A random frozen encoder is not the paper's "
            "(a frozen ImageNet ResNet-18), so the run refuses to start without one"
        )
    if cfg.reward not in REWARD_MODES:
        raise ValueError(f"reward must be one of {', '.join(REWARD_MODES)}, not {cfg.reward!r}")
    if cfg.reward != "terminal" and cfg.evaluator != "alva":
        raise ValueError(
            f"--reward {cfg.reward} reads the ALVA service's result: use it with --evaluator alva, "
            f"or --reward terminal with {cfg.evaluator}"
        )
    if cfg.samples is not None:
        if isinstance(cfg.samples, bool) or not isinstance(cfg.samples, int) or not 1 <= cfg.samples <= 16:
            raise ValueError(f"samples must be an integer from 1 to 16, not {cfg.samples!r}")
        if cfg.evaluator != "alva":
            raise ValueError("--samples asks the ALVA service for k Stage-2 votes: use it with --evaluator alva")
    if isinstance(cfg.demos_per_task, bool) or not isinstance(cfg.demos_per_task, int) or cfg.demos_per_task < 0:
        raise ValueError(
            f"demos_per_task must be an integer >= 0 (0: learn without demonstrations), not {cfg.demos_per_task!r}"
        )
    if cfg.update_schedule not in UPDATE_SCHEDULES:
        raise ValueError(f"update_schedule must be one of {', '.join(UPDATE_SCHEDULES)}, not {cfg.update_schedule!r}")
    if cfg.update_period < 0 or cfg.iteration_env_steps < 1:
        raise ValueError("update_period must be >= 0 and iteration_env_steps >= 1")


def config_from_dict(d: dict) -> TrainConfig:
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in d.items() if k in known})

"""The trainer's configuration: one flat dataclass, read from a TOML/JSON/YAML file and overrides.

Precedence: defaults < config file < `--set key=value` overrides < the explicit command-line
options (`--evaluator`, `--workspace`, `--seed`, ...). docs/trainer.md describes every field.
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


@dataclass
class TrainConfig:
    # --- the run -------------------------------------------------------------------------
    evaluator: str = "oracle"  # oracle | alva
    workspace: str = "PickupPutNext"  # a workspace name, or any registered gymnasium id
    env_kwargs: dict = field(default_factory=dict)
    seed: int = 0
    runs_dir: str = "runs"
    run_name: str | None = None  # default: {evaluator}-{workspace}-s{seed}
    total_env_steps: int = 200_000
    time_budget_s: float | None = None  # stop (and evaluate) once this much wall clock is spent
    num_envs: int = 8
    torch_threads: int = 1
    progress: bool = True

    # --- IQL (the paper's table) ---------------------------------------------------------
    batch_size: int = 128
    lr: float = 1e-4
    weight_decay: float = 0.1
    dropout: float = 0.1
    gamma: float = 0.97
    polyak: float = 0.005
    update_period: int = 8  # gradient steps of Q/V and of π per training iteration
    iteration_env_steps: int = 64  # environment steps collected per training iteration
    adv_clip_min: float = 0.0
    adv_clip_max: float = 100.0
    beta: float = 5.0
    expectile: float = 0.5
    context_len: int = 8
    step_dim: int = 64
    hidden: int = 256
    grad_clip: float = 10.0

    # --- observations ----------------------------------------------------------------------
    encoder: str = "auto"  # auto | grid | rgb
    rgb_size: int = 56
    mission_max_len: int = 24
    hash_buckets: int = 256

    # --- replay buffer and demonstrations ------------------------------------------------
    buffer_capacity: int = 200_000
    learning_starts: int = 1_000  # transitions in the buffer before the first update
    demos_per_task: int = 10
    demo_noise: float = 0.1  # probability of a random action in a bot demo (the bot recovers)
    demo_reward: str = "oracle"  # oracle | max | evaluator
    keep_demos: bool = True
    sample_temperature: float = 1.0  # exploration: sample from softmax(logits / T)

    # --- evaluation points ---------------------------------------------------------------
    eval_every_steps: int = 10_000
    eval_episodes_per_task: int = 1
    eval_greedy: bool = True
    checkpoint_every_steps: int = 50_000
    snapshots: bool = False  # keep the policy of every evaluation point in snapshots/ (for `alva eval collect --from-checkpoints`)
    final_drain_s: float = 60.0  # at the end, wait this long for pending rewards

    # --- the evaluators --------------------------------------------------------------------
    score_max: float = 3.0
    service_url: str = "http://127.0.0.1:8000"
    api_key: str | None = None  # default: $ALVA_API_KEY
    max_in_flight: int = 8
    poll_wait_s: float = 2.0
    request_timeout_s: float = 60.0
    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    segment_length: int | None = None  # None: the service's default
    use_actions: bool = True
    use_timesteps: bool = True
    cache: bool = True  # the service's answer cache: false makes the VLM answer every episode afresh
    stream: bool = False  # stream each episode to the service while it runs (reward about one VLM call after the end)

    def iql(self) -> IQLConfig:
        names = {f.name for f in fields(IQLConfig)}
        return IQLConfig(**{k: v for k, v in asdict(self).items() if k in names})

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
    cfg = TrainConfig(**values)
    if cfg.api_key is None:
        cfg.api_key = os.environ.get("ALVA_API_KEY") or None
    if cfg.evaluator not in ("oracle", "alva"):
        raise ValueError(f"evaluator must be oracle or alva, not {cfg.evaluator!r}")
    if cfg.demo_reward not in ("oracle", "max", "evaluator"):
        raise ValueError(f"demo_reward must be oracle, max or evaluator, not {cfg.demo_reward!r}")
    return cfg


def config_from_dict(d: dict) -> TrainConfig:
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in d.items() if k in known})

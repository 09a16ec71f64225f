"""A short run of the whole loop with the oracle, through the CLI: metrics, checkpoint, resume, report."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
from typer.testing import CliRunner

from trainer.cli import app

SMALL = [
    "--set",
    "num_envs=4",
    "--set",
    "demos_per_task=1",
    "--set",
    "learning_starts=50",
    "--set",
    "eval_every_steps=200",
    "--set",
    "iteration_env_steps=32",
    "--set",
    "update_period=2",
    "--set",
    "batch_size=32",
    "--set",
    "checkpoint_every_steps=200",
    "--no-progress",
]


def rows(run):
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_oracle_smoke_run_resume_and_report(tmp_path):
    runner = CliRunner()
    run = tmp_path / "runs" / "smoke"
    res = runner.invoke(
        app,
        [
            "--evaluator",
            "oracle",
            "--workspace",
            "KeyUnlock",
            "--seed",
            "1",
            "--steps",
            "400",
            "--run-dir",
            str(run),
            *SMALL,
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["env_steps"] >= 400 and out["updates"] > 0 and out["stored"] > 10
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["evaluator"] == "oracle" and cfg["workspace"] == "KeyUnlock" and cfg["seed"] == 1
    assert cfg["batch_size"] == 32 and cfg["gamma"] == 0.97
    first = rows(run)
    assert [int(r["env_steps"]) for r in first][:3] == [0, 200, 400]
    assert {"success_rate", "buffer_transitions", "pending", "invalid", "failed", "reward_wait_s"} <= set(first[0])
    assert (run / "checkpoint.pt").exists()

    # a second run into the same folder needs --resume; with it, the counters continue
    res = runner.invoke(app, ["--steps", "600", "--run-dir", str(run), *SMALL])
    assert res.exit_code == 1 and "--resume" in res.output
    res = runner.invoke(app, ["--steps", "600", "--run-dir", str(run), "--resume", *SMALL])
    assert res.exit_code == 0, res.output
    again = rows(run)
    assert len(again) > len(first) and int(again[-1]["env_steps"]) >= 600
    assert int(again[-1]["updates"]) > int(first[-1]["updates"])

    report = tmp_path / "report"
    res = runner.invoke(app, ["report", str(tmp_path / "runs"), "--out", str(report)])
    assert res.exit_code == 0, res.output
    assert (report / "curves.png").stat().st_size > 1000
    table = (report / "table.md").read_text()
    assert "KeyUnlock" in table and "| oracle |" in table


def test_config_file_and_overrides(tmp_path):
    from trainer.config import build_config

    f = tmp_path / "c.toml"
    f.write_text('workspace = "GoToPickup"\nlr = 0.0003\nnum_envs = 2\n')
    cfg = build_config(str(f), ["num_envs=3", "time_budget_s=5"], seed=4)
    assert (cfg.workspace, cfg.lr, cfg.num_envs, cfg.time_budget_s, cfg.seed) == ("GoToPickup", 3e-4, 3, 5, 4)
    res = CliRunner().invoke(app, ["--set", "no_such_field=1"])
    assert res.exit_code == 2 and "no_such_field" in res.output


class RGBOnly(gym.Wrapper):
    """Any env with RGB frames, a mission and action names: here a workspace without its grid."""

    def __init__(self, **kw):
        from trainer.envs import BabyAIWorkspaceEnv

        super().__init__(BabyAIWorkspaceEnv("GoToPickup", **kw))
        self.observation_space = gym.spaces.Dict(
            {k: v for k, v in self.env.observation_space.items() if k in ("rgb", "mission")}
        )

    @staticmethod
    def _strip(obs):
        return {"rgb": obs["rgb"], "mission": obs["mission"]}

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return self._strip(obs), info

    def step(self, a):
        obs, r, term, trunc, info = self.env.step(a)
        return self._strip(obs), r, term, trunc, info


def test_generic_rgb_env_trains_with_the_cnn_encoder(tmp_path):
    from trainer.config import build_config
    from trainer.loop import Trainer

    if "test/RGBOnly-v0" not in gym.registry:
        gym.register("test/RGBOnly-v0", entry_point=RGBOnly)
    cfg = build_config(
        None,
        [
            "obs=cnn",
            "num_envs=2",
            "demos_per_task=0",
            "learning_starts=20",
            "eval_every_steps=100",
            "iteration_env_steps=16",
            "update_period=1",
            "batch_size=8",
            "progress=false",
            'env_kwargs={"max_steps": 10}',
            "eval_episodes_per_task=1",
        ],
        workspace="test/RGBOnly-v0",
        total_env_steps=60,
    )
    trainer = Trainer(cfg, run_dir=tmp_path / "rgb")
    try:
        assert trainer.spec.encoder == "cnn" and trainer.spec.shape == (56, 56, 3)
        out = trainer.run()
    finally:
        trainer.close()
    assert out["updates"] > 0 and trainer.buffer.num_transitions >= 60
    assert np.isfinite(trainer.last_losses["loss_q"])

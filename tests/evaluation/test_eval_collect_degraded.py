"""Collection's degraded data (--action-failure, --occlusion) and the localisation labels, on small
real BabyAI episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from evaluation.cli import app
from evaluation.collect import FIRST_SUBTASK, bot_with_noise, first_deviation, occlude, rollout
from evaluation.dataset import load_dataset, read_trajectory

runner = CliRunner()


@pytest.fixture(scope="module")
def env():
    from trainer.envs import BabyAIWorkspaceEnv

    return BabyAIWorkspaceEnv("GoToPickup", tile_size=8)


def test_action_failure_repeats_the_frame_and_logs_the_intended_action(env):
    run = rollout(env, 0, bot_with_noise(0.0), np.random.default_rng(1), 0.3, np.random.default_rng(7))
    failed = run["failed_steps"]
    assert failed, "p = 0.3 over a whole episode: some step fails"
    frames = run["frames"]
    assert len(frames) == len(run["actions"]) + 1
    for t in failed:
        assert np.array_equal(frames[t + 1], frames[t])  # the env was not stepped
    assert len(run["actions"]) <= env.max_steps
    # the bot keeps following its plan through failures: it still succeeds, with more steps
    clean = rollout(env, 0, bot_with_noise(0.0), np.random.default_rng(1))
    assert clean["failed_steps"] == [] and clean["info"]["success"]
    assert len(run["actions"]) == len(clean["actions"]) + len(failed)
    assert [a for t, a in enumerate(run["actions"]) if t not in failed] == clean["actions"]
    # seeded: the same generators give the same episode
    again = rollout(env, 0, bot_with_noise(0.0), np.random.default_rng(1), 0.3, np.random.default_rng(7))
    assert again["failed_steps"] == failed and np.array_equal(again["frames"], frames)


def test_occlusion_greys_one_quarter_of_some_frames():
    frames = np.full((40, 16, 16, 3), 7, np.uint8)
    out, covered = occlude(frames, 0.5, np.random.default_rng(0))
    assert 8 < len(covered) < 32  # about half of 40
    assert np.array_equal(frames, np.full_like(frames, 7))  # the input is not changed
    for i, q in covered:
        r0, c0 = (q // 2) * 8, (q % 2) * 8
        assert (out[i, r0 : r0 + 8, c0 : c0 + 8] == 128).all()
        rest = out[i].copy()
        rest[r0 : r0 + 8, c0 : c0 + 8] = 7
        assert (rest == 7).all()  # only that quarter
    untouched = set(range(40)) - {i for i, _ in covered}
    assert all((out[i] == 7).all() for i in untouched)
    assert occlude(frames, 0.0, np.random.default_rng(0))[1] == []


def test_first_deviation_finds_the_step_that_leaves_the_plan(env):
    from trainer.envs import ACTION_NAMES

    clean = rollout(env, 0, bot_with_noise(0.0), np.random.default_rng(1))
    assert first_deviation("GoToPickup", 0, clean["actions"]) == (None, "never left the expert's plan")
    k = 3
    changed = list(clean["actions"])
    changed[k] = next(a for a in ACTION_NAMES if a != changed[k])
    step, note = first_deviation("GoToPickup", 0, changed)
    assert step == k and note.startswith(f"step {k}: {changed[k]}")
    # a failed step is no deviation: the bot replans from the unchanged state
    failing = rollout(env, 0, bot_with_noise(0.0), np.random.default_rng(1), 0.3, np.random.default_rng(7))
    assert first_deviation("GoToPickup", 0, failing["actions"], failing["failed_steps"])[0] is None
    # the bot until the first sub-task, then random: it leaves the plan after the first sub-task
    partial = rollout(env, 0, FIRST_SUBTASK, np.random.default_rng(3))
    step, _ = first_deviation("GoToPickup", 0, partial["actions"])
    assert step is not None and step > 0


def test_collect_labels_failures_and_records_the_degradation(tmp_path):
    out = tmp_path / "ds"
    result = runner.invoke(
        app,
        [
            "collect", str(out), "--workspaces", "GoToPickup", "--tasks", "1", "--per-outcome", "1",
            "--tile-size", "8", "--action-failure", "0.2", "--occlusion", "0.25", "--no-progress",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "localisation labels:" in result.output
    ds = load_dataset(out)
    params = json.loads((out / "dataset.json").read_text())["params"]
    assert params["action_failure"] == 0.2 and params["occlusion"] == 0.25
    for e in ds:
        t = read_trajectory(ds.path(e))
        covered = {i for i, _ in e["occluded_frames"]}
        for s in e["failed_steps"]:  # the frame repeats, unless occlusion covered one of the two
            assert np.array_equal(t["frames"][s + 1], t["frames"][s]) or {s, s + 1} & covered
        for i, q in e["occluded_frames"]:
            r0, c0 = (q // 2) * 28, (q % 2) * 28
            assert (t["frames"][i, r0 : r0 + 28, c0 : c0 + 28] == 128).all()
        if e["success"]:
            assert "deviation_step" not in e
        else:
            assert "deviation_step" in e and e["deviation_note"]
    failure = next(e for e in ds if e["subtasks_done"] == 0)
    assert failure["deviation_step"] is not None  # a random controller leaves the plan early


def test_collect_flags_refuse_bad_values(tmp_path):
    result = runner.invoke(app, ["collect", str(tmp_path / "x"), "--action-failure", "1.5"])
    assert result.exit_code == 2 and "action-failure" in result.output
    result = runner.invoke(
        app, ["collect", str(tmp_path / "y"), "--occlusion", "0.2", "--from-checkpoints", str(tmp_path)]
    )
    assert result.exit_code == 1 and "--from-checkpoints" in result.output

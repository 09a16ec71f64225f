"""`alva eval collect` and `alva eval check`: the on-disk format and its ground-truth labels."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from evaluation.cli import app
from evaluation.dataset import load_dataset, read_trajectory

runner = CliRunner()


def test_collect_writes_labelled_trajectories_with_a_mix_of_outcomes(tmp_path):
    from trainer.envs import ACTION_NAMES, BabyAIWorkspaceEnv

    out = tmp_path / "ds"
    result = runner.invoke(
        app,
        [
            "collect",
            str(out),
            "--workspaces",
            "GoToPickup,KeyUnlock",
            "--tasks",
            "1",
            "--per-outcome",
            "1",
            "--seed",
            "3",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    ds = load_dataset(out)
    assert len(ds) == 6
    outcomes = {(e["workspace"], e["subtasks_done"]) for e in ds}
    assert outcomes == {(w, k) for w in ("GoToPickup", "KeyUnlock") for k in (0, 1, 2)}
    info = json.loads((out / "dataset.json").read_text())
    assert info["format"] == "alva-eval-dataset/1" and info["params"]["seed"] == 3

    for e in ds:
        t = read_trajectory(ds.path(e))
        assert t["frames"].dtype == np.uint8 and t["frames"].shape[1:] == (224, 224, 3)
        assert len(t["frames"]) == len(t["actions"]) + 1 == e["num_actions"] + 1
        assert t["instruction"] == e["instruction"] and e["success"] == (e["subtasks_done"] == 2)
        # The label is the environment's own verdict: replaying the actions reproduces it.
        env = BabyAIWorkspaceEnv(e["workspace"], render_rgb=False)
        _, info = env.reset(options={"task": e["task"]})
        for a in t["actions"]:
            _, _, terminated, truncated, info = env.step(ACTION_NAMES.index(a))
        assert (info["subtasks_done"], info["success"]) == (e["subtasks_done"], e["success"])
        assert terminated or truncated

    # Reproducible: the same seed gives the same trajectories (here, one workspace of the two).
    again = tmp_path / "again"
    assert (
        runner.invoke(
            app,
            [
                "collect",
                str(again),
                "--workspaces",
                "KeyUnlock",
                "--tasks",
                "1",
                "--per-outcome",
                "1",
                "--seed",
                "3",
                "--no-progress",
            ],
        ).exit_code
        == 0
    )
    first = [e for e in ds if e["workspace"] == "KeyUnlock"]
    assert load_dataset(again).entries == first
    assert runner.invoke(app, ["check", str(out)]).exit_code == 0
    # A second collect into the same folder is refused without --force.
    assert runner.invoke(app, ["collect", str(out), "--no-progress"]).exit_code == 1


def test_check_names_the_line_at_fault(tmp_path):
    from eval_helpers import make_dataset

    root = make_dataset(tmp_path / "ds", [{"id": "a", "workspace": "W", "subtasks_done": 2}])
    assert runner.invoke(app, ["check", str(root)]).exit_code == 0
    index = root / "index.jsonl"
    good = json.loads(index.read_text())
    for broken, needle in [
        ({**good, "success": False}, "success must be true exactly when"),
        ({k: v for k, v in good.items() if k != "workspace"}, "missing field(s) workspace"),
        ({**good, "file": "trajectories/nope.npz"}, "does not exist"),
    ]:
        index.write_text(json.dumps(good) + "\n" + json.dumps({**broken, "id": "b"}) + "\n")
        result = runner.invoke(app, ["check", str(root)])
        assert result.exit_code == 1 and "index.jsonl:2" in result.output and needle in result.output, result.output


def test_one_run_folder_serves_one_process_at_a_time(tmp_path):
    from eval_helpers import make_dataset

    from alva.client import Client as ServiceClient
    from evaluation.runner import RunConfig, RunStore, run_assessments

    root = make_dataset(tmp_path / "ds", [{"id": "a", "workspace": "W", "subtasks_done": 0}])
    store = RunStore(tmp_path / "run")
    client = ServiceClient("http://127.0.0.1:9", attempts=1)
    with store.locked():
        try:
            run_assessments(load_dataset(root), tmp_path / "run", client, RunConfig(), progress=False)
        except ValueError as exc:
            assert "in use by another `alva eval` process" in str(exc)
        else:
            raise AssertionError("a second process was let in")
    client.close()

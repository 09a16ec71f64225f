"""`alva reproduce`: the whole protocol on a tiny plan (its own stack on the mock VLM, real `alva train`
subprocesses, collection from the policies' snapshots, the sweep, the report), then a rerun that
does nothing again; and the pieces that need no stack."""

from __future__ import annotations

import csv
import json
import os

import pytest

from evaluation import reproduce
from evaluation.reproduce import (
    Plan,
    ReproduceError,
    Reproduction,
    RunFolder,
    train_command,
)

TINY_TRAIN = [
    "--steps",
    "256",
    "--set",
    "eval_every_steps=128",
    "--set",
    "demos_per_task=1",
    "--set",
    "learning_starts=64",
    "--set",
    "num_envs=2",
    "--set",
    "batch_size=16",
    "--set",
    "final_drain_s=20",
    "--set",
    "torch_threads=1",
]


def lines(path) -> int:
    return sum(1 for line in path.read_text().splitlines() if line.strip())


def test_a_tiny_reproduction_runs_end_to_end_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setattr(reproduce, "SMOKE_TRAIN", TINY_TRAIN)
    plan = Plan(
        smoke=True,
        preset="quick",
        workspaces=["GoToPickup"],
        seeds=[0],
        evaluators=["oracle", "alva", "clip"],
        per_workspace=4,
        tasks=1,
        segment_lengths=[10],
        opponents=None,
    )
    stack_env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")} | {"ALVA_VLM_PROVIDER": "mock"}
    out = tmp_path / "repro"
    said: list[str] = []
    report = Reproduction(
        plan, out, concurrency=4, train_jobs=2, command="alva reproduce --smoke (test)", log=said.append
    ).run(stack_env)

    folder = RunFolder(out)
    for step in ("train-oracle-GoToPickup-s0", "train-alva-GoToPickup-s0", "collect", "sweep"):
        assert folder.done(step), step
    # The data set comes from the oracle run's policies at several stages (0, 128, 256 env steps).
    index = [json.loads(x) for x in (out / "data" / "index.jsonl").read_text().splitlines()]
    assert len(index) == 4 and len({e["stage_env_steps"] for e in index}) == 3
    # Every configuration assessed every trajectory; the base run compared every pair of its one instruction.
    for name in ("F10-both", "F10-video", "F10-timesteps", "F10-actions"):
        assert lines(out / "sweep" / name / "results.jsonl") == 4
    assert lines(out / "sweep" / "F10-both" / "pairs.jsonl") == 6
    # The alva run got its rewards from the service.
    with (out / "train" / "alva-GoToPickup-s0" / "metrics.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    assert int(last["episodes"]) > 0 and int(last["stored"]) > 0 and last["failed"] == last["rejected"] == "0"

    text = report.read_text()
    sections = [s for s in text.split("\n## ")[1:]]
    assert len(sections) >= 8
    for s in sections:  # every section says it is a smoke run
        assert reproduce.SMOKE_LINE in s, s.splitlines()[0]
    for title in ("Table 2:", "Table 3:", "Table 4:", "Table A2:"):
        assert f"## {title}" in text
    assert "| oracle | 79.0 ± 2.0 | 87.0 ± 6.0 | 70.0 ± 2.0 | 65.0 ± 3.0 | 75.3 ± 3.3 |" in text  # the paper's, quoted
    assert "| `mock / mock` (this run, `F10-both`) | 4 |" in text
    assert "skipped clip" in text or "tiny random models" in text  # clip: skipped without trainer.baselines, else tiny
    for png in ("figures/training_curves.png", "figures/training_runs.png", "eval/figures/ablations.png"):
        assert (out / "report" / png).read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert set(summary["table4"]) == {"preference", "evaluative"} and "oracle" in summary["table2"]

    # A rerun resumes: nothing is trained, collected or assessed again.
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.done")}
    again: list[str] = []
    Reproduction(plan, out, concurrency=4, log=again.append).run(stack_env)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.done")} == before
    assert lines(out / "sweep" / "F10-both" / "results.jsonl") == 4
    assert not any("training:" in s for s in again) and not any("service stack up" in s for s in again)


def test_a_run_folder_takes_one_plan_and_one_process(tmp_path):
    folder = RunFolder(tmp_path / "r")
    folder.check_plan(Plan(seeds=[0]))
    folder.check_plan(Plan(seeds=[0]))  # the same options: fine
    with pytest.raises(ReproduceError, match="seeds"):
        folder.check_plan(Plan(seeds=[0, 1]))
    with folder.locked():
        with pytest.raises(ReproduceError, match="in use"):
            with RunFolder(tmp_path / "r").locked():
                pass


def test_train_command_asks_for_what_this_trainer_offers(tmp_path):
    plan = Plan(preset="paper")
    cmd, notes = train_command(plan, "alva", "KeyUnlock", 2, tmp_path / "run", "http://127.0.0.1:1", {"--preset"}, {})
    assert cmd[cmd.index("--preset") + 1] == "paper" and "--steps" not in cmd and not notes
    assert cmd[cmd.index("--service-url") + 1] == "http://127.0.0.1:1" and "snapshots=true" in cmd
    cmd, notes = train_command(plan, "clip", "KeyUnlock", 2, tmp_path / "run", None, set(), {"clip": "/m/clip"})
    assert cmd[cmd.index("--steps") + 1] == "500000" and notes  # no --preset here: the paper's budget asked by steps
    assert cmd[cmd.index("--evaluator-model") + 1] == "/m/clip" and "--service-url" not in cmd and "--resume" not in cmd
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"x")
    cmd, _ = train_command(plan, "oracle", "KeyUnlock", 2, tmp_path / "run", None, {"--preset"}, {})
    assert "--resume" in cmd

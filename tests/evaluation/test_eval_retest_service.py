"""`alva eval run --repeats` against a real API + workers and the fake VLM: R fresh assessments
per trajectory (the cache bypassed), resumable, and the test–retest figures of the report."""

from __future__ import annotations

import itertools
import threading

from eval_helpers import make_dataset, tags
from typer.testing import CliRunner

from alva.client import Client as ServiceClient
from alva.testing.fakevlm import prompt_text
from evaluation.cli import app
from evaluation.dataset import load_dataset
from evaluation.metrics import retest_metrics
from evaluation.runner import RunConfig, RunStore, run_assessments

runner = CliRunner()


def test_repeats_make_fresh_assessments_and_resume(eval_stack, fake_vlm, tmp_path):
    ids = ["s0", "s1", "s2"]
    root = make_dataset(tmp_path / "ds", [{"id": t, "workspace": "A", "subtasks_done": 2} for t in ids])
    # Stage 2: s0 always 3; s1 alternates 3, 2, 3, ...; s2 always invalid.
    turns = {"s1": itertools.cycle(["3", "2"])}
    lock = threading.Lock()

    def stage2(body):
        found = tags(prompt_text(body))
        tid = found[0] if found else None
        with lock:
            return {"s0": "3", "s2": "three"}.get(tid) or (next(turns["s1"]) if tid == "s1" else "0")

    fake_vlm.stage1_reply = lambda body: f"[Tag_{(tags(prompt_text(body)) or ['x'])[0]}] moved"
    fake_vlm.stage2_reply = stage2
    client = ServiceClient(eval_stack.url)
    out = tmp_path / "run"
    summary = run_assessments(load_dataset(root), out, client, RunConfig(10), progress=False, poll_s=1, repeats=2)
    assert summary.total == 6 and summary.submitted == 6
    store = RunStore(out)
    assert store.info()["repeats"] == 2
    reps = store.repeat_results()
    assert sorted(reps) == ids and all(len(v) == 2 for v in reps.values())
    assert len({r["assessment_id"] for v in reps.values() for r in v}) == 6  # six distinct assessments
    for v in reps.values():
        assert all(r["result"]["options"].get("cache") is False for r in v)  # the cache bypassed
    # every repeat asked the VLM afresh: 2 Stage-1 and 2 Stage-2 calls per trajectory (one segment each)
    assert len(fake_vlm.stage_calls(1)) == 6 and len(fake_vlm.stage_calls(2)) == 6
    assert sorted(r["score"] for r in reps["s1"]) == [2, 3]
    m = retest_metrics(reps)
    # s1 flips; s2 is invalid twice (stable, and left out of the valid-only rate: no valid score)
    assert m["flip_rate"] == 1 / 3 and m["flip_rate_valid"] == 1 / 2
    assert m["category_counts"] == {"0": 0, "1": 0, "2": 1, "3": 3, "invalid": 2}
    assert len(store.results()) == 3  # the usual metrics see repeat 0 only

    # resume with a third repeat: only the three new assessments are made
    again = run_assessments(load_dataset(root), out, client, RunConfig(10), progress=False, poll_s=1, repeats=3)
    assert (again.total, again.already_done, again.submitted) == (9, 6, 3)
    assert all(len(v) == 3 for v in RunStore(out).repeat_results().values())
    client.close()


def test_cli_repeats_flag(eval_stack, fake_vlm, tmp_path):
    root = make_dataset(tmp_path / "ds", [{"id": "c0", "workspace": "A", "subtasks_done": 0}])
    out = tmp_path / "run"
    args = ["run", str(root), "--url", eval_stack.url, "--out", str(out), "--no-progress", "--poll-wait", "1"]
    result = runner.invoke(app, args + ["--repeats", "2", "--cache"])
    assert result.exit_code == 2 and "--repeats" in result.output
    result = runner.invoke(app, args + ["--repeats", "2"])
    assert result.exit_code == 0, result.output
    assert [len(v) for v in RunStore(out).repeat_results().values()] == [2]

"""The harness over the service's issue-11 options, through the real stack (API, workers, Redis, the
fake OpenAI-compatible VLM): `alva eval sweep --prompt-variants --one-stage --frame-selections`, `alva eval run
--samples --distribution --explain`, and the report's sections computed from what came back."""

from __future__ import annotations

import json

import pytest
from eval_helpers import make_dataset, tags
from typer.testing import CliRunner

from alva.testing.fakevlm import prompt_text
from evaluation.cli import app
from evaluation.runner import RunStore

runner = CliRunner()

# 19 actions, F = 10: segments of frames 0-9, 9-18, 18-19 (K = 3)
SPECS = [
    {"id": "t0", "workspace": "A", "subtasks_done": 2},
    {"id": "t1", "workspace": "A", "subtasks_done": 1, "deviation_step": 9},  # segment 1
    {"id": "t2", "workspace": "A", "subtasks_done": 0, "deviation_step": 3},  # segment 0
    {"id": "t3", "workspace": "A", "subtasks_done": 0, "deviation_step": None},  # no label
]
VOTES = {"t0": ["3", "3", "2"], "t1": ["3", "2", "2"], "t2": ["0", "Score: 0", "0"], "t3": ["1", "1", "0"]}
PROBS = {
    "t0": {"0": 0.0, "1": 0.0, "2": 0.1, "3": 0.9},
    "t1": {"0": 0.0, "1": 0.0, "2": 0.6, "3": 0.4},
    "t2": {"0": 1.0, "1": 0.0, "2": 0.0, "3": 0.0},
    "t3": {"0": 0.5, "1": 0.5, "2": 0.0, "3": 0.0},
}
EXPLAIN = {"t0": "none", "t1": "2", "t2": "2", "t3": "1"}
ONE_STAGE = {"t0": "3", "t1": "3", "t2": "0", "t3": "2"}
PLAIN = {"t0": "3", "t1": "2", "t2": "1", "t3": "0"}


def who(body) -> str:
    found = tags(prompt_text(body))
    return found[0] if found else "?"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("opts") / "ds", SPECS, num_actions=19)
    entries = [json.loads(line) for line in (root / "index.jsonl").read_text().splitlines()]
    for e, spec in zip(entries, SPECS, strict=True):
        if "deviation_step" in spec:
            e["deviation_step"] = spec["deviation_step"]
    (root / "index.jsonl").write_text("".join(json.dumps(e) + "\n" for e in entries))
    return root


def script(fake):
    fake.stage1_reply = lambda body: f"[Tag_{who(body)}] the agent moved"
    fake.sample_reply = lambda body, i: VOTES.get(who(body), ["0"] * 3)[i % 3]  # each vote of a Ψ_C call
    fake.stage2_reply = lambda body: fake.sample_reply(body, 0)
    fake.digit_probs = lambda body: PROBS.get(who(body), {d: 0.25 for d in "0123"})
    fake.explain_reply = lambda body: EXPLAIN.get(who(body), "none")
    fake.one_stage_reply = lambda body: ONE_STAGE.get(who(body), "0")


def test_sweep_with_prompt_variants_and_one_stage_reaches_the_report(eval_stack, fake_vlm, dataset, tmp_path):
    url = ["--url", eval_stack.url, "--no-progress", "--poll-wait", "1", "-j", "4"]
    sweep = tmp_path / "sweep"
    # the variant "plain" answers by its own script, so the spread is known
    script(fake_vlm)
    fake_vlm.sample_reply = lambda body, i: (
        PLAIN.get(who(body), "0") if "Rate it on this scale" in prompt_text(body) else VOTES.get(who(body), ["0"])[0]
    )
    fake_vlm.stage2_reply = lambda body: fake_vlm.sample_reply(body, 0)
    result = runner.invoke(
        app,
        ["sweep", str(dataset), *url, "--out", str(sweep), "--segment-lengths", "10", "--no-ablations",
         "--no-pairwise", "--prompt-variants", "paper,plain", "--one-stage", "--no-report"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == [
        "F10-both",
        "F10-both-one-stage",
        "F10-both-pv-paper",
        "F10-both-pv-plain",
    ]
    plain = RunStore(sweep / "F10-both-pv-plain").results()
    assert {t: r["score"] for t, r in plain.items()} == {"t0": 3, "t1": 2, "t2": 1, "t3": 0}
    assert all(r["result"]["prompt_variant"] == "plain" for r in plain.values())
    one = RunStore(sweep / "F10-both-one-stage").results()
    assert {t: r["score"] for t, r in one.items()} == {"t0": 3, "t1": 3, "t2": 0, "t3": 2}
    assert len(fake_vlm.stage_calls(3)) == 4  # one one-stage call per trajectory (the fake's stage 3)

    report = tmp_path / "report"
    result = runner.invoke(app, ["report", str(sweep), "--out", str(report)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((report / "metrics.json").read_text())["runs"]
    text = (report / "report.md").read_text()
    assert "## Prompt paraphrases" in text and "## One-stage against two-stage" in text
    # plain: t2 scored 1 is fine binarised, so accuracy 1.0 as paper's (votes[0]: t1 3 is a false positive)
    assert metrics["F10-both-pv-plain"]["evaluative"]["overall"]["accuracy"] == 1.0
    assert metrics["F10-both-pv-paper"]["evaluative"]["overall"]["accuracy"] == 0.75
    assert "| **range (max − min)** | — | — | 0.250 |" in text
    # one-stage: t1 scored 3 is a false positive -> 0.75, with one VLM call per trajectory
    assert metrics["F10-both-one-stage"]["evaluative"]["overall"]["accuracy"] == 0.75
    assert metrics["F10-both-one-stage"]["latency"]["vlm_calls_per_trajectory"] == 1
    assert "| one-stage | `F10-both-one-stage` | 4 | 0.750 |" in text


def test_a_run_with_samples_distribution_and_explain_reaches_the_report(eval_stack, fake_vlm, dataset, tmp_path):
    url = ["--url", eval_stack.url, "--no-progress", "--poll-wait", "1", "-j", "4"]
    script(fake_vlm)
    rich = tmp_path / "F10-both-k3-dist-explain"
    result = runner.invoke(
        app, ["run", str(dataset), *url, "--out", str(rich), "--samples", "3", "--distribution", "--explain"]
    )
    assert result.exit_code == 0, result.output
    records = RunStore(rich).results()
    assert records["t2"]["result"]["votes"] == [0, None, 0]

    report = tmp_path / "report"
    result = runner.invoke(app, ["report", str(rich), "--out", str(report)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((report / "metrics.json").read_text())["runs"]
    m = metrics["F10-both-k3-dist-explain"]
    # majority: t0 3, t1 2, t2 0, t3 1 -> all right; votes[0]: t1's 3 is a false positive
    assert m["majority"]["majority"]["accuracy"] == 1.0 and m["majority"]["first_vote"]["accuracy"] == 0.75
    # explain: t1 "2" = segment 1 (exact), t2 "2" = segment 1 (label 0: within one), t3 unlabelled, t0 none
    loc = m["localisation"]
    assert (loc["labelled"], loc["exact"], loc["within_one"], loc["n_unlabelled"]) == (2, 0.5, 1.0, 1)
    assert loc["none_on_success"] == 1.0
    # calibration: expected scores 2.9, 2.4, 0, 0.5 against progress 1, 0.5, 0, 0
    cal = m["calibration"]
    assert cal["n"] == 4 and cal["n_missing"] == 0
    expected = {t: r["result"]["expected_score"] for t, r in records.items()}
    assert expected == pytest.approx({"t0": 2.9, "t1": 2.4, "t2": 0.0, "t3": 0.5}, abs=1e-3)
    # bins of 0.2: t2 0 and t3 0.167 (targets 0) -> bin 0; t1 0.8 (0.5) -> bin 4; t0 0.967 (1) -> bin 4
    ece = 0.5 * abs(0.5 / 3 / 2 - 0) + 0.5 * abs((2.4 / 3 + 2.9 / 3) / 2 - 0.75)
    assert cal["ece"] == pytest.approx(ece, abs=1e-3)
    text = (report / "report.md").read_text()
    for section in ("## Localisation", "## Calibration of expected_score", "## Majority of k samples against one"):
        assert section in text
    assert (report / "figures" / "reliability_F10-both-k3-dist-explain.png").is_file()


def test_frame_selections_sweep_measures_the_bytes_sent(eval_stack, fake_vlm, tmp_path):
    from alva.testing import make_frames
    from evaluation.dataset import write_trajectory

    root = make_dataset(tmp_path / "ds", SPECS[:2], num_actions=19)
    for e in (json.loads(line) for line in (root / "index.jsonl").read_text().splitlines()):
        frames = make_frames(20, seed=len(e["id"]))
        frames[4:8] = frames[3]  # a blocked move: frames 4-7 show no change, `changed` leaves them out
        actions = (["MoveAhead"] * 19)[:18] + [f"Tag_{e['id']}"]
        write_trajectory(root / e["file"], frames, actions, e["instruction"])
    script(fake_vlm)
    url = ["--url", eval_stack.url, "--no-progress", "--poll-wait", "1", "-j", "4"]
    sweep = tmp_path / "sweep"
    result = runner.invoke(
        app,
        ["sweep", str(root), *url, "--out", str(sweep), "--segment-lengths", "10", "--no-ablations",
         "--no-pairwise", "--frame-selections", "all,changed", "--no-report", "--no-cache"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == ["F10-both", "F10-both-fs-changed"]
    every, changed = (RunStore(sweep / n).results() for n in ("F10-both", "F10-both-fs-changed"))
    assert all(r["result"]["options"]["frame_selection"] == "changed" for r in changed.values())
    # segments 0-9, 9-18, 18-19: segment 0 shows 10 frames under `all`, 6 under `changed`
    assert [s["frames_shown"] for s in every["t0"]["result"]["segments"]] == [10, 10, 2]
    assert [s["frames_shown"] for s in changed["t0"]["result"]["segments"]] == [6, 10, 2]

    report = tmp_path / "report"
    result = runner.invoke(app, ["report", str(sweep), "--out", str(report)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((report / "metrics.json").read_text())["runs"]
    img_all, img_changed = metrics["F10-both"]["images"], metrics["F10-both-fs-changed"]["images"]
    assert img_all["n"] == img_changed["n"] == 2
    sent = {n: [sum(s["image_bytes"] for s in r["result"]["segments"]) for r in runs.values()]
            for n, runs in (("all", every), ("changed", changed))}  # fmt: skip
    assert img_all["image_bytes"]["mean"] == sum(sent["all"]) / 2 > img_changed["image_bytes"]["mean"]
    assert img_changed["image_bytes"]["mean"] == sum(sent["changed"]) / 2
    assert img_changed["frames_shown"]["mean"] == 18 and img_all["frames_shown"]["mean"] == 22
    text = (report / "report.md").read_text()
    assert "## Frame selection" in text and "| `changed` | `F10-both-fs-changed` | 2 |" in text

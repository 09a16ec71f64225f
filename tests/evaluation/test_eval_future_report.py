"""The report's sections beyond the paper, from hand-made run folders (no service): test–retest,
majority of k, paraphrases, one-stage, frame selection, localisation, degradation, calibration."""

from __future__ import annotations

import json

import pytest
from eval_helpers import make_dataset

from evaluation.dataset import load_dataset
from evaluation.report import build_report
from evaluation.runner import RunConfig, RunStore

DONE = {"t0": 2, "t1": 1, "t2": 0, "t3": 2}  # sub-tasks done of each trajectory (2 = success)


def dataset(root, params=None):
    make_dataset(root, [{"id": t, "workspace": "A", "subtasks_done": d} for t, d in DONE.items()], num_actions=19)
    info = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps({**info, "params": params or {}}))
    entries = [json.loads(line) for line in (root / "index.jsonl").read_text().splitlines()]
    for e in entries:  # a localisation label on the failures: action 9 -> segment 1 at F = 10
        if not e["success"]:
            e["deviation_step"] = 9
    (root / "index.jsonl").write_text("".join(json.dumps(e) + "\n" for e in entries))
    return load_dataset(root)


def write_run(folder, ds, config, scores, repeats=1, extra=None):
    """scores: a list per repeat of {id: score or None (invalid)}."""
    store = RunStore(folder)
    store.init(ds, config, "http://test", repeats)
    by_id = ds.by_id()
    for k, repeat_scores in enumerate(scores):
        for tid, score in repeat_scores.items():
            label = {key: v for key, v in by_id[tid].items() if key != "file"}
            body = {
                "status": "done" if score is not None else "invalid",
                "score": score,
                "segments": [{"index": 0, "status": "done"}, {"index": 1, "status": "done"}],
                **((extra or {}).get(tid, {})),
            }
            store.add_result(
                {"id": tid, **({"repeat": k} if k else {}), "status": body["status"], "score": score, "label": label,
                 "result": body}
            )  # fmt: skip


def images(per_segment: list[tuple[int, int]], ids=tuple(DONE)) -> dict:
    """Each id's segments (F = 10 over 20 frames) reporting (image_bytes, frames_shown)."""
    spans = [(0, 9), (9, 19)]
    segments = [
        {"index": k, "status": "done", "frame_start": a, "frame_end": b, "image_bytes": n, "frames_shown": shown}
        for k, ((a, b), (n, shown)) in enumerate(zip(spans, per_segment, strict=True))
    ]
    return {tid: {"segments": segments} for tid in ids}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("future")
    clean, failing = dataset(root / "clean"), dataset(root / "failing", {"action_failure": 0.3, "occlusion": 0.0})
    sweep, other = root / "sweep", root / "sweep-failing"
    right = {"t0": 3, "t1": 2, "t2": 0, "t3": 3}
    base_images = images([(4096, 10), (4096, 11)])
    write_run(sweep / "base", clean, RunConfig(10), [right, {"t0": 3, "t1": 3, "t2": None, "t3": 3}], 2, base_images)
    # changed: half the bytes and 11 of 21 frames; t3's record reports no image fields (left out of them)
    changed = images([(2048, 6), (2048, 5)], ids=("t0", "t1", "t2"))
    write_run(sweep / "fs", clean, RunConfig(10, frame_selection="changed"), [{**right, "t1": 3}], extra=changed)
    write_run(sweep / "noact", clean, RunConfig(10, False, True), [{"t0": 3, "t1": 3, "t2": 0, "t3": 2}])
    write_run(sweep / "pva", clean, RunConfig(10, prompt_variant="a"), [right])
    write_run(sweep / "pvb", clean, RunConfig(10, prompt_variant="b"), [{"t0": 3, "t1": 3, "t2": 0, "t3": 2}])
    write_run(sweep / "one", clean, RunConfig(10, mode="one-stage"), [{"t0": 3, "t1": 3, "t2": 3, "t3": 3}])
    dist = lambda p3: {"0": 0.0, "1": 0.0, "2": round(1 - p3, 3), "3": p3}  # noqa: E731
    loc = lambda seg: {"segment": seg, "response": str(seg), "valid": True}  # noqa: E731
    extra = {
        "t0": {"votes": [3, 3, 2], "agreement": 2 / 3, "distribution": dist(0.9), "expected_score": 2.9,
               "localisation": loc(None)},
        "t1": {"votes": [3, 2, 2], "agreement": 2 / 3, "distribution": dist(0.3), "expected_score": 2.3,
               "localisation": loc(1)},
        "t2": {"votes": [0, 0, 0], "agreement": 1.0, "distribution": None, "expected_score": None,
               "distribution_error": "no logprobs", "localisation": loc(0), "options": {"distribution": True}},
        "t3": {"votes": [3, 3, 3], "agreement": 1.0, "distribution": dist(1.0), "expected_score": 3.0,
               "localisation": loc(None)},
    }  # fmt: skip
    write_run(sweep / "rich", clean, RunConfig(10, samples=3, distribution=True, explain=True), [right], extra=extra)
    write_run(other / "base", failing, RunConfig(10), [{"t0": 2, "t1": 2, "t2": 0, "t3": 3}])
    write_run(other / "noact", failing, RunConfig(10, False, True), [{"t0": 2, "t1": 2, "t2": 1, "t3": 2}])
    out = root / "report"
    build_report([sweep, other], out)
    return (out / "report.md").read_text(), json.loads((out / "metrics.json").read_text()), out


def test_retest_section(report):
    text, metrics, _ = report
    m = metrics["runs"]["F10-both"]["retest"]
    # t1 flips 2 -> 3, t2 flips 0 -> invalid: 2 of 4; valid flips: t1 only of 3 with two valid
    assert m["flip_rate"] == 0.5 and m["flip_rate_valid"] == pytest.approx(1 / 3)
    assert m["mean_pairwise_agreement"] == 0.5
    assert "## Test–retest" in text and "| `F10-both` | 4 | 2 | 0.500 | 0.333 |" in text
    assert metrics["runs"]["F10-both"]["evaluative"]["overall"]["n"] == 4  # repeat 0 only


def test_paraphrase_and_one_stage_sections(report):
    text, metrics, _ = report
    assert "## Prompt paraphrases" in text
    # accuracy: variant a 1.0 (all right), variant b 0.5 (t1 -> 3 wrong, t3 -> 2 wrong): range 0.5, std 0.25
    assert "| **range (max − min)** | — | — | 0.500 |" in text
    assert "| **std** | — | — | 0.250 |" in text
    assert "## One-stage against two-stage" in text
    assert "| one-stage | `F10-both-one-stage` | 4 | 0.500 |" in text
    assert "| two-stage | `F10-both` | 4 | 1.000 |" in text


def test_frame_selection_section(report):
    text, metrics, _ = report
    changed = metrics["runs"]["F10-both-fs-changed"]
    assert changed["options"]["frame_selection"] == "changed"
    img = changed["images"]
    assert img["n"] == 3 and img["image_bytes"]["mean"] == 4096 and img["frames_shown"]["mean"] == 11
    assert img["frames_in_segments"]["mean"] == 21 and img["shown_share"] == pytest.approx(11 / 21)
    assert metrics["runs"]["F10-both"]["images"]["image_bytes"]["mean"] == 8192
    assert metrics["runs"]["F10-both-pv-a"].get("images") is None  # no record reports them: no figure
    section = text.split("## Frame selection")[1].split("\n## ")[0]
    assert (
        "| `all` | `F10-both` | 4 | 1.000 | 1.000 | 1.000 | 1.000 | 0.000 | 0.000 | 8.0 | 1.00 | 21.0 / 21.0 | 4 |"
        in section
    )
    # t1 scored 3 is a false positive: accuracy 0.75, precision 2/3, FPR 1/2
    assert (
        "| `changed` | `F10-both-fs-changed` | 4 | 0.750 | 0.667 | 1.000 | 0.800 | 0.500 | 0.000 | 4.0 | 0.50 | "
        "11.0 / 21.0 | 3 |" in section
    )
    assert "no model result" in section


def test_majority_localisation_calibration_sections(report):
    text, metrics, out = report
    rich = metrics["runs"]["F10-both-k3-dist-explain"]
    assert rich["majority"]["first_vote"]["accuracy"] == 0.75  # t1's first vote 3 is wrong
    loc = rich["localisation"]
    assert (loc["labelled"], loc["exact"], loc["within_one"]) == (2, 0.5, 1.0)  # t1 exact, t2 one off
    assert loc["none_on_success"] == 1.0
    cal = rich["calibration"]
    assert cal["n"] == 3 and cal["n_missing"] == 1
    # bins of 0.2: t0 0.967 and t3 1.0 (target 1) -> last bin; t1 0.767 (target 0.5) -> bin 3
    assert cal["ece"] == pytest.approx(2 / 3 * abs((2.9 / 3 + 1) / 2 - 1) + 1 / 3 * abs(2.3 / 3 - 0.5))
    for section in ("## Majority of k samples against one", "## Localisation", "## Calibration of expected_score"):
        assert section in text
    assert (out / "figures" / "reliability_F10-both-k3-dist-explain.png").stat().st_size > 1000


def test_degradation_section(report):
    text, metrics, _ = report
    assert "F10-both@failing" in metrics["runs"]
    assert "## Degradation" in text
    # failing, actions: t0 2 (wrong), t1 2, t2 0, t3 3 -> 0.75, clean 1.0: Δ -0.250
    assert "| `failing` | 0.3 | 0 | 0.750 | -0.250 |" in text
    # the main tables hold the main data set's runs only
    assert "F10-both@failing" not in text.split("## Degradation")[0]


def test_run_config_names_and_options_of_the_extra_options():
    assert RunConfig(10).name == "F10-both" and RunConfig(10).options() == {
        "segment_length": 10,
        "use_actions": True,
        "use_timesteps": True,
    }  # a paper-configuration run keeps its name and options
    rich = RunConfig(
        5, False, True, mode="one-stage", prompt_variant="terse", samples=4, distribution=True, explain=True
    )
    assert rich.name == "F5-timesteps-one-stage-pv-terse-k4-dist-explain"
    changed = RunConfig(10, frame_selection="changed")
    assert changed.name == "F10-both-fs-changed" and changed.options()["frame_selection"] == "changed"
    assert RunConfig(10, frame_selection="all") == RunConfig(10)  # the default keeps the old name and options
    assert RunConfig.from_options(changed.options()) == changed and not changed.is_plain
    with pytest.raises(ValueError, match="frame_selection"):
        RunConfig(frame_selection="some")
    assert RunConfig.from_options(rich.options()) == rich and not rich.is_plain and rich.plain() == RunConfig(5, False)
    with pytest.raises(ValueError, match="mode"):
        RunConfig(mode="three-stage")
    with pytest.raises(ValueError, match="samples"):
        RunConfig(samples=17)


def test_sweep_adds_variant_and_one_stage_runs():
    from evaluation.cli import sweep_configs

    names = [c.name for c in sweep_configs([5, 10], 10, False, ["paper", "terse"], one_stage=True)]
    assert names == ["F10-both", "F5-both", "F10-both-pv-paper", "F10-both-pv-terse", "F10-both-one-stage"]
    names = [c.name for c in sweep_configs([10], 10, False, frame_selections=["all", "changed"])]
    assert names == ["F10-both", "F10-both-fs-changed"]  # `all` is the base run itself


def test_sweep_and_run_flags_refuse_bad_values(tmp_path):
    from typer.testing import CliRunner

    from evaluation.cli import app

    ds = tmp_path / "ds"
    make_dataset(ds, [{"id": "x", "workspace": "A", "subtasks_done": 0}])
    runner = CliRunner()
    url = ["--url", "http://127.0.0.1:9"]  # nothing listens: each refusal must come before any request
    result = runner.invoke(app, ["sweep", str(ds), *url, "--prompt-variants", " , "])
    assert result.exit_code == 2 and "--prompt-variants" in result.output
    for flags in (["--frame-selections", " , "], ["--frame-selections", "all,some"]):
        result = runner.invoke(app, ["sweep", str(ds), *url, *flags])
        assert result.exit_code == 2 and "--frame-selections" in result.output
    result = runner.invoke(app, ["run", str(ds), *url, "--frame-selection", "some"])
    assert result.exit_code == 2 and "--frame-selection" in result.output
    result = runner.invoke(app, ["run", str(ds), *url, "--mode", "three-stage"])
    assert result.exit_code == 2 and "--mode" in result.output
    result = runner.invoke(app, ["run", str(ds), *url, "--samples", "17"])
    assert result.exit_code == 2 and "--samples" in result.output
    result = runner.invoke(app, ["sweep", str(ds), *url, "--repeats", "2", "--cache"])
    assert result.exit_code == 2 and "--repeats" in result.output

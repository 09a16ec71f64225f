"""`alva eval run`, the pairwise API and the report, against real API + workers and the fake VLM.

The fake VLM is scripted per trajectory: every synthetic trajectory's last action is `Tag_<id>`,
Stage 1 answers `[Tag_<id>] ...` for it, and Stage 2 / the comparison read the tags back from
their prompts.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest
from eval_helpers import make_dataset, tags
from redis import Redis
from support import wait_until

from alva.client import Client as ServiceClient
from evaluation.dataset import load_dataset
from evaluation.metrics import evaluative_metrics, implied_preference_metrics, preference_metrics
from evaluation.report import build_report
from evaluation.runner import RunConfig, RunStore, run_assessments, run_pairs


def tag_summary(body: dict) -> str:
    prompt = body["messages"][-1]["content"]
    text = prompt if isinstance(prompt, str) else "".join(p.get("text", "") for p in prompt if p.get("type") == "text")
    found = tags(text)
    return f"[Tag_{found[0]}] the agent moved" if found else "no tag"


def prompt_of(body: dict) -> str:
    content = body["messages"][-1]["content"]
    return (
        content if isinstance(content, str) else "".join(p.get("text", "") for p in content if p.get("type") == "text")
    )


def first_tag(body: dict) -> str | None:
    """The first trajectory tag in the prompt. Replies never raise: a job left over from an earlier
    test may reach the fake while a later test's script is set, and must still get an answer."""
    found = tags(prompt_of(body))
    return found[0] if found else None


# id, workspace, sub-tasks done, scripted Stage-2 answer
SCRIPT = [
    ("a0", "A", 2, "3"),
    ("a1", "A", 2, "2"),
    ("a2", "A", 1, "3"),
    ("a3", "A", 0, "0"),
    ("b0", "B", 2, "3"),
    ("b1", "B", 1, "maybe 2"),
    ("b2", "B", 0, "1"),
    ("b3", "B", 0, " 0\n"),
]


@pytest.fixture(scope="module")
def scripted_run(eval_stack, fake_vlm_server, tmp_path_factory):
    """A run of the scripted data set (done once; the report test reuses it)."""
    fake = fake_vlm_server
    fake.reset()
    answers = {tid: answer for tid, _, _, answer in SCRIPT}
    fake.stage1_reply = tag_summary
    fake.stage2_reply = lambda body: answers.get(first_tag(body), "0")
    root = make_dataset(
        tmp_path_factory.mktemp("scripted") / "ds",
        [{"id": t, "workspace": w, "subtasks_done": d} for t, w, d, _ in SCRIPT],
    )
    out = root.parent / "run"
    client = ServiceClient(eval_stack.url)
    summary = run_assessments(load_dataset(root), out, client, RunConfig(10), concurrency=4, progress=False, poll_s=1)
    client.close()
    return root, out, summary


def test_metrics_of_a_scripted_run_equal_the_hand_worked_values(scripted_run):
    _, out, summary = scripted_run
    assert summary.submitted == 8 and summary.statuses == {"done": 7, "invalid": 1}
    records = list(RunStore(out).results().values())
    b1 = next(r for r in records if r["id"] == "b1")
    assert b1["status"] == "invalid" and b1["score"] is None and b1["result"]["stage2"]["response"] == "maybe 2"
    m = evaluative_metrics(records)
    o = m["overall"]
    assert o["confusion"] == {"tp": 2, "fp": 1, "fn": 1, "tn": 3}
    assert o["accuracy"] == pytest.approx(5 / 7) and o["precision"] == pytest.approx(2 / 3)
    assert o["recall"] == pytest.approx(2 / 3) and o["f1"] == pytest.approx(2 / 3)
    assert o["fpr"] == pytest.approx(1 / 4) and o["invalid_share"] == pytest.approx(1 / 8)
    assert {k: v["mean"] for k, v in o["mean_score_by_subtasks"].items()} == pytest.approx({0: 1 / 3, 1: 3.0, 2: 8 / 3})
    assert m["per_workspace"]["A"]["accuracy"] == 0.5 and m["per_workspace"]["B"]["accuracy"] == 1.0
    assert m["per_workspace"]["B"]["invalid_share"] == pytest.approx(1 / 4)
    # Each raw result is stored, with the label and the metadata echoed by the service.
    a0 = next(r for r in records if r["id"] == "a0")
    assert a0["label"]["success"] is True and a0["result"]["metadata"]["eval"]["trajectory"] == "a0"
    assert a0["result"]["options"].items() >= {"segment_length": 10, "use_actions": True, "use_timesteps": True}.items()


def _service_ids_by_trajectory(redis_url: str, prefix: str) -> dict[str, list[str]]:
    r = Redis.from_url(redis_url)
    out: dict[str, list[str]] = {}
    for key in r.scan_iter(match=f"{prefix}:a:*", count=1000):
        if key.count(b":") != 2:
            continue
        meta = json.loads(r.hget(key, "meta"))
        tid = (meta.get("metadata") or {}).get("eval", {}).get("trajectory")
        out.setdefault(tid, []).append(meta["id"])
    return out


def test_a_resumed_run_submits_nothing_twice(eval_stack, fake_vlm, redis_url, tmp_path):
    fake_vlm.stage1_latency_s = 0.4
    ids = [f"r{k}" for k in range(10)]
    root = make_dataset(
        tmp_path / "ds", [{"id": t, "workspace": "A", "subtasks_done": k % 3} for k, t in enumerate(ids)]
    )
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "alva",
        "eval",
        "run",
        str(root),
        "--url",
        eval_stack.url,
        "--out",
        str(out),
        "-j",
        "3",
        "--poll-wait",
        "0.5",
        "--no-progress",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    first = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # Interrupt once some trajectories are accepted and some are done, the rest not yet submitted.
    wait_until(lambda: len(RunStore(out).results()) >= 2 or first.poll() is not None, 60, 0.05, "two results")
    first.send_signal(signal.SIGINT)
    output, _ = first.communicate(timeout=30)
    assert first.returncode == 130, output
    store = RunStore(out)
    done_before, pending_before = store.results(), store.pending()
    assert 2 <= len(done_before) < len(ids), output
    in_flight = {t: a for t, a in pending_before.items() if t not in done_before}

    second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stdout + second.stderr
    results = RunStore(out).results()
    assert sorted(results) == sorted(ids)
    assert all(r["status"] == "done" for r in results.values())
    for t, r in done_before.items():  # already done: untouched
        assert results[t]["assessment_id"] == r["assessment_id"]
    for t, a in in_flight.items():  # accepted before the interruption: polled again, not resubmitted
        assert results[t]["assessment_id"] == a
    by_trajectory = _service_ids_by_trajectory(redis_url, eval_stack.prefix)
    assert all(len(by_trajectory[t]) == 1 for t in ids), by_trajectory  # one assessment per trajectory
    assert f"{len(done_before)} already done, {len(ids) - len(pending_before)} submitted" in second.stdout

    # A third run has nothing left to do and posts nothing.
    client = ServiceClient(eval_stack.url)
    summary = run_assessments(load_dataset(root), out, client, RunConfig(10), progress=False)
    assert (summary.submitted, summary.already_done, client.counts["posts"]) == (0, 10, 0)
    # Other options in the same folder are refused rather than mixed.
    with pytest.raises(ValueError, match="resume it with the same options"):
        run_assessments(load_dataset(root), out, client, RunConfig(5), progress=False)
    client.close()


def _top_left_is_white(data_url: str) -> bool:
    raw = base64.b64decode(data_url.split(",", 1)[1])
    image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    return float(image[:4, :4].mean()) > 200


def test_ablation_flags_change_what_the_vlm_is_sent_as_documented(eval_stack, fake_vlm, tmp_path):
    root = make_dataset(tmp_path / "ds", [{"id": "z", "workspace": "A", "subtasks_done": 2}], num_actions=11)
    ds = load_dataset(root)
    client = ServiceClient(eval_stack.url)
    seen = {}
    for config in [
        RunConfig(6, True, True),
        RunConfig(6, True, False),
        RunConfig(6, False, True),
        RunConfig(6, False, False),
        RunConfig(4, True, True),
    ]:
        fake_vlm.reset()
        summary = run_assessments(ds, tmp_path / config.name, client, config, progress=False, poll_s=1)
        assert summary.statuses == {"done": 1}
        calls = sorted(fake_vlm.stage_calls(1), key=lambda c: c.prompt)
        seen[config.name] = calls
        result = RunStore(tmp_path / config.name).results()["z"]["result"]
        assert result["options"].items() >= config.options().items()
        assert len(result["segments"]) == len(calls)
    client.close()
    # F frames per segment, sharing boundaries: 12 frames make 3 segments at F=6, 4 at F=4.
    assert len(seen["F6-both"]) == 3 and len(seen["F4-both"]) == 4
    # Actions with their timesteps / actions numbered / no actions at all.
    segment0 = next(c for c in seen["F6-both"] if "timesteps 0 to 5" in c.prompt)
    assert "The actions executed between consecutive frames were:" in segment0.prompt
    assert "- t=0 -> t=1: MoveAhead" in segment0.prompt and "each labelled with its timestep t" in segment0.prompt
    segment0 = next(
        c for c in seen["F6-actions"] if "segment 1 of the episode" in c.prompt
    )  # no frame range without timesteps
    assert "1. MoveAhead" in segment0.prompt and "t=0 ->" not in segment0.prompt
    assert "each labelled with its timestep" not in segment0.prompt
    for name in ("F6-timesteps", "F6-video"):
        for call in seen[name]:
            assert (
                "actions executed" not in call.prompt and "MoveAhead" not in call.prompt and "Tag_z" not in call.prompt
            )
    assert all("each labelled with its timestep t" in c.prompt for c in seen["F6-timesteps"])
    assert all("each labelled with its timestep" not in c.prompt for c in seen["F6-video"])
    # The composite carries the timestep labels (white boxes, top left) only when timesteps are on.
    for name, labelled in [("F6-both", True), ("F6-timesteps", True), ("F6-actions", False), ("F6-video", False)]:
        assert all(len(c.images) == 1 and _top_left_is_white(c.images[0]) == labelled for c in seen[name]), name


def test_compare_api(eval_stack, fake_vlm, tmp_path):
    import httpx

    fake_vlm.stage1_reply = tag_summary
    http = httpx.Client(base_url=eval_stack.url, timeout=30)

    def assess(tid: str, instruction: str = "go to the box") -> str:
        from support import make_frames, npz_bytes

        files = {
            "trajectory": (
                "t.npz",
                npz_bytes(make_frames(4), ["MoveAhead", "Pickup", f"Tag_{tid}"], instruction),
                "application/octet-stream",
            )
        }
        r = http.post("/assess", files=files)
        assert r.status_code == 202, r.text
        return r.json()["id"]

    a, b, other = assess("p"), assess("q"), assess("r", "open the door")
    for aid in (a, b, other):
        assert http.get(f"/assess/{aid}", params={"wait": 20}).json()["status"] == "done"
    fake_vlm.stage2_reply = lambda body: "B" if tags(prompt_of(body))[:2] == ["p", "q"] else "A"
    r = http.post("/compare", json={"a": a, "b": b, "metadata": {"k": 1}})
    assert r.status_code == 202 and r.headers["location"] == f"/compare/{r.json()['id']}", r.text
    assert r.json() == {"id": r.json()["id"], "status": "queued", "a": a, "b": b}
    result = http.get(r.headers["location"], params={"wait": 20}).json()
    assert result["status"] == "done" and result["preferred"] == "b" and result["response"] == "B"
    assert result["metadata"] == {"k": 1} and result["model"] == "fake-vlm" and len(result["prompt_version"]) == 12
    assert result["instruction"] == "go to the box" and result["latency_s"] is not None and result["finished_at"]
    call = fake_vlm.stage_calls(2)[-1]
    assert call.images == [] and "Agent A (1 segments)" in call.prompt and "exactly one letter, A or B" in call.prompt
    assert call.prompt.index("[Tag_p]") < call.prompt.index("Agent B") < call.prompt.index("[Tag_q]")

    fake_vlm.stage2_reply = "A or B"
    r = http.post("/compare", json={"a": b, "b": a})
    result = http.get(f"/compare/{r.json()['id']}", params={"wait": 20}).json()
    assert result["status"] == "invalid" and result["preferred"] is None and result["response"] == "A or B"
    assert "exactly A or B" in result["error"]

    fake_vlm.fail_next(1, status=400, stage=2)  # not transient: the job fails, the comparison ends failed
    r = http.post("/compare", json={"a": a, "b": b})
    result = http.get(f"/compare/{r.json()['id']}", params={"wait": 20}).json()
    assert result["status"] == "failed" and result["preferred"] is None and "comparison failed" in result["error"], (
        result
    )

    errors = [
        ({"a": a, "b": "0" * 32}, 404, "b: no assessment"),
        ({"a": "nope", "b": b}, 404, "a: no assessment"),
        ({"a": a, "b": a}, 422, "must differ"),
        ({"a": a, "b": other}, 422, "differs from a's"),
        ({"a": a}, 422, "body.b"),
        ({"a": a, "b": b, "c": 1}, 422, "body.c"),
    ]
    for body, status, needle in errors:
        r = http.post("/compare", json=body)
        assert r.status_code == status and needle in r.json()["detail"], (body, r.text)
    fake_vlm.stage1_latency_s = 1.5
    slow = assess("s")
    r = http.post("/compare", json={"a": a, "b": slow})
    assert r.status_code == 409 and "0 of 1 segment summaries" in r.json()["detail"], r.text
    assert http.get("/compare/" + "0" * 32).status_code == 404
    stream = http.post("/assess/stream", json={"instruction": "go to the box"})  # open: no complete set of summaries
    assert stream.status_code == 201, stream.text
    r = http.post("/compare", json={"a": a, "b": stream.json()["id"]})
    assert r.status_code == 409 and "open stream" in r.json()["detail"], r.text
    assert http.get(f"/assess/{slow}", params={"wait": 20}).json()["status"] in (
        "done",
        "invalid",
    )  # leave nothing running
    http.close()


def test_pairwise_run_scored_against_ground_truth(eval_stack, fake_vlm, tmp_path):
    # Two instructions, three trajectories each with 0, 1, 2 sub-tasks done: six pairs.
    done = {"x0": 0, "x1": 1, "x2": 2, "y0": 0, "y1": 1, "y2": 2}
    specs = [{"id": t, "workspace": "W", "subtasks_done": d, "instruction": f"task {t[0]}"} for t, d in done.items()]
    root = make_dataset(tmp_path / "ds", specs)
    scores = {"x0": "0", "x1": "2", "x2": "3", "y0": "1", "y1": "1", "y2": "3"}
    fake_vlm.stage1_reply = tag_summary
    fake_vlm.stage2_reply = lambda body: scores.get(first_tag(body), "0")
    out = tmp_path / "run"
    client = ServiceClient(eval_stack.url)
    run_assessments(load_dataset(root), out, client, RunConfig(10), progress=False, poll_s=1)

    def prefer(body: dict) -> str:
        found = tags(prompt_of(body))
        if len(found) < 2:
            return "A"
        first, second = found[:2]
        if {first, second} == {"y1", "y2"}:
            return "both"  # invalid
        right = "A" if done[first] > done[second] else "B"
        if {first, second} == {"y0", "y2"}:
            return "B" if right == "A" else "A"  # wrong
        return right

    fake_vlm.stage2_reply = prefer
    summary = run_pairs(out, client, progress=False, poll_s=1)
    assert summary.submitted == 6 and summary.statuses == {"done": 5, "invalid": 1}
    again = run_pairs(out, client, progress=False)  # resumed: nothing compared twice
    assert again.submitted == 0 and again.already_done == 6
    client.close()
    store = RunStore(out)
    pairs = list(store.pairs().values())
    p = preference_metrics(pairs)
    assert (p["pairs"], p["correct"], p["n_invalid"]) == (6, 4, 1)
    assert p["accuracy"] == pytest.approx(4 / 6) and p["accuracy_decided"] == pytest.approx(4 / 5)
    e = implied_preference_metrics(pairs, store.results())
    assert (e["pairs"], e["correct"], e["ties"]) == (6, 5, 1)  # y0 and y1 both scored 1: a tie
    assert e["accuracy"] == pytest.approx(5 / 6)


def test_report_renders_from_a_small_run(scripted_run, tmp_path):
    root, out, _ = scripted_run
    report = build_report([out], tmp_path / "report", title="Scripted")
    text = report.read_text()
    for heading in (
        "# Scripted",
        "## Reliability by configuration",
        "## Per workspace (`F10-both`)",
        "## Mean score by ground-truth sub-tasks done",
        "## Evaluative vs preference-based feedback",
        "## Latency by stage",
    ):
        assert heading in text
    assert "| `F10-both` | 10 | yes | yes | 8 | 7 | 0.714 | 0.667 | 0.667 | 0.667 | 0.250 | 0.125 | 0 |" in text
    assert "| **pooled** | 8 | 2 | 1 | 1 | 3 | 0.714 |" in text
    for rel in ("figures/confusion_F10-both.png", "figures/latency_accuracy.png", "figures/score_by_progress.png"):
        assert f"]({rel})" in text
        assert (tmp_path / "report" / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["base"] == "F10-both" and metrics["runs"]["F10-both"]["evaluative"]["overall"]["n_invalid"] == 1

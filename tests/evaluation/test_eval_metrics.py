"""The metrics on hand-made records: every number worked out by hand."""

from __future__ import annotations

import pytest

from evaluation.metrics import (
    binary_metrics,
    evaluative_metrics,
    implied_preference_metrics,
    latency_metrics,
    preference_metrics,
    stats,
)
from evaluation.runner import select_pairs


def rec(
    tid,
    ws,
    done,
    status,
    score=None,
    seg=(1.0,),
    s2=0.5,
    created="2026-01-01T00:00:00.000Z",
    finished="2026-01-01T00:00:02.000Z",
):
    body = {
        "status": status,
        "score": score,
        "instruction": f"task {ws}",
        "created_at": created,
        "finished_at": finished,
        "segments": [{"index": i, "status": "done", "latency_s": x} for i, x in enumerate(seg)],
        "stage2": {"response": str(score), "latency_s": s2} if status in ("done", "invalid") else None,
    }
    label = {
        "workspace": ws,
        "subtasks_done": done,
        "num_subtasks": 2,
        "success": done == 2,
        "instruction": f"task {ws}",
    }
    return {"id": tid, "assessment_id": f"aid-{tid}", "status": status, "score": score, "label": label, "result": body}


RECORDS = [
    rec("a0", "A", 2, "done", 3),  # TP
    rec("a1", "A", 2, "done", 2),  # FN
    rec("a2", "A", 1, "done", 3),  # FP
    rec("a3", "A", 0, "done", 0),  # TN
    rec("b0", "B", 2, "done", 3),  # TP
    rec("b1", "B", 1, "invalid"),  # invalid: out of the matrix, never a 0
    rec("b2", "B", 0, "done", 1),  # TN
    rec("b3", "B", 0, "done", 0),  # TN
    rec("b4", "B", 2, "failed"),  # infrastructure: apart
]


def test_binary_metrics_by_hand():
    m = binary_metrics(RECORDS)
    assert m["confusion"] == {"tp": 2, "fp": 1, "fn": 1, "tn": 3}
    assert (m["n"], m["n_scored"], m["n_done"], m["n_invalid"], m["n_failed"]) == (9, 7, 7, 1, 1)
    assert m["accuracy"] == pytest.approx(5 / 7)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3)
    assert m["fpr"] == pytest.approx(1 / 4)
    assert m["invalid_share"] == pytest.approx(1 / 8)
    assert m["mean_score_by_subtasks"] == {
        0: {"n": 3, "mean": pytest.approx(1 / 3)},
        1: {"n": 1, "mean": 3.0},
        2: {"n": 3, "mean": pytest.approx(8 / 3)},
    }


def test_per_workspace_and_undefined_ratios():
    m = evaluative_metrics(RECORDS)
    a, b = m["per_workspace"]["A"], m["per_workspace"]["B"]
    assert a["confusion"] == {"tp": 1, "fp": 1, "fn": 1, "tn": 1}
    assert (a["accuracy"], a["precision"], a["recall"], a["f1"], a["fpr"], a["invalid_share"]) == (
        0.5,
        0.5,
        0.5,
        0.5,
        0.5,
        0.0,
    )
    assert b["confusion"] == {"tp": 1, "fp": 0, "fn": 0, "tn": 2}
    assert (b["accuracy"], b["precision"], b["recall"], b["fpr"]) == (1.0, 1.0, 1.0, 0.0)
    assert b["invalid_share"] == pytest.approx(1 / 4)
    # No predicted positive: precision is undefined (None), not 0.
    none = binary_metrics([rec("x", "C", 0, "done", 1)])
    assert none["precision"] is None and none["recall"] is None and none["fpr"] == 0.0


def test_latency_by_stage():
    records = [
        rec("a", "A", 2, "done", 3, seg=(1.0, 3.0), s2=0.5, finished="2026-01-01T00:00:04.000Z"),
        rec("b", "A", 0, "invalid", seg=(2.0,), s2=1.5, finished="2026-01-01T00:00:02.000Z"),
        rec("c", "A", 0, "failed", seg=(9.0,)),  # left out
    ]
    lat = latency_metrics(records)
    assert (
        lat["stage1_call"]["n"] == 3
        and lat["stage1_call"]["mean"] == pytest.approx(2.0)
        and lat["stage1_call"]["p50"] == 2.0
    )
    assert lat["stage2_call"]["mean"] == pytest.approx(1.0)
    assert lat["end_to_end"]["mean"] == pytest.approx(3.0)
    assert lat["vlm_calls_per_trajectory"] == pytest.approx(2.5)
    assert lat["cached_answers"] == 0
    # Answers from the service's cache are no VLM calls: counted apart, out of the latencies.
    hit = rec("d", "A", 2, "done", 3, seg=(0.0, 5.0), s2=0.5)
    hit["result"]["segments"][0]["cached"] = True
    lat = latency_metrics(records + [hit])
    assert lat["cached_answers"] == 1 and lat["stage1_call"]["n"] == 4 and lat["end_to_end"]["n"] == 2
    assert stats([1, 2, 3, 4])["p95"] == pytest.approx(3.85)
    assert stats([])["mean"] is None


def pair(a, da, b, db, status="done", preferred=None):
    return {
        "pair": f"{a}|{b}",
        "a": a,
        "b": b,
        "status": status,
        "preferred": preferred,
        "label_a": {"subtasks_done": da},
        "label_b": {"subtasks_done": db},
        "result": {"latency_s": 0.2},
    }


def test_preference_and_implied_preference_by_hand():
    pairs = [
        pair("x0", 0, "x1", 1, preferred="b"),  # right
        pair("x2", 2, "x0", 0, preferred="a"),  # right
        pair("x1", 1, "x2", 2, preferred="a"),  # wrong
        pair("y0", 0, "y1", 1, status="invalid"),
        pair("y0", 0, "y2", 2, status="failed"),  # left out
    ]
    p = preference_metrics(pairs)
    assert (p["pairs"], p["correct"], p["n_invalid"], p["n_failed"]) == (4, 2, 1, 1)
    assert p["accuracy"] == 0.5 and p["accuracy_decided"] == pytest.approx(2 / 3) and p["invalid_share"] == 0.25
    assert p["share_a_preferred"] == pytest.approx(2 / 3)
    scores = {"x0": 0, "x1": 3, "x2": 3, "y0": 1, "y1": 1, "y2": 2}
    records = {k: {"status": "done", "score": v} for k, v in scores.items()}
    e = implied_preference_metrics(pairs, records)
    # x0<x1 right, x2>x0 right, x1=x2 tie, y0=y1 tie, y0<y2 right
    assert (e["pairs"], e["correct"], e["ties"], e["n_invalid"]) == (5, 3, 2, 0)
    assert (
        e["accuracy"] == pytest.approx(3 / 5)
        and e["accuracy_decided"] == 1.0
        and e["accuracy_ties_half"] == pytest.approx(4 / 5)
    )


def test_pairs_share_an_instruction():
    records = [
        rec("a0", "A", 0, "done", 0),
        rec("a1", "A", 1, "done", 2),
        rec("a2", "A", 2, "invalid"),
        rec("a3", "A", 2, "done", 3),
        rec("b0", "B", 0, "done", 0),
        rec("b1", "B", 0, "done", 1),
    ]
    records[3]["result"]["segments"][0]["status"] = "failed"  # no summaries: left out
    pairs = select_pairs(records, seed=0)
    assert sorted(tuple(sorted(p)) for p in pairs) == [("a0", "a1"), ("a0", "a2"), ("a1", "a2"), ("b0", "b1")]
    assert select_pairs(records, seed=0) == pairs  # stable across resumes
    flips = {tuple(p) == tuple(sorted(p)) for s in range(8) for p in select_pairs(records, seed=s)}
    assert flips == {True, False}  # the more advanced one is sometimes A, sometimes B

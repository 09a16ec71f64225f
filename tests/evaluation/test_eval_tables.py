"""The paper's tables: mean ± std over workspaces, preference feedback as success classification
(Table 4), per-stage latency (Table A2), and the label-blind pair selection. Worked by hand."""

from __future__ import annotations

import pytest
from test_eval_metrics import RECORDS, rec

from evaluation.metrics import (
    across_workspaces,
    evaluative_metrics,
    preference_classification,
    stage_latency_by_backbone,
)
from evaluation.runner import select_pairs


def test_mean_and_std_over_workspaces_leave_undefined_ones_out():
    m = evaluative_metrics(RECORDS)
    across = m["across_workspaces"]
    # A: accuracy 0.5, B: accuracy 1.0 -> mean 0.75, population std 0.25
    assert across["accuracy"] == {"mean": pytest.approx(0.75), "std": pytest.approx(0.25), "n": 2, "of": 2}
    assert across["f1"]["mean"] == pytest.approx(0.75)  # F1 averaged over workspaces, as the paper's Table 3
    assert m["overall"]["accuracy"] == pytest.approx(5 / 7)  # the pooled figure differs from the mean
    # A workspace with no predicted success has no precision: left out of the mean, not a 0.
    c = across_workspaces({"A": {"precision": 0.5}, "B": {"precision": None}, "C": {"precision": 1.0}}, ["precision"])
    assert c["precision"] == {"mean": pytest.approx(0.75), "std": pytest.approx(0.25), "n": 2, "of": 3}


def lab(ws, done):
    return {"workspace": ws, "subtasks_done": done, "num_subtasks": 2, "success": done == 2}


def cmp(a, la, b, lb, preferred, status="done"):
    return {"a": a, "b": b, "status": status, "preferred": preferred, "label_a": la, "label_b": lb}


def test_preference_feedback_as_success_classification_by_hand():
    s1, s2, p1, f1 = lab("A", 2), lab("A", 2), lab("A", 1), lab("A", 0)
    t1, u1, u2 = lab("B", 2), lab("B", 0), lab("B", 1)
    pairs = [
        # workspace A, a round robin of s1, s2, p1, f1
        cmp("s1", s1, "s2", s2, "a"),  # s1 beats s2: s2 has lost once -> predicted not success (FN)
        cmp("s1", s1, "p1", p1, "a"),
        cmp("s1", s1, "f1", f1, "a"),  # s1 wins all -> predicted success (TP)
        cmp("s2", s2, "p1", p1, "a"),
        cmp("s2", s2, "f1", f1, "a"),
        cmp("p1", p1, "f1", f1, "b"),  # f1 beats p1 -> both have lost -> TN, TN
        # workspace B
        cmp("t1", t1, "u1", u1, "b"),  # t1 loses -> FN; u1 wins its only valid one -> FP
        cmp("u1", u1, "u2", u2, None, status="invalid"),  # u2: no valid comparison -> invalid
        cmp("t1", t1, "u2", u2, None, status="failed"),  # left out
    ]
    m = preference_classification(pairs)
    a, b = m["per_workspace"]["A"], m["per_workspace"]["B"]
    assert a["confusion"] == {"tp": 1, "fp": 0, "fn": 1, "tn": 2}
    assert (a["accuracy"], a["precision"], a["recall"]) == (0.75, 1.0, 0.5)
    assert a["f1"] == pytest.approx(2 / 3)
    assert b["confusion"] == {"tp": 0, "fp": 1, "fn": 1, "tn": 0} and b["n_invalid"] == 1
    assert b["accuracy"] == 0.0 and b["precision"] == 0.0 and b["recall"] == 0.0 and b["f1"] == 0.0
    assert m["overall"]["confusion"] == {"tp": 1, "fp": 1, "fn": 2, "tn": 2}
    assert m["across_workspaces"]["accuracy"]["mean"] == pytest.approx(0.375)
    assert m["across_workspaces"]["precision"] == {
        "mean": pytest.approx(0.5),
        "std": pytest.approx(0.5),
        "n": 2,
        "of": 2,
    }
    assert m["trajectories"] == 7


def test_a_perfect_judge_still_misses_successes_that_meet_each_other():
    # Two successes of one instruction: one of them must lose, so recall is 1/2 even when every
    # judgement is right about progress (preference feedback encodes no absolute level).
    s1, s2, f1 = lab("A", 2), lab("A", 2), lab("A", 0)
    m = preference_classification(
        [cmp("s1", s1, "s2", s2, "b"), cmp("s1", s1, "f1", f1, "a"), cmp("s2", s2, "f1", f1, "a")]
    )
    assert m["overall"]["confusion"] == {"tp": 1, "fp": 0, "fn": 1, "tn": 1}


def test_stage_latency_by_backbone():
    a = rec("a", "A", 2, "done", 3, seg=(1.0, 3.0), s2=0.5)
    b = rec("b", "A", 0, "invalid", seg=(2.0,), s2=1.5)
    c = rec("c", "A", 0, "failed", seg=(9.0,))  # left out
    d = rec("d", "A", 2, "done", 3, seg=(0.0, 5.0), s2=0.5)
    d["result"]["segments"][0]["cached"] = True  # a cached answer: left out
    other = rec("e", "A", 2, "done", 3, seg=(10.0,), s2=2.0)
    for r in (a, b, c, d):
        r["result"].update(provider="openai", model="m1")
    other["result"].update(provider="openai", model="m2")
    t = stage_latency_by_backbone([a, b, c, d, other])
    assert set(t) == {"openai / m1", "openai / m2"}
    m1 = t["openai / m1"]
    assert m1["n"] == 2 and m1["stage1_s"] == pytest.approx(3.0) and m1["stage2_s"] == pytest.approx(1.0)
    assert m1["total_s"] == pytest.approx(4.0) and m1["stage1_share"] == pytest.approx(0.75)
    assert t["openai / m2"]["stage1_share"] == pytest.approx(10 / 12)


def test_pairs_are_drawn_without_the_labels():
    records = [rec(f"a{i}", "A", i % 3, "done", 0) for i in range(7)] + [rec("b0", "B", 2, "done", 3)]
    everyone = select_pairs(records, seed=0)
    assert len(everyone) == 21  # every pair of A's seven, equal progress included; B alone has none
    relabelled = [dict(r, label={**r["label"], "subtasks_done": 2 - r["label"]["subtasks_done"]}) for r in records]
    assert select_pairs(relabelled, seed=0) == everyone  # the labels play no part
    few = select_pairs(records, seed=0, opponents=2)
    meets = {t: sum(t in p for p in few) for t in (f"a{i}" for i in range(7))}
    assert len(few) == 7 and set(meets.values()) == {2}
    assert select_pairs(records, seed=0, opponents=2) == few  # stable across resumes

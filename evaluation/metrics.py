"""Reliability metrics of an evaluative run, of a pairwise run, and latencies. Pure functions.

Definitions (docs/evaluation.md):

- The score is binarised as the paper does: predicted success ⇔ score == 3 (`success_score`).
  Ground truth: the label's `success` (every sub-task done).
- Only `done` assessments have a score. `invalid` ones (Stage 2 answered something other than
  one digit 0-3) are never turned into a 0: they count in `invalid_share` =
  invalid / (done + invalid), and are left out of the confusion matrix. `failed` (an
  infrastructure error) and `rejected` (refused by the API) are counted apart and left out of
  everything else.
- Confusion matrix over the `done` ones: tp (success, predicted success), fp, fn, tn.
  accuracy = (tp + tn) / n_scored, precision = tp / (tp + fp), recall = tp / (tp + fn),
  F1 = 2 tp / (2 tp + fp + fn), false-positive rate = fp / (fp + tn); None when undefined.
- Pairwise: for a pair of trajectories with the same instruction and different numbers of
  sub-tasks done, the preference is correct when it names the one with more sub-tasks done.
  accuracy = correct / pairs (an invalid answer is not correct), accuracy_decided = correct /
  valid answers. The evaluative scores are scored on the very same pairs (the higher score is
  the implied preference; equal scores are a tie, an invalid score makes the pair undecided).
"""

from __future__ import annotations

from datetime import datetime
from typing import Iterable

import numpy as np

SUCCESS_SCORE = 3


def _ratio(num: float, den: float) -> float | None:
    return num / den if den else None


def confusion(records: Iterable[dict], success_score: int = SUCCESS_SCORE) -> dict[str, int]:
    c = {"tp": 0, "fp": 0, "fn": 0, "tn": 0}
    for r in records:
        if r["status"] != "done":
            continue
        truth = bool(r["label"]["success"])
        predicted = r["score"] >= success_score
        c[("t" if truth == predicted else "f") + ("p" if predicted else "n")] += 1
    return c


def binary_metrics(records: list[dict], success_score: int = SUCCESS_SCORE) -> dict:
    """Counts, the confusion matrix and the binary metrics of a list of result records."""
    statuses = {s: sum(r["status"] == s for r in records) for s in ("done", "invalid", "failed", "rejected")}
    c = confusion(records, success_score)
    tp, fp, fn, tn = c["tp"], c["fp"], c["fn"], c["tn"]
    n_scored = tp + fp + fn + tn
    by_progress: dict[int, dict] = {}
    for r in records:
        if r["status"] != "done":
            continue
        k = int(r["label"]["subtasks_done"])
        by_progress.setdefault(k, []).append(r["score"])
    scores = [r["score"] for r in records if r["status"] == "done"]
    return {
        "n": len(records),
        "n_scored": n_scored,
        **{f"n_{s}": n for s, n in statuses.items()},
        "n_positive": sum(bool(r["label"]["success"]) for r in records),
        "confusion": c,
        "accuracy": _ratio(tp + tn, n_scored),
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
        "fpr": _ratio(fp, fp + tn),
        "invalid_share": _ratio(statuses["invalid"], statuses["done"] + statuses["invalid"]),
        "mean_score": float(np.mean(scores)) if scores else None,
        "mean_score_by_subtasks": {
            k: {"n": len(v), "mean": float(np.mean(v))} for k, v in sorted(by_progress.items())
        },
        "score_histogram": {s: scores.count(s) for s in range(4)},
    }


def evaluative_metrics(records: list[dict], success_score: int = SUCCESS_SCORE) -> dict:
    """`overall` and `per_workspace` binary metrics."""
    workspaces = sorted({r["label"]["workspace"] for r in records})
    return {
        "overall": binary_metrics(records, success_score),
        "per_workspace": {
            ws: binary_metrics([r for r in records if r["label"]["workspace"] == ws], success_score) for ws in workspaces
        },
    }


# --- latency ----------------------------------------------------------------------------------


def stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def _parse_time(text: str | None) -> datetime | None:
    if not text:
        return None
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def service_seconds(body: dict) -> float | None:
    """created_at → finished_at of a final assessment or comparison, as the service recorded them."""
    start, end = _parse_time(body.get("created_at")), _parse_time(body.get("finished_at"))
    return (end - start).total_seconds() if start and end else None


def latency_metrics(records: list[dict]) -> dict:
    """Per-stage latency: every Stage-1 VLM call, every Stage-2 call, and queue-to-result per trajectory.

    Answers the service took from its answer cache (`cached: true`, latency 0) are no VLM calls:
    they are counted in `cached_answers` and left out of the latencies; so is the queue-to-result
    time of a trajectory with any cached answer.
    """
    stage1, stage1_total, stage2, end_to_end, calls = [], [], [], [], []
    cached = 0
    for r in records:
        body = r.get("result")
        if not body or r["status"] not in ("done", "invalid"):
            continue
        segments = body["segments"]
        hits = sum(bool(s.get("cached")) for s in segments) + bool((body.get("stage2") or {}).get("cached"))
        cached += hits
        seg = [s["latency_s"] for s in segments if s.get("latency_s") is not None and not s.get("cached")]
        stage1 += seg
        if not any(s.get("cached") for s in segments):
            stage1_total.append(sum(seg))
        s2 = body.get("stage2") or {}
        if s2.get("latency_s") is not None and not s2.get("cached"):
            stage2.append(s2["latency_s"])
        seconds = service_seconds(body)
        if seconds is not None and not hits:
            end_to_end.append(seconds)
        calls.append(len(segments) + 1)
    return {
        "stage1_call": stats(stage1),
        "stage1_per_trajectory": stats(stage1_total),
        "stage2_call": stats(stage2),
        "end_to_end": stats(end_to_end),
        "vlm_calls_per_trajectory": float(np.mean(calls)) if calls else None,
        "segments_per_trajectory": float(np.mean(calls)) - 1 if calls else None,
        "cached_answers": cached,
    }


# --- pairwise ---------------------------------------------------------------------------------


def _better(pair: dict) -> str:
    da, db = pair["label_a"]["subtasks_done"], pair["label_b"]["subtasks_done"]
    return "a" if da > db else "b"


def preference_metrics(pairs: list[dict]) -> dict:
    """Accuracy of the VLM's pairwise preferences against the ground-truth progress."""
    scored = [p for p in pairs if p["label_a"]["subtasks_done"] != p["label_b"]["subtasks_done"]]
    done = [p for p in scored if p["status"] == "done"]
    invalid = sum(p["status"] == "invalid" for p in scored)
    failed = sum(p["status"] in ("failed", "rejected") for p in scored)
    correct = sum(p["preferred"] == _better(p) for p in done)
    answered = len(done) + invalid
    latency = [p["result"]["latency_s"] for p in done + [p for p in scored if p["status"] == "invalid"] if p.get("result") and p["result"].get("latency_s") is not None]
    e2e = [s for p in scored if p.get("result") and (s := service_seconds(p["result"])) is not None]
    prefers_a = sum(p["preferred"] == "a" for p in done)
    return {
        "pairs": len(scored) - failed,
        "n_failed": failed,
        "correct": correct,
        "n_invalid": invalid,
        "accuracy": _ratio(correct, answered),
        "accuracy_decided": _ratio(correct, len(done)),
        "invalid_share": _ratio(invalid, answered),
        "share_a_preferred": _ratio(prefers_a, len(done)),
        "share_a_better": _ratio(sum(_better(p) == "a" for p in scored), len(scored)),
        "latency_call": stats(latency),
        "end_to_end": stats(e2e),
    }


def implied_preference_metrics(pairs: list[dict], records: dict[str, dict]) -> dict:
    """The evaluative scores on the same pairs: the higher score is the implied preference."""
    scored = [p for p in pairs if p["label_a"]["subtasks_done"] != p["label_b"]["subtasks_done"]]
    correct = ties = undecided = 0
    n = 0
    for p in scored:
        ra, rb = records.get(p["a"]), records.get(p["b"])
        if ra is None or rb is None or ra["status"] in ("failed", "rejected") or rb["status"] in ("failed", "rejected"):
            continue
        n += 1
        if ra["status"] != "done" or rb["status"] != "done":
            undecided += 1
            continue
        if ra["score"] == rb["score"]:
            ties += 1
            continue
        implied = "a" if ra["score"] > rb["score"] else "b"
        correct += implied == _better(p)
    decided = n - ties - undecided
    return {
        "pairs": n,
        "correct": correct,
        "ties": ties,
        "n_invalid": undecided,
        "accuracy": _ratio(correct, n),
        "accuracy_decided": _ratio(correct, decided),
        "accuracy_ties_half": _ratio(correct + 0.5 * ties, n),
        "tie_share": _ratio(ties, n),
    }

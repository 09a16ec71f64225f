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
- Across workspaces (the paper's Tables 3 and 4): each metric per workspace, then the mean and
  the population standard deviation (ddof=0, as the trainer's tables) over the workspaces where it
  is defined; the pooled figures (one confusion matrix over all trajectories) are kept apart.
- Preference feedback in Table 4's terms (`preference_classification`): the pairs are drawn
  without looking at the labels (every pair of one instruction, or K opponents each), and a
  trajectory is predicted successful when it is preferred in every valid comparison it took part
  in (the top of the preference signal, as score 3 is the top of the evaluative one); then the
  same confusion matrix and metrics as the evaluative scores.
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
    by_progress: dict[int, list] = {}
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
        "mean_score_by_subtasks": {k: {"n": len(v), "mean": float(np.mean(v))} for k, v in sorted(by_progress.items())},
        "score_histogram": {s: scores.count(s) for s in range(4)},
    }


ACROSS_KEYS = ("accuracy", "precision", "recall", "f1", "fpr", "invalid_share")


def across_workspaces(per_workspace: dict[str, dict], keys: Iterable[str] = ACROSS_KEYS) -> dict:
    """Mean and population std (ddof=0) over workspaces of each metric, where it is defined.

    `n` says over how many workspaces: a workspace whose metric is undefined (say, precision
    with no predicted success) is left out of that metric's mean, never counted as 0.
    """
    out = {}
    for k in keys:
        values = [m[k] for m in per_workspace.values() if m.get(k) is not None]
        out[k] = {
            "mean": float(np.mean(values)) if values else None,
            "std": float(np.std(values)) if values else None,
            "n": len(values),
            "of": len(per_workspace),
        }
    return out


def evaluative_metrics(records: list[dict], success_score: int = SUCCESS_SCORE) -> dict:
    """`overall` (pooled), `per_workspace` binary metrics, and their mean ± std `across_workspaces`."""
    workspaces = sorted({r["label"]["workspace"] for r in records})
    per_workspace = {
        ws: binary_metrics([r for r in records if r["label"]["workspace"] == ws], success_score) for ws in workspaces
    }
    return {
        "overall": binary_metrics(records, success_score),
        "per_workspace": per_workspace,
        "across_workspaces": across_workspaces(per_workspace),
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
    latency = [
        p["result"]["latency_s"]
        for p in done + [p for p in scored if p["status"] == "invalid"]
        if p.get("result") and p["result"].get("latency_s") is not None
    ]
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


def preference_verdicts(pairs: list[dict]) -> dict[str, dict]:
    """Per trajectory: its label, valid comparisons won and lost, and invalid ones.

    Failed or refused comparisons are left out; an invalid answer names no winner, so it counts
    for neither trajectory (only in `invalid`).
    """
    out: dict[str, dict] = {}
    for p in pairs:
        if p["status"] in ("failed", "rejected"):
            continue
        for side in ("a", "b"):
            v = out.setdefault(p[side], {"label": p[f"label_{side}"], "won": 0, "lost": 0, "invalid": 0})
            if p["status"] != "done":
                v["invalid"] += 1
            elif p["preferred"] == side:
                v["won"] += 1
            else:
                v["lost"] += 1
    return out


def preference_classification(pairs: list[dict]) -> dict:
    """Accuracy, precision, recall, F1 of preference feedback, as Table 4 reports them.

    A trajectory is predicted successful when it is preferred in every valid comparison it took
    part in (won >= 1, lost == 0); one with no valid comparison is `invalid` (left out of the
    confusion matrix, counted in the invalid share). Then `evaluative_metrics` over these
    predictions: pooled, per workspace, and mean ± std across workspaces.
    """
    records = []
    for tid, v in sorted(preference_verdicts(pairs).items()):
        decided = v["won"] + v["lost"]
        records.append(
            {
                "id": tid,
                "status": "done" if decided else "invalid",
                "score": (SUCCESS_SCORE if v["lost"] == 0 else 0) if decided else None,
                "label": v["label"],
            }
        )
    return {
        **evaluative_metrics(records),
        "trajectories": len(records),
        "comparisons_per_trajectory": _ratio(
            sum(2 for p in pairs if p["status"] not in ("failed", "rejected")), len(records)
        ),
    }


def stage_latency_by_backbone(records: list[dict]) -> dict[str, dict]:
    """Table A2: per backbone (`provider / model` of the results), the mean Stage-1 time per
    trajectory (the sum of its segments' VLM calls, as if queried one after another as the paper
    did; the service runs them in parallel, so its wall clock is shorter), the mean Stage-2 call,
    their sum, and Stage 1's share of it. Trajectories with any cached answer are left out.
    """
    groups: dict[str, dict[str, list[float]]] = {}
    for r in records:
        body = r.get("result")
        if not body or r["status"] not in ("done", "invalid"):
            continue
        segments, s2 = body.get("segments") or [], body.get("stage2") or {}
        if any(s.get("cached") for s in segments) or s2.get("cached"):
            continue
        if s2.get("latency_s") is None or any(s.get("latency_s") is None for s in segments):
            continue
        g = groups.setdefault(f"{body.get('provider')} / {body.get('model')}", {"stage1": [], "stage2": []})
        g["stage1"].append(float(sum(s["latency_s"] for s in segments)))
        g["stage2"].append(float(s2["latency_s"]))
    out = {}
    for backbone, g in sorted(groups.items()):
        s1, s2 = float(np.mean(g["stage1"])), float(np.mean(g["stage2"]))
        out[backbone] = {
            "n": len(g["stage1"]),
            "stage1_s": s1,
            "stage2_s": s2,
            "total_s": s1 + s2,
            "stage1_share": _ratio(s1, s1 + s2),
        }
    return out

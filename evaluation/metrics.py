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
- Image payload (`image_metrics`): per trajectory, the sum over its segments of the composite's
  bytes and of its frames shown, as the service's result reports them (`segments[k].image_bytes`,
  `frames_shown`: measured on the composite it built, not estimated).
"""

from __future__ import annotations

from collections import Counter
from datetime import datetime
from typing import Any, Iterable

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
    time of a trajectory with any cached answer. VLM calls per trajectory: one per segment plus
    Stage 2, plus one for `explain`; a one-stage assessment (`options.mode`) makes one call (its
    segments are composites, with no Stage-1 call). `samples` k counts as one call (one request
    with `n = k` where the provider takes it).
    """
    stage1, stage1_total, stage2, end_to_end, calls, segment_counts = [], [], [], [], [], []
    cached = 0
    for r in records:
        body = r.get("result")
        if not body or r["status"] not in ("done", "invalid"):
            continue
        one_stage = (body.get("options") or {}).get("mode") == "one-stage"
        segments = [] if one_stage else body["segments"]  # one-stage: composites only, no Stage-1 call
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
        segment_counts.append(len(body["segments"]))
        calls.append(len(segments) + 1 + bool(body.get("localisation")))  # + the explain call
    return {
        "stage1_call": stats(stage1),
        "stage1_per_trajectory": stats(stage1_total),
        "stage2_call": stats(stage2),
        "end_to_end": stats(end_to_end),
        "vlm_calls_per_trajectory": float(np.mean(calls)) if calls else None,
        "segments_per_trajectory": float(np.mean(segment_counts)) if segment_counts else None,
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


# --- test–retest: R independent assessments of each trajectory --------------------------------

INVALID = "invalid"  # the category of an answer that broke the strict rule, beside 0-3
RETEST_CATEGORIES: tuple = (0, 1, 2, 3, INVALID)


def outcome_of(record: dict):
    """One assessment's outcome for test–retest: its score 0-3, `invalid`, or None (failed or
    rejected: no VLM answer, so the trajectory is left out of the test–retest figures)."""
    if record["status"] == "done":
        return int(record["score"])
    if record["status"] == "invalid":
        return INVALID
    return None


def fleiss_kappa(counts: list[list[int]]) -> float | None:
    """Fleiss' κ of a subjects × categories table of counts, every row summing to the same n ≥ 2.

    P_i = (Σ_j n_ij² − n) / (n (n − 1)), P̄ = mean P_i, p_j = Σ_i n_ij / (N n), P̄_e = Σ_j p_j²,
    κ = (P̄ − P̄_e) / (1 − P̄_e); None when P̄_e = 1 (every rating in one category: κ is undefined)
    or the table is empty.
    """
    if not counts:
        return None
    a = np.asarray(counts, dtype=float)
    n = a.sum(axis=1)
    if not np.all(n == n[0]) or n[0] < 2:
        raise ValueError("Fleiss' κ needs the same number (at least 2) of ratings for every subject")
    raters = n[0]
    p_i = ((a**2).sum(axis=1) - raters) / (raters * (raters - 1))
    p_bar = float(p_i.mean())
    p_j = a.sum(axis=0) / a.sum()
    p_e = float((p_j**2).sum())
    if np.isclose(p_e, 1.0):
        return None
    return (p_bar - p_e) / (1 - p_e)


def pairwise_agreement(outcomes: list) -> float:
    """The share of the R(R−1)/2 pairs of repeats with the same outcome (`invalid` = `invalid`)."""
    r = len(outcomes)
    same = sum(outcomes[i] == outcomes[j] for i in range(r) for j in range(i + 1, r))
    return same / (r * (r - 1) / 2)


def retest_metrics(repeats: dict[str, list[dict]], success_score: int = SUCCESS_SCORE) -> dict:
    """Test–retest stability of R ≥ 2 assessments per trajectory (`repeats`: id -> its records).

    Only trajectories all of whose R repeats have an outcome (a score or `invalid`) take part;
    one with a failed or rejected repeat is counted in `n_incomplete` and left out. The outcome
    categories are 0, 1, 2, 3 and `invalid` (an invalid answer is an answer, and never a 0):

    - `flip_rate`: share of trajectories whose outcome is not the same in every repeat;
    - `flip_rate_valid`: the same over the valid scores only (invalid repeats dropped), among
      the trajectories with at least two valid repeats;
    - `flip_rate_binary`: share whose binarised prediction (score = 3) is not the same in every
      valid repeat (same trajectories as `flip_rate_valid`);
    - `mean_pairwise_agreement`: the mean over trajectories of the share of agreeing pairs;
    - `fleiss_kappa`: over the five categories (None when undefined);
    - `accuracy_per_repeat`: the binarised accuracy of repeat k alone, for each k.
    """
    complete = {}
    incomplete = 0
    for tid, records in repeats.items():
        outcomes = [outcome_of(r) for r in records]
        if len(outcomes) < 2 or any(o is None for o in outcomes):
            incomplete += 1
            continue
        complete[tid] = outcomes
    r_counts = {len(o) for o in complete.values()}
    if len(r_counts) > 1:  # unequal repeats (a run resumed with another --repeats): use the common prefix
        r_min = min(r_counts)
        complete = {t: o[:r_min] for t, o in complete.items()}
    flips = sum(len(set(o)) > 1 for o in complete.values())
    valid = {t: [s for s in o if s != INVALID] for t, o in complete.items()}
    valid = {t: v for t, v in valid.items() if len(v) >= 2}
    flips_valid = sum(len(set(v)) > 1 for v in valid.values())
    flips_binary = sum(len({s >= success_score for s in v}) > 1 for v in valid.values())
    counts = [[o.count(c) for c in RETEST_CATEGORIES] for o in complete.values()]
    agreements = [pairwise_agreement(o) for o in complete.values()]
    num_repeats = min((len(o) for o in complete.values()), default=0)
    per_repeat = []
    for k in range(num_repeats):
        per_repeat.append(binary_metrics([repeats[t][k] for t in complete], success_score)["accuracy"])
    return {
        "trajectories": len(complete),
        "repeats": num_repeats,
        "n_incomplete": incomplete,
        "flip_rate": _ratio(flips, len(complete)),
        "flip_rate_valid": _ratio(flips_valid, len(valid)),
        "flip_rate_binary": _ratio(flips_binary, len(valid)),
        "n_valid_trajectories": len(valid),
        "mean_pairwise_agreement": float(np.mean(agreements)) if agreements else None,
        "fleiss_kappa": fleiss_kappa(counts),
        "category_counts": {str(c): sum(row[i] for row in counts) for i, c in enumerate(RETEST_CATEGORIES)},
        "accuracy_per_repeat": per_repeat,
    }


# --- samples: majority of k votes against one ---------------------------------------------------


def _vote_record(record: dict, vote) -> dict:
    return {
        "status": "done" if vote is not None else "invalid",
        "score": vote,
        "label": record["label"],
    }


def majority_metrics(records: list[dict], success_score: int = SUCCESS_SCORE) -> dict | None:
    """Majority-of-k against single-sample accuracy, over results that carry `votes` (options.samples).

    - `majority`: the service's `score` (the most frequent valid vote, ties to the lower score;
      `invalid` only when no vote is valid), binarised as usual;
    - `first_vote`: votes[0] alone, as if one sample had been asked (a null vote is invalid);
    - `each_vote`: every vote as its own assessment (k per trajectory), pooled.
    Failed or rejected results are left out; None when no result has votes.
    """
    voted = [r for r in records if r["status"] in ("done", "invalid") and (r.get("result") or {}).get("votes")]
    if not voted:
        return None
    first = [_vote_record(r, r["result"]["votes"][0]) for r in voted]
    each = [_vote_record(r, v) for r in voted for v in r["result"]["votes"]]
    agreement = [r["result"].get("agreement") for r in voted if r["result"].get("agreement") is not None]
    out: dict[str, Any] = {"trajectories": len(voted), "k": max(len(r["result"]["votes"]) for r in voted)}
    for name, group in (("majority", voted), ("first_vote", first), ("each_vote", each)):
        m = binary_metrics(group, success_score)
        out[name] = {k: m[k] for k in ("n", "n_scored", "accuracy", "f1", "invalid_share")}
    out["mean_agreement"] = float(np.mean(agreement)) if agreement else None
    return out


# --- localisation: which segment went wrong first --------------------------------------------


def segment_of_action(step: int, num_actions: int, segment_length: int) -> int:
    """The 0-based segment holding action `step` (segment k holds actions frame_start .. frame_end − 1)."""
    from alva.segments import split_segments

    for seg in split_segments(num_actions + 1, segment_length):
        if seg.frame_start <= step < seg.frame_end:
            return seg.index
    raise ValueError(f"action {step} is not in a trajectory of {num_actions} actions")


def localisation_metrics(records: list[dict], segment_length: int) -> dict | None:
    """`explain`'s answers against the label `deviation_step` (the first action off the expert's plan).

    Over the results that carry `localisation` (status done or invalid: Stage 2's validity does
    not matter here):

    - failed trajectories (not `success`) with a label: the label segment is the segment of
      `deviation_step` under the run's F. `exact` = answers naming that segment / labelled;
      `within_one` = answers at most one segment off / labelled. An answer `none` or an invalid
      answer is wrong in both (it is counted in `n_none` / `n_invalid`);
      `exact_answered` leaves them out of the denominator;
    - failed trajectories with no label (`deviation_step` null: the expert was never left, or it
      could not plan) are counted in `n_unlabelled` and left out; a label past the trajectory's
      last action is counted in `n_bad_label` and left out;
    - successful trajectories: `none_on_success` = valid `none` answers / successful ones (an
      invalid answer counts against it);
    - `chance_exact`, `chance_within_one`: what a uniform guess over the K segments would score
      on the same labelled trajectories (mean of 1/K and of |{j: |j − label| ≤ 1}|/K).
    None when no result has `localisation`.
    """
    explained = [
        r for r in records if r["status"] in ("done", "invalid") and (r.get("result") or {}).get("localisation")
    ]
    if not explained:
        return None
    exact = within = none = invalid = unlabelled = bad_label = 0
    labelled = answered = 0
    chance_exact, chance_within = [], []
    successes = none_ok = 0
    offsets: Counter = Counter()
    for r in explained:
        loc, label = r["result"]["localisation"], r["label"]
        predicted = loc.get("segment") if loc.get("valid") else None
        if label["success"]:
            successes += 1
            none_ok += bool(loc.get("valid") and loc.get("segment") is None)
            continue
        step = label.get("deviation_step")
        if step is None:
            unlabelled += 1
            continue
        num_actions = int(label.get("num_actions") or len(r["result"].get("segments") or []) * (segment_length - 1))
        try:
            truth = segment_of_action(int(step), num_actions, segment_length)
        except ValueError:  # a label past the trajectory's end: a data set error, not an answer's
            bad_label += 1
            continue
        k = len(r["result"].get("segments") or []) or truth + 1
        labelled += 1
        chance_exact.append(1 / k)
        chance_within.append(sum(abs(j - truth) <= 1 for j in range(k)) / k)
        if not loc.get("valid"):
            invalid += 1
            continue
        if predicted is None:
            none += 1
            continue
        answered += 1
        exact += predicted == truth
        within += abs(predicted - truth) <= 1
        offsets[predicted - truth] += 1
    return {
        "labelled": labelled,
        "n_unlabelled": unlabelled,
        "n_bad_label": bad_label,
        "n_none": none,
        "n_invalid": invalid,
        "exact": _ratio(exact, labelled),
        "within_one": _ratio(within, labelled),
        "exact_answered": _ratio(exact, answered),
        "chance_exact": float(np.mean(chance_exact)) if chance_exact else None,
        "chance_within_one": float(np.mean(chance_within)) if chance_within else None,
        "successes": successes,
        "none_on_success": _ratio(none_ok, successes),
        "offsets": {str(k): v for k, v in sorted(offsets.items())},
    }


# --- calibration of expected_score -----------------------------------------------------------


def reliability_bins(pairs: list[tuple[float, float]], bins: int = 5) -> list[dict]:
    """Equal-width bins [lo, hi) of the prediction p in [0, 1] (p = 1 goes in the last bin): per
    bin its range, n, mean prediction and mean target. A p within 1e-9 below an edge counts as on
    it (2.4 / 3 is 0.8, bin [0.8, 1.0), not 0.7999… in [0.6, 0.8))."""
    out = []
    for b in range(bins):
        lo, hi = b / bins, (b + 1) / bins
        inside = [(p, y) for p, y in pairs if min(int(p * bins + 1e-9), bins - 1) == b]
        out.append(
            {
                "lo": lo,
                "hi": hi,
                "n": len(inside),
                "mean_predicted": float(np.mean([p for p, _ in inside])) if inside else None,
                "mean_target": float(np.mean([y for _, y in inside])) if inside else None,
            }
        )
    return out


def expected_calibration_error(pairs: list[tuple[float, float]], bins: int = 5) -> float | None:
    """ECE = Σ_b (n_b / N) · |mean prediction_b − mean target_b| over the non-empty bins."""
    if not pairs:
        return None
    total = len(pairs)
    return float(
        sum(
            b["n"] / total * abs(b["mean_predicted"] - b["mean_target"])
            for b in reliability_bins(pairs, bins)
            if b["n"]
        )
    )


def calibration_metrics(records: list[dict], bins: int = 5) -> dict | None:
    """Calibration of `expected_score` (options.distribution) against ground-truth progress.

    Prediction p = expected_score / 3; target y = subtasks_done / num_subtasks (0, ½, 1 here),
    the ground-truth progress on the score's 0-3 scale normalised to [0, 1]. Also the binary
    form: p = distribution["3"] against success (1 or 0). Results that asked for one
    (options.distribution) but have none (`distribution: null`, with `distribution_error`) are
    counted in `n_missing` and left out; so are failed and rejected ones. None when no result
    asked for a distribution.
    """
    pairs, binary = [], []
    missing = 0
    for r in records:
        if r["status"] not in ("done", "invalid"):
            continue
        body = r.get("result") or {}
        dist, expected = body.get("distribution"), body.get("expected_score")
        asked = bool((body.get("options") or {}).get("distribution")) or dist is not None
        if not asked:  # the service returns `distribution: null` when it was not asked for
            continue
        if dist is None or expected is None:
            missing += 1
            continue
        label = r["label"]
        pairs.append((float(expected) / 3, label["subtasks_done"] / label["num_subtasks"]))
        binary.append((float(dist["3"]), 1.0 if label["success"] else 0.0))
    if not pairs and not missing:
        return None
    return {
        "n": len(pairs),
        "n_missing": missing,
        "bins": reliability_bins(pairs, bins),
        "ece": expected_calibration_error(pairs, bins),
        "bins_success": reliability_bins(binary, bins),
        "ece_success": expected_calibration_error(binary, bins),
    }


def image_metrics(records: list[dict]) -> dict | None:
    """The composites' bytes and frames shown per trajectory (`done` and `invalid` ones whose every
    segment reports them), and the frames the segments hold (a frame shared by two segments counts
    in each, as it is shown in each). None when no record reports them (runs from before the fields)."""
    image_bytes, shown, held = [], [], []
    for r in records:
        body = r.get("result")
        if not body or r["status"] not in ("done", "invalid"):
            continue
        segments = body.get("segments") or []
        if not segments or any(s.get("image_bytes") is None or s.get("frames_shown") is None for s in segments):
            continue
        image_bytes.append(sum(s["image_bytes"] for s in segments))
        shown.append(sum(s["frames_shown"] for s in segments))
        held.append(sum(s["frame_end"] - s["frame_start"] + 1 for s in segments))
    if not image_bytes:
        return None
    return {
        "n": len(image_bytes),
        "image_bytes": stats(image_bytes),
        "frames_shown": stats(shown),
        "frames_in_segments": stats(held),
        "shown_share": sum(shown) / sum(held),
    }


def spread(values: Iterable[float | None]) -> dict:
    """Max − min and the population std (ddof = 0) of the defined values; n counts them."""
    v = [x for x in values if x is not None]
    return {
        "n": len(v),
        "range": float(max(v) - min(v)) if v else None,
        "std": float(np.std(v)) if v else None,
    }

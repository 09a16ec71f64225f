"""The metrics of test–retest, majority-of-k, localisation and calibration, on hand-worked cases."""

from __future__ import annotations

import pytest

from evaluation.metrics import (
    calibration_metrics,
    expected_calibration_error,
    fleiss_kappa,
    localisation_metrics,
    majority_metrics,
    pairwise_agreement,
    reliability_bins,
    retest_metrics,
    segment_of_action,
    spread,
)

# Fleiss' κ worked example (10 subjects, 14 raters, 5 categories), as in the Wikipedia article
# "Fleiss' kappa": P̄ = 0.378, P̄_e = 0.213, κ = 0.210.
FLEISS_EXAMPLE = [
    [0, 0, 0, 0, 14],
    [0, 2, 6, 4, 2],
    [0, 0, 3, 5, 6],
    [0, 3, 9, 2, 0],
    [2, 2, 8, 1, 1],
    [7, 7, 0, 0, 0],
    [3, 2, 6, 3, 0],
    [2, 5, 3, 2, 2],
    [6, 5, 2, 1, 0],
    [0, 2, 2, 3, 7],
]


def test_fleiss_kappa_textbook_example():
    assert fleiss_kappa(FLEISS_EXAMPLE) == pytest.approx(0.210, abs=0.0005)


def test_fleiss_kappa_small_case_by_hand():
    # subject 1: both raters A; subject 2: A and B. p_A = 3/4, p_B = 1/4, P̄ = (1 + 0)/2,
    # P̄_e = 9/16 + 1/16 = 5/8, κ = (1/2 − 5/8) / (3/8) = −1/3.
    assert fleiss_kappa([[2, 0], [1, 1]]) == pytest.approx(-1 / 3)
    # perfect agreement over two categories: κ = 1
    assert fleiss_kappa([[3, 0], [0, 3]]) == pytest.approx(1.0)


def test_fleiss_kappa_undefined_and_bad_input():
    assert fleiss_kappa([[3, 0], [3, 0]]) is None  # one category only: P̄_e = 1
    assert fleiss_kappa([]) is None
    with pytest.raises(ValueError):
        fleiss_kappa([[2, 0], [1, 2]])  # unequal raters


def test_pairwise_agreement():
    assert pairwise_agreement([3, 3, 3]) == 1.0
    assert pairwise_agreement([3, 3, 2]) == pytest.approx(1 / 3)  # 1 of 3 pairs
    assert pairwise_agreement(["invalid", "invalid"]) == 1.0


def r(status, score=None, success=False, done=0, **result):
    return {
        "status": status,
        "score": score,
        "label": {
            "workspace": "W",
            "success": success,
            "subtasks_done": done,
            "num_subtasks": 2,
            **result.pop("label", {}),
        },
        "result": result or None,
    }


def test_retest_metrics_by_hand():
    repeats = {
        "a": [r("done", 3, True, 2), r("done", 3, True, 2), r("done", 3, True, 2)],  # stable
        "b": [r("done", 2), r("done", 3), r("done", 2)],  # flips, binary flips too
        "c": [r("done", 0), r("invalid"), r("done", 0)],  # flips (invalid), valid scores equal
        "d": [r("done", 0), r("failed"), r("done", 0)],  # incomplete: left out
    }
    m = retest_metrics(repeats)
    assert m["trajectories"] == 3 and m["n_incomplete"] == 1 and m["repeats"] == 3
    assert m["flip_rate"] == pytest.approx(2 / 3)
    assert m["flip_rate_valid"] == pytest.approx(1 / 3)
    assert m["flip_rate_binary"] == pytest.approx(1 / 3)
    assert m["mean_pairwise_agreement"] == pytest.approx((1 + 1 / 3 + 1 / 3) / 3)
    # categories 0,1,2,3,invalid: a = [0,0,0,3,0], b = [0,0,2,1,0], c = [2,0,0,0,1]
    # P_i: a 1, b (4+1-3)/6 = 1/3, c (4+1-3)/6 = 1/3 -> P̄ = 5/9
    # p_j = (2, 0, 2, 4, 1)/9 -> P̄_e = (4 + 4 + 16 + 1)/81 = 25/81
    assert m["fleiss_kappa"] == pytest.approx((5 / 9 - 25 / 81) / (1 - 25 / 81))
    assert m["category_counts"] == {"0": 2, "1": 0, "2": 2, "3": 4, "invalid": 1}
    # repeat 0: a tp, b tn, c tn -> 1.0; repeat 1: a tp, b fp -> 1/2 (c invalid left out)
    assert m["accuracy_per_repeat"] == [1.0, 0.5, 1.0]


def test_majority_metrics_by_hand():
    records = [
        r("done", 3, True, 2, votes=[3, 3, 2], agreement=2 / 3),  # majority right, first right
        r("done", 0, False, 0, votes=[3, 0, 0], agreement=2 / 3),  # majority right, first wrong
        r("done", 3, False, 1, votes=[None, 3, 3], agreement=2 / 3),  # majority wrong, first invalid
    ]
    m = majority_metrics(records)
    assert m["k"] == 3 and m["trajectories"] == 3
    assert m["majority"]["accuracy"] == pytest.approx(2 / 3)
    assert m["first_vote"]["accuracy"] == pytest.approx(1 / 2)  # one right of two valid
    assert m["first_vote"]["invalid_share"] == pytest.approx(1 / 3)
    # each vote: 3 3 2 | 3 0 0 | None 3 3 -> right: 3,3,(2: not success, truth success: wrong),
    # (3 on failure: wrong), 0 ok, 0 ok, 3 wrong, 3 wrong -> 4 right of 8 valid
    assert m["each_vote"]["accuracy"] == pytest.approx(4 / 8)
    assert m["mean_agreement"] == pytest.approx(2 / 3)
    assert majority_metrics([r("done", 3, True, 2)]) is None


def test_segment_of_action():
    # 20 actions, F = 5: segments hold actions 0-3, 4-7, 8-11, 12-15, 16-19
    assert [segment_of_action(s, 20, 5) for s in (0, 3, 4, 15, 16, 19)] == [0, 0, 1, 3, 4, 4]
    with pytest.raises(ValueError):
        segment_of_action(20, 20, 5)


def loc(segment, valid=True, response="x"):
    return {"segment": segment, "valid": valid, "response": response}


def test_localisation_metrics_by_hand():
    segs = [{"index": i} for i in range(5)]  # 20 actions, F = 5: K = 5
    lab = {"num_actions": 20}
    records = [
        r("done", 0, label={**lab, "deviation_step": 9}, localisation=loc(2), segments=segs),  # exact
        r("done", 0, label={**lab, "deviation_step": 9}, localisation=loc(3), segments=segs),  # within one
        r("done", 0, label={**lab, "deviation_step": 0}, localisation=loc(4), segments=segs),  # off by 4
        r("invalid", label={**lab, "deviation_step": 5}, localisation=loc(None), segments=segs),  # none: wrong
        r("done", 0, label={**lab, "deviation_step": 5}, localisation=loc(None, False), segments=segs),  # invalid
        r("done", 0, label={**lab, "deviation_step": None}, localisation=loc(1), segments=segs),  # unlabelled
        r("done", 3, True, 2, label=lab, localisation=loc(None), segments=segs),  # success, none: right
        r("done", 3, True, 2, label=lab, localisation=loc(1), segments=segs),  # success, a segment: wrong
        r("failed", label={**lab, "deviation_step": 1}),  # left out
    ]
    m = localisation_metrics(records, 5)
    assert m["labelled"] == 5 and m["n_unlabelled"] == 1
    assert m["n_none"] == 1 and m["n_invalid"] == 1
    assert m["exact"] == pytest.approx(1 / 5)
    assert m["within_one"] == pytest.approx(2 / 5)
    assert m["exact_answered"] == pytest.approx(1 / 3)
    assert m["none_on_success"] == pytest.approx(1 / 2)
    assert m["chance_exact"] == pytest.approx(1 / 5)
    # within-one of a uniform guess: labels 2, 2 -> 3/5; label 0 -> 2/5; label 1, 1 -> 3/5
    assert m["chance_within_one"] == pytest.approx((3 + 3 + 2 + 3 + 3) / 25)
    assert m["offsets"] == {"0": 1, "1": 1, "4": 1}
    assert localisation_metrics([r("done", 3, True, 2)], 5) is None


def test_reliability_bins_and_ece_by_hand():
    pairs = [(0.1, 0.0), (0.15, 0.5), (0.9, 1.0), (1.0, 1.0), (0.5, 0.0)]
    bins = reliability_bins(pairs, bins=5)
    assert [b["n"] for b in bins] == [2, 0, 1, 0, 2]  # 1.0 goes in the last bin
    assert bins[0]["mean_predicted"] == pytest.approx(0.125) and bins[0]["mean_target"] == pytest.approx(0.25)
    assert bins[1]["mean_predicted"] is None
    # ECE = 2/5 * |0.125 - 0.25| + 1/5 * |0.5 - 0| + 2/5 * |0.95 - 1|
    assert expected_calibration_error(pairs, 5) == pytest.approx(0.4 * 0.125 + 0.2 * 0.5 + 0.4 * 0.05)
    assert expected_calibration_error([], 5) is None


def test_calibration_metrics_by_hand():
    d = lambda p3: {"0": 0.0, "1": 0.0, "2": 1 - p3, "3": p3}  # noqa: E731
    records = [
        r("done", 3, True, 2, distribution=d(0.9), expected_score=2.9),  # p 0.967, y 1
        r("done", 2, False, 1, distribution=d(0.2), expected_score=2.1),  # p 0.7, y 0.5
        r(
            "done",
            0,
            options={"distribution": True},
            distribution=None,
            expected_score=None,
            distribution_error="no logprobs",
        ),  # asked, none came: missing
        r("done", 0, distribution=None, expected_score=None),  # not asked (the service's null): ignored
    ]
    m = calibration_metrics(records, bins=5)
    assert m["n"] == 2 and m["n_missing"] == 1
    assert m["ece"] == pytest.approx(0.5 * abs(2.9 / 3 - 1) + 0.5 * abs(2.1 / 3 - 0.5))
    assert m["ece_success"] == pytest.approx(0.5 * 0.1 + 0.5 * 0.2)
    assert calibration_metrics([r("done", 0)]) is None
    assert calibration_metrics([r("done", 0, distribution=None, expected_score=None)]) is None


def test_spread():
    assert spread([0.5, 0.7, None, 0.6]) == {
        "n": 3,
        "range": pytest.approx(0.2),
        "std": pytest.approx((0.02 / 3) ** 0.5),
    }
    assert spread([None]) == {"n": 0, "range": None, "std": None}


def test_vlm_calls_of_one_stage_and_explain():
    from evaluation.metrics import latency_metrics

    segments = [{"index": i, "status": "done", "latency_s": 0.5} for i in range(3)]
    base = {"status": "done", "score": 3, "stage2": {"latency_s": 0.1}}
    one = {**base, "options": {"mode": "one-stage"}, "segments": [{"index": i, "status": "done"} for i in range(3)]}
    explained = {**base, "segments": segments, "localisation": {"segment": None, "valid": True, "response": "none"}}
    m = latency_metrics([{"status": "done", "result": one}, {"status": "done", "result": explained}])
    assert m["vlm_calls_per_trajectory"] == (1 + 5) / 2  # one-stage: 1; two-stage 3 + 1 + explain 1
    assert m["segments_per_trajectory"] == 3
    assert m["stage1_call"]["n"] == 3  # the one-stage composites are no Stage-1 calls


def test_reliability_bins_put_a_prediction_on_an_edge_in_the_upper_bin():
    assert [b["n"] for b in reliability_bins([(2.4 / 3, 0.5), (0.2, 0.0)], bins=5)] == [0, 1, 0, 0, 1]

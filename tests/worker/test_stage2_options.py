"""The Stage-2 options end to end (uvicorn API, RQ workers, Redis, the fake OpenAI-compatible VLM):
samples, distribution, progress, explain, influence; uploads, streams, the cache and /metrics."""

from __future__ import annotations

import base64
import itertools
import json
import re
import threading
import time

import pytest
from support import action_names, make_frames, npz_bytes, png_bytes

from alva.testing.fakevlm import is_explain, summaries_in

# 28 frames, F = 10: segments 0-9, 9-18, 18-27 (K = 3).
NUM_FRAMES = 28
LABELS = ["SUMMARY[0-9]", "SUMMARY[9-18]", "SUMMARY[18-27]"]


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=3)


def assess(client, options, frames=NUM_FRAMES, as_json=False):
    """POST /assess (a .npz, or JSON with base64 PNG frames) and wait for the final result."""
    images = make_frames(frames)
    actions = action_names(frames - 1)
    if as_json:
        body = {
            "instruction": "pick up the ball",
            "actions": actions,
            "frames": [base64.b64encode(png_bytes(f)).decode() for f in images],
            "options": options,
        }
        r = client.post("/assess", json=body)
    else:
        npz = npz_bytes(images, actions, "pick up the ball")
        r = client.post("/assess", files={"trajectory": ("t.npz", npz)}, data={"options": json.dumps(options)})
    assert r.status_code == 202, r.text
    result = client.get(f"/assess/{r.json()['id']}", params={"wait": 60}).json()
    assert result["status"] in ("done", "invalid", "failed"), result
    return result


def score_calls(fake):
    """The Ψ_C (score) requests the fake answered: Stage 2 without the explain prompt."""
    return [c for c in fake.stage_calls(2) if not is_explain(c.body)]


def option_calls(client) -> dict[str, float]:
    text = client.get("/metrics").text
    return {m[0]: float(m[1]) for m in re.findall(r'alva_stage2_option_calls_total\{option="([^"]+)"\} (\S+)', text)}


def by_summaries(table: dict[tuple[str, ...], str]):
    """A stage2_reply that answers by which summaries a Ψ_C prompt holds."""
    return lambda body: table[tuple(summaries_in(body))]


def test_samples_one_request_with_n_votes_and_tie_to_the_lower(stack, fake_vlm):
    fake_vlm.sample_reply = ["2", "3", "Score: 3", "2", "3"]
    with stack.client() as client:
        before = option_calls(client)
        result = assess(client, {"samples": 5})
        after = option_calls(client)
    assert result["status"] == "done"
    assert result["votes"] == [2, 3, None, 2, 3]  # the invalid vote is null, never a 0
    assert result["score"] == 2 and result["agreement"] == 0.4  # 2 and 3 tie: the lower
    assert result["stage2"]["responses"] == ["2", "3", "Score: 3", "2", "3"]
    (call,) = score_calls(fake_vlm)
    assert call.body["n"] == 5 and "logprobs" not in call.body
    assert after.get("samples", 0) - before.get("samples", 0) == 1
    assert result["options"]["samples"] == 5 and result["distribution"] is None and result["progress"] is None


def test_samples_all_invalid_is_invalid_and_some_invalid_is_not(stack, fake_vlm):
    fake_vlm.sample_reply = ["3.", "Three"]
    with stack.client() as client:
        result = assess(client, {"samples": 2})
        assert result["status"] == "invalid" and result["score"] is None
        assert result["votes"] == [None, None] and result["agreement"] is None
        assert "invalid evaluator output" in result["error"]
        fake_vlm.sample_reply = ["1", "nope", "nope"]
        result = assess(client, {"samples": 3})
    assert result["status"] == "done" and result["score"] == 1
    assert result["votes"] == [1, None, None] and result["agreement"] == pytest.approx(1 / 3, abs=1e-4)


def test_samples_fall_back_to_k_calls_when_n_is_refused(stack, fake_vlm):
    fake_vlm.accept_n = False
    replies = itertools.cycle(["1", "3", "1"])
    lock = threading.Lock()

    def next_reply(body):
        with lock:
            return next(replies)

    fake_vlm.stage2_reply = next_reply
    with stack.client() as client:
        result = assess(client, {"samples": 3})
    assert result["status"] == "done" and sorted(result["votes"]) == [1, 1, 3] and result["score"] == 1
    calls = score_calls(fake_vlm)
    assert [c.body.get("n") for c in calls] == [3, None, None, None]  # refused once, then 3 separate calls


def test_samples_get_the_missing_choices_when_fewer_come_back(stack, fake_vlm):
    fake_vlm.max_choices = 2
    with stack.client() as client:
        result = assess(client, {"samples": 4})
    assert result["status"] == "done" and result["votes"] == [3, 3, 3, 3] and result["agreement"] == 1.0
    assert [c.body.get("n") for c in score_calls(fake_vlm)] == [4, None, None]


def test_samples_are_cached_as_one_entry_keyed_by_k(stack, fake_vlm):
    fake_vlm.sample_reply = ["2", "2", "3"]
    with stack.client() as client:
        first = assess(client, {"samples": 3})
        again = assess(client, {"samples": 3})
        assert len(score_calls(fake_vlm)) == 1  # the second is a hit: all 3 votes from one entry
        assert again["votes"] == first["votes"] == [2, 2, 3] and again["stage2"]["cached"] is True
        five = assess(client, {"samples": 5})  # another k is another key: never 3 answers for 5
        plain = assess(client, {})  # the plain call keeps its own key
    assert five["votes"] == [2, 2, 3, 3, 3] and five["stage2"]["cached"] is False
    assert plain["stage2"]["cached"] is False and plain["votes"] is None
    assert [c.body.get("n") for c in score_calls(fake_vlm)] == [3, 5, None]


def test_distribution_renormalises_the_digits(stack, fake_vlm):
    fake_vlm.digit_probs = {"0": 0.1, "1": 0.1, "2": 0.2, "3": 0.4, "The": 0.2}
    with stack.client() as client:
        result = assess(client, {"distribution": True}, as_json=True)
    assert result["status"] == "done" and result["score"] == 3  # the sampled answer's strict rule
    assert result["distribution"] == pytest.approx({"0": 0.125, "1": 0.125, "2": 0.25, "3": 0.5})
    assert result["expected_score"] == pytest.approx(2.125) and result["distribution_error"] is None
    (call,) = score_calls(fake_vlm)
    assert call.body["logprobs"] is True and call.body["top_logprobs"] >= 4 and "n" not in call.body


def test_distribution_absent_or_refused_ends_normally_with_the_reason(stack, fake_vlm):
    fake_vlm.return_logprobs = False
    with stack.client() as client:
        result = assess(client, {"distribution": True, "cache": False})
        assert result["status"] == "done" and result["score"] == 3
        assert result["distribution"] is None and result["expected_score"] is None
        assert "no log-probabilities" in result["distribution_error"]
        fake_vlm.return_logprobs, fake_vlm.refuse_logprobs = True, True
        result = assess(client, {"distribution": True, "cache": False})
    assert result["status"] == "done" and result["score"] == 3 and result["distribution"] is None
    assert "refused log-probabilities" in result["distribution_error"] and "HTTP 400" in result["distribution_error"]


def test_distribution_with_invalid_answer_is_still_invalid(stack, fake_vlm):
    fake_vlm.stage2_reply = "Score: 2"
    fake_vlm.digit_probs = {"Score": 0.6, "2": 0.3, "1": 0.1}
    with stack.client() as client:
        result = assess(client, {"distribution": True})
    assert result["status"] == "invalid" and result["score"] is None
    assert result["distribution"] == pytest.approx({"0": 0.0, "1": 0.25, "2": 0.75, "3": 0.0})


def test_explain_strict_answers(stack, fake_vlm):
    with stack.client() as client:
        outcomes = {}
        for reply in ("2", "none", "2.", "0", "4", "Segment 2"):
            fake_vlm.explain_reply = reply
            result = assess(client, {"explain": True, "cache": False})
            assert result["status"] == "done" and result["score"] == 3  # never changed by the answer
            outcomes[reply] = result["localisation"]
    assert outcomes["2"] == {"segment": 1, "response": "2", "valid": True}
    assert outcomes["none"] == {"segment": None, "response": "none", "valid": True}
    for bad in ("2.", "0", "4", "Segment 2"):
        assert outcomes[bad] == {"segment": None, "response": bad, "valid": False}
    explain = [c for c in fake_vlm.stage_calls(2) if is_explain(c.body)]
    assert len(explain) == 6 and all(summaries_in(c.body) == LABELS for c in explain)
    assert "1 to 3" in explain[0].prompt


def test_progress_scores_each_prefix_once(stack, fake_vlm):
    fake_vlm.stage2_reply = by_summaries({tuple(LABELS[:1]): "1", tuple(LABELS[:2]): "two", tuple(LABELS): "3"})
    with stack.client() as client:
        before = option_calls(client)
        result = assess(client, {"progress": True})
        after = option_calls(client)
    assert result["status"] == "done" and result["progress"] == [1, None, 3] and result["score"] == 3
    asked = sorted(len(summaries_in(c.body)) for c in score_calls(fake_vlm))
    assert asked == [1, 2, 3]
    assert after["progress"] - before.get("progress", 0) == 2


def test_influence_leaves_each_segment_out(stack, fake_vlm):
    fake_vlm.stage2_reply = by_summaries(
        {
            tuple(LABELS): "3",
            (LABELS[1], LABELS[2]): "1",
            (LABELS[0], LABELS[2]): "3",
            (LABELS[0], LABELS[1]): "no idea",
        }
    )
    with stack.client() as client:
        result = assess(client, {"influence": True})
    assert result["status"] == "done" and result["score"] == 3
    assert result["influence"] == [2, 0, None]
    assert len(score_calls(fake_vlm)) == 4


def test_all_options_together_run_in_parallel(stack, fake_vlm):
    fake_vlm.stage2_latency_s = 0.3
    fake_vlm.sample_reply = lambda body, i: "3" if len(summaries_in(body)) == 3 else str(len(summaries_in(body)))
    options = {"samples": 3, "distribution": True, "progress": True, "explain": True, "influence": True}
    with stack.client() as client:
        began = time.monotonic()
        result = assess(client, options)
        took = time.monotonic() - began
    assert result["status"] == "done" and result["score"] == 3 and result["votes"] == [3, 3, 3]
    assert result["progress"] == [1, 2, 3] and result["influence"] == [1, 1, 1]
    assert result["localisation"]["valid"] and result["expected_score"] is not None
    assert len(fake_vlm.stage_calls(2)) == 1 + 2 + 1 + 3  # samples+distribution, 2 prefixes, explain, 3 left out
    assert took < 7 * 0.3  # one after another the 7 Stage-2 calls alone would take 2.1 s


def test_option_out_of_range_is_a_422_naming_it(stack, fake_vlm):
    with stack.client() as client:
        r = client.post("/assess/stream", json={"instruction": "go", "options": {"samples": 17}})
        assert r.status_code == 422 and "options.samples" in r.json()["detail"]
        r = client.post("/assess/stream", json={"instruction": "go", "options": {"samples": 0}})
        assert r.status_code == 422 and "options.samples" in r.json()["detail"]


def test_stream_progress_grows_as_segments_complete(stack, fake_vlm):
    fake_vlm.stage2_reply = lambda body: str(min(3, len(summaries_in(body))))
    frames, actions = make_frames(14), action_names(13)  # F = 4: segments 0-3, 3-6, 6-9, 9-12, 12-13
    with stack.client() as client:
        r = client.post(
            "/assess/stream", json={"instruction": "go", "options": {"segment_length": 4, "progress": True}}
        )
        assert r.status_code == 201, r.text
        aid = r.json()["id"]

        def append(lo, hi):  # frames lo..hi-1, with the actions that led to them (the first: I_0 too)
            files = [("frames", (f"{i}.png", png_bytes(frames[i]), "image/png")) for i in range(lo, hi)]
            data = {"actions": json.dumps(actions[max(lo - 1, 0) : hi - 1])}
            assert client.post(f"/assess/{aid}/steps", files=files, data=data).status_code == 200

        def progress_while_open(want: int) -> list:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                state = client.get(f"/assess/{aid}").json()
                assert state["status"] == "open"
                if len(state["progress"] or []) >= want:
                    return state["progress"]
                time.sleep(0.05)
            raise AssertionError(f"progress never reached {want} entries: {state['progress']}")

        append(0, 5)  # frames 0-4: segment 0-3 is complete
        assert progress_while_open(1) == [1]
        append(5, 11)  # frames 5-10: segments 3-6 and 6-9 too
        assert progress_while_open(3) == [1, 2, 3]
        append(11, 14)
        assert client.post(f"/assess/{aid}/close").status_code == 202
        result = client.get(f"/assess/{aid}", params={"wait": 60}).json()
    assert result["status"] == "done" and result["score"] == 3
    assert result["progress"] == [1, 2, 3, 3, 3] and len(result["segments"]) == 5
    asked = sorted(len(summaries_in(c.body)) for c in fake_vlm.stage_calls(2))
    assert asked == [1, 2, 3, 4, 5]  # each prefix asked once, by Stage 1 or by Stage 2


def test_progress_takes_over_a_lapsed_claim_and_reuses_a_stored_prefix(stack, fake_vlm):
    """A prefix claimed by a worker that died is scored once its lease lapses; one already stored
    (an earlier run of the job) is not asked again."""
    from redis import Redis

    from alva import records
    from alva.store import Keys

    fake_vlm.stage1_latency_s = 1.5  # time to plant the record before Stage 2 starts
    fake_vlm.stage2_reply = lambda body: str(len(summaries_in(body)))
    keys, redis = Keys(stack.prefix), Redis.from_url(stack.env["ALVA_REDIS_URL"])
    images, actions = make_frames(NUM_FRAMES), action_names(NUM_FRAMES - 1)
    with stack.client() as client:
        npz = npz_bytes(images, actions, "pick up the ball")
        r = client.post("/assess", files={"trajectory": ("t.npz", npz)}, data={"options": '{"progress": true}'})
        aid = r.json()["id"]
        redis.set(keys.progress_claim(aid, 1), "a-dead-worker", ex=3)
        records.store_prefix_score(redis, keys, aid, 2, {"score": 0, "response": "0"}, 60)
        began = time.monotonic()
        result = client.get(f"/assess/{aid}", params={"wait": 60}).json()
        waited = time.monotonic() - began
    redis.close()
    assert result["status"] == "done" and result["progress"] == [1, 0, 3]  # prefix 2: the stored entry
    assert sorted(len(summaries_in(c.body)) for c in fake_vlm.stage_calls(2)) == [1, 3]
    assert waited >= 2.5  # Stage 2 waited for the claim to lapse instead of asking twice

"""The pure rules of the Stage-2 options (votes, distribution, explain answers), and the providers'
`sample` (n answers, log-probabilities) against the fake VLM over HTTP and the mock."""

from __future__ import annotations

import math

import pytest

from alva.testing.fakevlm import FakeVLM
from worker.stage2_options import (
    agreement,
    digit_distribution,
    expected_score,
    majority,
    parse_segment,
    requested,
)
from worker.vlm.mock import MockVLM
from worker.vlm.openai import OpenAIVLM, first_token_logprobs


@pytest.mark.parametrize(
    ("votes", "score"),
    [
        ([3], 3),
        ([None], None),
        ([None, None, None], None),
        ([2, 3], 2),  # a tie: the lower
        ([3, 3, 1, 1, 0], 1),
        ([0, None, None], 0),  # one valid vote is enough; an invalid one is never a 0
        ([None, 3, 3, 2], 3),
    ],
)
def test_majority(votes, score):
    assert majority(votes) == score


def test_agreement_counts_invalid_votes_in_k():
    assert agreement([3, 3, None, 2], 3) == 0.5
    assert agreement([None, None], None) is None
    assert agreement([1], 1) == 1.0


def test_digit_distribution_renormalises_and_merges_tokens():
    table = {"2": math.log(0.3), " 2": math.log(0.1), "3": math.log(0.4), "The": math.log(0.2)}
    got = digit_distribution(table)
    assert got == pytest.approx({"0": 0.0, "1": 0.0, "2": 0.5, "3": 0.5})
    assert expected_score(got) == pytest.approx(2.5)
    assert digit_distribution({"Score": -0.1, "4": -1.0}) is None
    assert sum(digit_distribution({"0": -1.0, "1": -2.0, "2": -3.0, "3": -4.0}).values()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("answer", "expected"),
    [
        ("1", (0, True)),
        (" 3\n", (2, True)),
        ("none", (None, True)),
        ("2.", (None, False)),
        ("0", (None, False)),
        ("4", (None, False)),
        ("02", (None, False)),
        ("None", (None, False)),
        ("segment 2", (None, False)),
        ("", (None, False)),
    ],
)
def test_parse_segment_is_strict(answer, expected):
    assert parse_segment(answer, 3) == expected


def test_requested():
    assert not requested({"use_actions": True})
    assert not requested({"samples": 1, "distribution": False})
    assert requested({"samples": 2}) and requested({"explain": True})


def test_first_token_logprobs_reads_the_protocol():
    choice = {
        "logprobs": {"content": [{"token": "3", "logprob": -0.1, "top_logprobs": [{"token": "3", "logprob": -0.1}]}]}
    }
    assert first_token_logprobs(choice) == {"3": -0.1}
    assert first_token_logprobs({"logprobs": None}) is None
    assert first_token_logprobs({}) is None


@pytest.fixture
def fake():
    server = FakeVLM().start()
    yield server
    server.stop()


def provider(fake):
    return OpenAIVLM(fake.base_url, "fake-vlm", timeout_s=5, max_attempts=2, backoff_s=0.01)


def test_openai_sample_one_request_with_n_and_logprobs(fake):
    fake.sample_reply = lambda body, i: str(i)
    answers = provider(fake).sample("score it", [], 4, n=3, logprobs=True)
    assert [a.text for a in answers] == ["0", "1", "2"]
    assert all(a.top_logprobs and "0" in a.top_logprobs for a in answers)
    (body,) = fake.requests
    assert body["n"] == 3 and body["logprobs"] is True and body["top_logprobs"] >= 4


def test_openai_sample_without_n_for_one(fake):
    answers = provider(fake).sample("score it", [], 4, n=1, logprobs=False)
    assert [a.text for a in answers] == ["3"] and answers[0].top_logprobs is None
    assert "n" not in fake.requests[0] and "logprobs" not in fake.requests[0]


def test_openai_sample_falls_back_when_n_is_refused(fake):
    fake.accept_n = False
    answers = provider(fake).sample("score it", [], 4, n=3, logprobs=False)
    assert len(answers) == 3 and [b.get("n") for b in fake.requests] == [3, None, None, None]


def test_openai_sample_fills_up_fewer_choices(fake):
    fake.max_choices = 1
    answers = provider(fake).sample("score it", [], 4, n=3, logprobs=False)
    assert len(answers) == 3 and [b.get("n") for b in fake.requests] == [3, None, None]


def test_openai_sample_without_logprobs_says_why(fake):
    fake.return_logprobs = False
    (answer,) = provider(fake).sample("score it", [], 4, n=1, logprobs=True)
    assert answer.top_logprobs is None and "no log-probabilities" in answer.logprobs_error
    fake.return_logprobs, fake.refuse_logprobs = True, True
    (answer,) = provider(fake).sample("score it", [], 4, n=1, logprobs=True)
    assert answer.text == "3" and answer.top_logprobs is None and "refused" in answer.logprobs_error
    assert "logprobs" not in fake.requests[-1]


def test_openai_other_400_is_not_mistaken_for_n(fake):
    fake.fail_next(1, status=400)
    with pytest.raises(Exception, match="HTTP 400"):
        provider(fake).sample("score it", [], 4, n=2, logprobs=False)


def test_mock_sample_is_repeatable_and_says_it_has_no_logprobs():
    vlm = MockVLM()
    first = vlm.sample("score it", [], 4, n=4, logprobs=True)
    assert [a.text for a in first] == [a.text for a in vlm.sample("score it", [], 4, n=4, logprobs=True)]
    assert first[0].text == vlm.complete("score it", [], 4)
    assert all(a.text in "0123" and a.top_logprobs is None and "mock" in a.logprobs_error for a in first)

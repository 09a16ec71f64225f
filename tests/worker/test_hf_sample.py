"""The `hf` provider's `sample` (n sequences, the first token's log-probabilities) on a tiny random
Idefics3 built offline in the test: what the Stage-2 options `samples` and `distribution` ask of it."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from tiny_idefics3 import build_tiny_idefics3  # noqa: E402

from alva.settings import Settings  # noqa: E402
from worker.vlm import make_vlm  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def vlm(tmp_path_factory):
    return make_vlm(Settings(vlm_provider="hf", vlm_model=str(build_tiny_idefics3(tmp_path_factory.mktemp("tiny")))))


def test_n_sequences_with_first_token_logprobs(vlm):
    answers = vlm.sample("Summaries: the agent picked up the ball. Score 0-3?", [], 3, n=3, logprobs=True)
    assert len(answers) == 3 and all(isinstance(a.text, str) for a in answers)
    table = answers[0].top_logprobs
    assert table and len(table) <= 5 and all(lp <= 0 for lp in table.values())
    assert sum(math.exp(lp) for lp in table.values()) <= 1.0 + 1e-4  # top-5 of one softmax
    assert all(a.top_logprobs == table for a in answers)  # the first token's distribution: the prompt's alone


def test_without_logprobs(vlm):
    (answer,) = vlm.sample("Score?", [], 2, n=1, logprobs=False)
    assert answer.top_logprobs is None and answer.logprobs_error is None

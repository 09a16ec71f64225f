"""The strict Stage-2 rule: a score only when the whole stripped answer is one of 0, 1, 2, 3."""

from __future__ import annotations

VALID_SCORES = {"0": 0, "1": 1, "2": 2, "3": 3}


def parse_score(response: str) -> int | None:
    """The score, or None for an invalid evaluator output (never turned into a 0)."""
    return VALID_SCORES.get(response.strip())

"""Fixtures of the evaluation tests (only fixtures: shared helpers are in eval_helpers.py)."""

from __future__ import annotations

import pytest

from alva.testing import Stack, base_env, start_stack


@pytest.fixture(scope="module")
def eval_stack(redis_url, fake_vlm_server) -> Stack:
    """One API + two workers on the fake VLM for a whole test module (starting one costs seconds)."""
    with start_stack(base_env(redis_url, fake_vlm_server), workers=2) as stack:
        yield stack

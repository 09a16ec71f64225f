"""How an assessment becomes the rewards of an episode's transitions (`--reward`).

- `terminal` (the paper's, the default): every transition gets 0 except the last, which gets
  the assessment's `score` and is terminal.
- `expected`: the same placement, with the service's `expected_score` (the probability-weighted
  mean of the digits 0-3, from Stage 2's log-probabilities; sent as `distribution: true`) in
  place of `score`. A result without it (the provider returned no log-probabilities:
  `distribution: null`, `distribution_error`) gives **no reward**: the episode is counted as
  failed and not stored. The sampled `score` is never put in its place, so a run never mixes
  the two kinds of reward.
- `progress` (beyond the paper): the service also scores each prefix of the summaries
  (`progress: true`: entry k is the score of segments 1..k+1). The increase of that progress
  score is placed at the last step of each segment: the transition whose next frame is the
  segment's `frame_end`. The level before the first segment is 0 and the last level is the
  assessment's `score` (the full score, which the last entry of `progress` also holds), so the
  rewards of an episode add up to its `score`, as under `terminal`. A decrease is a negative
  reward.

Strict rule (an invalid VLM answer is never a 0): a `null` entry of `progress` (that prefix's
answer was invalid) is never read as 0. It sets no level: the increase since the last valid
level is placed at the next segment whose entry is valid (at the latest, the last segment,
whose level is `score`). An episode whose entries are all `null` therefore gets exactly the
terminal reward. A `progress` that is missing or whose length is not the number of segments is
a malformed result: the episode is counted as failed, not stored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

REWARD_MODES = ("terminal", "expected", "progress")


@dataclass
class Reward:
    """What the trainer stores for one assessed episode, or why it cannot (`reward` None)."""

    reward: float | None  # the terminal level (score or expected_score); None: nothing to store
    detail: str | None = None  # why there is no reward
    progress: list[int | None] | None = None  # mode progress: the per-prefix scores
    segment_ends: list[int] | None = None  # mode progress: each segment's frame_end


def service_options(mode: str, samples: int | None) -> dict:
    """The assessment options a reward mode (and `--samples`) needs from the service."""
    if mode not in REWARD_MODES:
        raise ValueError(f"reward must be one of {', '.join(REWARD_MODES)}, not {mode!r}")
    options: dict = {}
    if samples is not None:
        options["samples"] = samples
    if mode == "expected":
        options["distribution"] = True
    elif mode == "progress":
        options["progress"] = True
    return options


def reward_from_result(body: dict, mode: str) -> Reward:
    """The reward of a `done` assessment (GET /assess/{id}'s body) under `mode`."""
    if mode == "terminal":
        return Reward(float(body["score"]))
    if mode == "expected":
        expected = body.get("expected_score")
        if expected is None:
            why = body.get("distribution_error") or "the result has no expected_score"
            return Reward(None, f"--reward expected: no expected_score ({why})")
        return Reward(float(expected))
    if mode == "progress":
        progress = body.get("progress")
        segments = body.get("segments") or []
        if progress is None:
            return Reward(None, "--reward progress: the result has no progress (is the service older than the option?)")
        if len(progress) != len(segments):
            return Reward(None, f"--reward progress: {len(progress)} progress entries for {len(segments)} segments")
        ends = [int(s["frame_end"]) for s in segments]
        return Reward(float(body["score"]), progress=list(progress), segment_ends=ends)
    raise ValueError(f"reward must be one of {', '.join(REWARD_MODES)}, not {mode!r}")


def terminal_rewards(num_actions: int, final: float) -> np.ndarray:
    """The paper's placement: 0 everywhere, `final` on the last transition."""
    rewards = np.zeros(num_actions, np.float32)
    rewards[-1] = final
    return rewards


def progress_rewards(
    num_actions: int, final: float, progress: Sequence[int | None], segment_ends: Sequence[int]
) -> np.ndarray:
    """The increase of the progress score at each segment's last step (module docstring).

    `segment_ends[k]` is segment k's last frame; its last step is transition `segment_ends[k] - 1`.
    The last level is `final`; `None` entries set no level (never a 0).
    """
    if len(progress) != len(segment_ends) or not segment_ends:
        raise ValueError(f"{len(progress)} progress entries for {len(segment_ends)} segments")
    if segment_ends[-1] != num_actions:
        raise ValueError(f"the last segment ends at frame {segment_ends[-1]}, the episode at {num_actions}")
    rewards = np.zeros(num_actions, np.float32)
    level = 0.0
    last = len(segment_ends) - 1
    for k, end in enumerate(segment_ends):
        value = final if k == last else progress[k]
        if value is None:  # an invalid prefix answer: no level here, its increase moves on
            continue
        rewards[end - 1] += float(value) - level
        level = float(value)
    return rewards


def step_rewards(num_actions: int, reward: Reward) -> np.ndarray:
    """The per-transition rewards of an episode of `num_actions` steps."""
    if reward.reward is None:
        raise ValueError(f"no reward to place: {reward.detail}")
    if reward.progress is not None and reward.segment_ends is not None:
        return progress_rewards(num_actions, reward.reward, reward.progress, reward.segment_ends)
    return terminal_rewards(num_actions, reward.reward)

"""End to end: `--reward progress|expected` and `--samples` through the real stack (API, RQ
workers, Redis, the fake OpenAI-compatible VLM answering prefixes, `n` and log-probabilities)."""

from __future__ import annotations

import numpy as np
from test_train_alva_e2e import SMALL

from alva.testing.fakevlm import summaries_in
from trainer.config import build_config
from trainer.loop import Trainer

# 16-step episodes in segments of 6 frames: frames 0-5, 5-10, 10-15, 15-16, last steps 4, 9, 14, 15
REWARD_SETTINGS = [s for s in SMALL if not s.startswith(("env_kwargs", "segment_length"))]
REWARD_SETTINGS += ['env_kwargs={"max_steps": 16}', "segment_length=6"]
LAST_STEPS = {4, 9, 14}


def run(tmp_path, name, *settings, steps=64, **explicit):
    cfg = build_config(None, REWARD_SETTINGS + list(settings), evaluator="alva", total_env_steps=steps, **explicit)
    trainer = Trainer(cfg, run_dir=tmp_path / name)
    try:
        out = trainer.run()
    finally:
        trainer.close()
    return trainer, out


def test_progress_rewards_sit_at_each_segments_last_step_and_a_null_is_never_a_zero(alva_stack, fake_vlm, tmp_path):
    stack = alva_stack(workers=2)

    def stage2(body):  # a prefix of k summaries scores min(k, 3); the prefix of 2 is invalid
        k = len(summaries_in(body))
        return "maybe" if k == 2 else str(min(k, 3))

    fake_vlm.stage2_reply = stage2
    trainer, out = run(tmp_path, "progress", reward="progress", workspace="KeyUnlock", service_url=stack.url)
    assert out["reward"] == "progress" and out["failed"] == 0
    buf = trainer.buffer
    full = [e for e in range(buf.num_episodes) if len(buf.episode_rewards(e)) == 16]
    assert full, "no episode ran to the step limit"
    for e in full:  # K = 4: progress [1, null, 3, 3] and score 3
        rewards = buf.episode_rewards(e)
        placed = {int(i): float(rewards[i]) for i in np.flatnonzero(rewards)}
        # +1 after segment 1; segment 2's null sets no level (a 0 would have given -1 here and +3
        # after segment 3); +2 after segment 3; nothing after segment 4 (3 -> 3)
        assert placed == {4: 1.0, 14: 2.0}, placed
        assert set(placed) <= LAST_STEPS and rewards.sum() == 3.0
    # one prefix call per segment but the last, beside the full Stage-2 call
    assert any(len(summaries_in(c.body)) == 1 for c in fake_vlm.stage_calls(2))


def test_expected_score_is_the_terminal_reward_and_no_logprobs_stores_nothing(alva_stack, fake_vlm, tmp_path):
    stack = alva_stack(workers=2)
    fake_vlm.digit_probs = {"0": 0.1, "1": 0.1, "2": 0.2, "3": 0.6}  # expected 0.1 + 0.4 + 1.8 = 2.3
    trainer, out = run(tmp_path, "expected", reward="expected", workspace="GoToPickup", service_url=stack.url)
    buf = trainer.buffer
    assert out["stored"] == buf.num_episodes >= 3 and out["failed"] == 0
    for e in range(buf.num_episodes):
        rewards = buf.episode_rewards(e)
        assert abs(float(rewards[-1]) - 2.3) < 1e-4 and not rewards[:-1].any()
    assert all(c.body.get("logprobs") for c in fake_vlm.stage_calls(2))

    fake_vlm.return_logprobs = False  # the provider gives no log-probabilities: no reward, never the sample
    trainer, out = run(tmp_path, "no-logprobs", reward="expected", workspace="GoToPickup", service_url=stack.url)
    assert out["stored"] == 0 and out["failed"] == trainer.episodes >= 3
    assert trainer.evaluator.stats()["no_reward"] == out["failed"]


def test_samples_reach_the_vlm_and_the_majority_is_the_reward(alva_stack, fake_vlm, tmp_path):
    stack = alva_stack(workers=2)
    fake_vlm.sample_reply = ["2", "2", "3", "maybe", "2"]  # majority 2, agreement 3/5
    trainer, out = run(tmp_path, "samples", samples=5, workspace="GoToPickup", service_url=stack.url)
    buf = trainer.buffer
    assert out["samples"] == 5 and out["stored"] == buf.num_episodes >= 3
    assert set(buf.ep_reward.view().tolist()) == {2.0}
    assert trainer.evaluator.stats()["agreement_mean"] == 0.6
    assert all(c.body.get("n") == 5 for c in fake_vlm.stage_calls(2))

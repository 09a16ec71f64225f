"""`--reward terminal|expected|progress`, `--samples`, `--demos-per-task 0`: reward placement on
result dicts, the buffer, the options sent, the CLI's parsing and refusals."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from test_trainer_buffer import episode
from test_trainer_evaluators import episode as frames_episode
from test_trainer_evaluators import wait_results
from typer.testing import CliRunner

from trainer.buffer import ReplayBuffer
from trainer.cli import app
from trainer.config import build_config
from trainer.evaluators import AlvaEvaluator
from trainer.features import FeatureSpec, MissionTokenizer
from trainer.rewards import (
    Reward,
    progress_rewards,
    reward_from_result,
    service_options,
    step_rewards,
)

# 20 actions in segments of 10 frames: frames 0-9, 9-18, 18-20; last steps 8, 17, 19
ENDS = [9, 18, 20]


def done_body(**fields):
    body = {
        "status": "done",
        "score": 3,
        "segments": [{"index": k, "frame_start": max(0, e - 9), "frame_end": e} for k, e in enumerate(ENDS)],
    }
    return body | fields


def nonzero(rewards: np.ndarray) -> dict[int, float]:
    return {int(i): float(rewards[i]) for i in np.flatnonzero(rewards)}


def test_terminal_is_the_score_on_the_last_step():
    r = reward_from_result(done_body(score=2), "terminal")
    assert nonzero(step_rewards(20, r)) == {19: 2.0}


def test_progress_places_each_increase_at_its_segments_last_step():
    r = reward_from_result(done_body(progress=[1, 2, 3]), "progress")
    assert r.segment_ends == ENDS
    rewards = step_rewards(20, r)
    assert nonzero(rewards) == {8: 1.0, 17: 1.0, 19: 1.0}
    assert rewards.sum() == 3.0  # the return is the score, as under terminal


def test_progress_decreases_are_negative_rewards():
    assert nonzero(progress_rewards(20, 2.0, [3, 1, 2], ENDS)) == {8: 3.0, 17: -2.0, 19: 1.0}


def test_a_null_progress_entry_is_never_a_zero():
    # read as 0 it would give {8: 2, 17: -2, 19: 3}; a null sets no level, the increase moves on
    assert nonzero(progress_rewards(20, 3.0, [2, None, 3], ENDS)) == {8: 2.0, 19: 1.0}
    assert nonzero(progress_rewards(20, 3.0, [None, 2, 3], ENDS)) == {17: 2.0, 19: 1.0}
    # all null: exactly the terminal reward; the last level is always the assessment's score
    assert nonzero(progress_rewards(20, 1.0, [None, None, None], ENDS)) == {19: 1.0}


def test_progress_that_does_not_match_the_segments_stores_nothing():
    assert reward_from_result(done_body(progress=[1, 3]), "progress").reward is None
    missing = reward_from_result(done_body(), "progress")
    assert missing.reward is None and "no progress" in (missing.detail or "")
    with pytest.raises(ValueError, match="ends at frame"):
        progress_rewards(25, 3.0, [1, 2, 3], ENDS)  # the segments end before the episode does


def test_expected_uses_expected_score_and_never_falls_back_to_the_sample():
    r = reward_from_result(done_body(score=3, expected_score=2.25, distribution={"3": 0.5}), "expected")
    assert nonzero(step_rewards(20, r)) == {19: 2.25}
    none = reward_from_result(
        done_body(score=3, distribution=None, distribution_error="the provider returned no logprobs"), "expected"
    )
    assert none.reward is None and "no logprobs" in (none.detail or "")
    with pytest.raises(ValueError, match="no reward"):
        step_rewards(20, none)


def test_the_options_each_mode_sends():
    assert service_options("terminal", None) == {}
    assert service_options("terminal", 5) == {"samples": 5}
    assert service_options("expected", None) == {"distribution": True}
    assert service_options("progress", 3) == {"samples": 3, "progress": True}
    with pytest.raises(ValueError, match="terminal, expected, progress"):
        service_options("dense", None)


def test_the_buffer_stores_placed_rewards_and_the_return():
    spec = FeatureSpec("grid", (7, 7, 3), True)
    tok = MissionTokenizer()
    b = ReplayBuffer(spec, 6, tok.max_len, context_len=3)
    b.add(episode(0, 20), step_rewards(20, Reward(3.0, None, [1, None, 3], ENDS)), tok.encode("x"))
    assert nonzero(b.episode_rewards(0)) == {8: 1.0, 19: 2.0}
    assert b.ep_reward.view().tolist() == [3.0] and b.done.view()[-1] == 1.0 and b.done.view()[:-1].sum() == 0
    with pytest.raises(ValueError, match="rewards for 4 actions"):
        b.add(episode(1, 4), np.zeros(3, np.float32), tok.encode("x"))


class ScriptedResult:
    """POST: 202; GET: the final body `result` (plus the posted options, kept)."""

    def __init__(self, result: dict):
        self.result, self.options = result, []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        if request.method == "POST":
            body = request.read()
            self.options.append(json.loads(body.split(b'name="options"\r\n\r\n')[1].split(b"\r\n--")[0]))
            return httpx.Response(202, json={"id": "a1", "status": "queued"})
        return httpx.Response(200, json={"id": "a1"} | self.result)


def scripted_evaluator(result: dict, reward_mode: str, samples: int | None = None):
    service = ScriptedResult(result)
    ev = AlvaEvaluator(
        "http://alva.test",
        transport=httpx.MockTransport(service),
        options=service_options(reward_mode, samples),
        reward_mode=reward_mode,
        poll_wait_s=0,
        poll_interval_s=0.01,
        backoff_s=0.01,
    )
    return ev, service


def test_the_alva_evaluator_sends_the_options_and_returns_progress():
    ev, service = scripted_evaluator(done_body(progress=[1, None, 3], agreement=0.75), "progress", samples=4)
    ev.submit(frames_episode(0, T=20))
    res = wait_results(ev, 1)
    stats = ev.stats()
    ev.close()
    assert service.options[0]["progress"] is True and service.options[0]["samples"] == 4
    assert [(r.status, r.reward, r.progress, r.segment_ends) for r in res] == [("done", 3.0, [1, None, 3], ENDS)]
    assert stats["agreement_mean"] == 0.75


def test_the_alva_evaluator_counts_a_missing_expected_score_as_failed():
    body = done_body(distribution=None, expected_score=None, distribution_error="no logprobs from this provider")
    ev, service = scripted_evaluator(body, "expected")
    ev.submit(frames_episode(0, T=20))
    res = wait_results(ev, 1)
    stats = ev.stats()
    ev.close()
    assert service.options[0]["distribution"] is True
    assert [(r.status, r.reward) for r in res] == [("failed", None)] and "no logprobs" in (res[0].detail or "")
    assert stats["no_reward"] == 1


def test_config_fields_and_refusals():
    cfg = build_config(None, [], evaluator="alva", reward="progress", samples=5, demos_per_task=0)
    assert (cfg.reward, cfg.samples, cfg.demos_per_task) == ("progress", 5, 0)
    assert build_config(None, []).reward == "terminal" and build_config(None, []).samples is None
    with pytest.raises(ValueError, match="--evaluator alva"):
        build_config(None, [], evaluator="oracle", reward="expected")
    with pytest.raises(ValueError, match="--evaluator alva"):
        build_config(None, [], evaluator="clip", samples=3)
    with pytest.raises(ValueError, match="1 to 16"):
        build_config(None, [], evaluator="alva", samples=17)
    with pytest.raises(ValueError, match="demos_per_task must be an integer >= 0"):
        build_config(None, ["demos_per_task=-1"])


@pytest.mark.parametrize(
    "args, message",
    [
        (["--reward", "dense"], "reward must be one of terminal, expected, progress"),
        (["--evaluator", "oracle", "--reward", "progress"], "--evaluator alva"),
        (["--evaluator", "alva", "--samples", "0"], "1 to 16"),
        (["--demos-per-task", "-2"], "demos_per_task"),
    ],
)
def test_the_cli_refuses_bad_reward_settings_with_exit_2(args, message, tmp_path):
    res = CliRunner().invoke(app, [*args, "--run-dir", str(tmp_path / "r"), "--no-progress"])
    assert res.exit_code == 2 and message in res.output


def test_demonstration_free_learning_runs_and_is_reported(tmp_path):
    run = tmp_path / "no-demos"
    args = ["--evaluator", "oracle", "--workspace", "GoToPickup", "--steps", "96", "--demos-per-task", "0"]
    args += ["--run-dir", str(run), "--no-progress", "--set", "num_envs=4", "--set", "learning_starts=20"]
    args += ["--set", "iteration_env_steps=16", "--set", "update_period=1", "--set", "batch_size=16"]
    args += ["--set", 'env_kwargs={"max_steps": 12}', "--set", "eval_every_steps=1000"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["demonstration_free"] is True and out["demos_per_task"] == 0 and out["demo_episodes"] == 0
    assert out["stored"] >= 8 and out["updates"] >= 1  # it learned from its own episodes alone
    assert json.loads((run / "config.json").read_text())["demos_per_task"] == 0
    assert out["reward"] == "terminal" and set(out["time_breakdown_s"]) >= {"acting", "env_steps", "updates"}

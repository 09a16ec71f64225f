"""End to end: the trainer against a running ALVA stack (API + RQ workers + Redis).

The stack's workers use the `openai` provider pointed at the fake VLM of tests/conftest.py
(or the `mock` provider). Episodes are posted, polled, stored with the score as their last
reward; an invalid Stage-2 answer is skipped and counted.
"""

from __future__ import annotations

import csv
import itertools
import json
import threading

from typer.testing import CliRunner

from trainer.cli import app
from trainer.config import build_config
from trainer.loop import Trainer

SMALL = [
    "num_envs=2",
    "demos_per_task=0",
    "learning_starts=10",
    "iteration_env_steps=16",
    "update_period=1",
    "batch_size=16",
    "eval_every_steps=1000",
    "progress=false",
    'env_kwargs={"max_steps": 10}',
    "max_in_flight=4",
    "poll_wait_s=1",
    "final_drain_s=60",
    "segment_length=6",
    "cache=false",  # the fake VLM's summaries repeat, so cached answers would hide episodes from it
    "stagger_starts=false",  # every env from step 0: the episode counts below are whole numbers of episodes
]


def test_trainer_against_the_service_with_a_fake_vlm(alva_stack, fake_vlm, tmp_path):
    stack = alva_stack(workers=2)
    counter = itertools.count()
    lock = threading.Lock()

    def stage2(body):  # every other assessment gets an answer that is not one integer
        with lock:
            return "3" if next(counter) % 2 == 0 else "maybe"

    fake_vlm.stage2_reply = stage2
    cfg = build_config(None, SMALL, evaluator="alva", workspace="KeyUnlock", total_env_steps=60, service_url=stack.url)
    trainer = Trainer(cfg, run_dir=tmp_path / "alva-run")
    try:
        out = trainer.run()
    finally:
        trainer.close()

    episodes = trainer.episodes
    assert episodes >= 6
    assert trainer.evaluator.pending() == 0  # drained
    assert out["stored"] + out["invalid"] == episodes and out["failed"] == 0
    assert out["invalid"] >= 1 and out["stored"] >= 1
    # the stored ones carry the score as their last reward, every other reward 0
    buf = trainer.buffer
    assert buf.num_episodes == out["stored"]
    for e in range(buf.num_episodes):
        rewards = buf.episode_rewards(e)
        assert rewards[-1] == 3.0 and not rewards[:-1].any()
    assert set(buf.ep_reward.view().tolist()) == {3.0}
    # the VLM saw every posted episode: composites in Stage 1, one Stage-2 call per episode
    assert len(fake_vlm.stage_calls(2)) == episodes
    stage1 = fake_vlm.stage_calls(1)
    assert stage1 and all(c.images for c in stage1)
    assert any("then open the" in c.prompt for c in stage1)  # the mission went along
    assert any("RotateLeft" in c.prompt or "MoveAhead" in c.prompt or "Toggle" in c.prompt for c in stage1)
    with (tmp_path / "alva-run" / "metrics.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    assert int(last["invalid"]) == out["invalid"] and int(last["stored"]) == out["stored"]


def test_alva_train_cli_against_the_mock_provider(alva_stack, tmp_path):
    stack = alva_stack(workers=1, env={"ALVA_VLM_PROVIDER": "mock"})
    args = [
        "--evaluator",
        "alva",
        "--workspace",
        "GoToPickup",
        "--steps",
        "40",
        "--service-url",
        stack.url,
        "--run-dir",
        str(tmp_path / "mock-run"),
    ]
    for item in SMALL:
        args += ["--set", item]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["stored"] + out["invalid"] >= 4 and out["failed"] == 0


def test_wrong_api_key_exits_with_code_3(alva_stack, tmp_path):
    stack = alva_stack(workers=1, env={"ALVA_API_KEY": "right-key"})
    args = [
        "--evaluator",
        "alva",
        "--workspace",
        "GoToPickup",
        "--steps",
        "40",
        "--service-url",
        stack.url,
        "--api-key",
        "wrong-key",
        "--run-dir",
        str(tmp_path / "bad-key"),
    ]
    for item in SMALL:
        args += ["--set", item]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 3, res.output
    assert "API key" in res.output


def test_streamed_episodes_are_summarised_while_they_run(alva_stack, fake_vlm, tmp_path):
    stack = alva_stack(workers=2)
    cfg = build_config(
        None,
        SMALL + ["stream=true", 'env_kwargs={"max_steps": 16}'],
        evaluator="alva",
        workspace="GoToPickup",
        total_env_steps=64,
        service_url=stack.url,
    )
    trainer = Trainer(cfg, run_dir=tmp_path / "stream-run")
    try:
        out = trainer.run()
    finally:
        trainer.close()
    assert out["stored"] == trainer.episodes >= 4 and out["failed"] == 0
    stats = trainer.evaluator.stats()
    assert stats["streamed"] == trainer.episodes and stats["stream_fallbacks"] == 0
    for e in range(trainer.buffer.num_episodes):
        rewards = trainer.buffer.episode_rewards(e)
        assert rewards[-1] == 3.0 and not rewards[:-1].any()
    # every episode went through the streaming routes: one Stage-2 call each, composites in Stage 1
    assert len(fake_vlm.stage_calls(2)) == trainer.episodes
    assert all(c.images for c in fake_vlm.stage_calls(1))

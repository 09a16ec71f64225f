"""The four workspaces: registration, frames, action names, tasks, sub-tasks, the bot, limits."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from trainer.envs import ACTION_NAMES, ENV_IDS, TASK_SEEDS, WORKSPACES, BabyAIWorkspaceEnv, bot_solve


def test_four_workspaces_of_ten_tasks_registered_under_alva():
    assert sorted(ENV_IDS.values()) == sorted(
        ["alva/PickupPutNext-v0", "alva/OpenPickup-v0", "alva/KeyUnlock-v0", "alva/GoToPickup-v0"]
    )
    for name, env_id in ENV_IDS.items():
        assert env_id in gym.registry
        assert len(TASK_SEEDS[name]) == 10


@pytest.mark.parametrize("env_id", sorted(ENV_IDS.values()))
def test_observation_frame_and_action_names(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    assert obs["rgb"].shape == (224, 224, 3) and obs["rgb"].dtype == np.uint8
    assert obs["grid"].shape == (7, 7, 3)
    assert isinstance(obs["mission"], str) and ", then " in obs["mission"]
    assert env.get_wrapper_attr("action_names") == ACTION_NAMES
    assert ACTION_NAMES == ("RotateLeft", "RotateRight", "MoveAhead", "Pickup", "Put", "Toggle")
    assert env.action_space.n == len(ACTION_NAMES)
    assert info["subtasks_done"] == 0 and info["success"] is False and len(info["subtasks"]) == 2
    obs, *_ = env.step(0)
    assert obs["rgb"].shape == (224, 224, 3)
    env.close()


@pytest.mark.parametrize("workspace", list(WORKSPACES))
def test_bot_solves_every_task_through_both_subtasks_in_order(workspace):
    env = BabyAIWorkspaceEnv(workspace, render_rgb=False)
    missions = set()
    for task in range(10):
        obs, info = env.reset(options={"task": task})
        missions.add((obs["mission"], obs["grid"].tobytes()))
        assert obs["mission"] == info["subtasks"][0] + ", then " + info["subtasks"][1]
        bot = env.bot()
        done_seq, taken, finished = [0], None, False
        for _ in range(env.max_steps):
            action = bot.replan(taken)
            obs, reward, term, trunc, info = env.step(action)
            taken = action
            done_seq.append(info["subtasks_done"])
            if term or trunc:
                finished = term
                break
        assert finished and info["success"] and reward == 1.0, (workspace, task)
        assert info["subtasks_done"] == 2
        # sub-task 1 comes first, on its own, strictly before the episode ends
        assert done_seq == sorted(done_seq)
        assert 1 in done_seq[:-1], (workspace, task, done_seq)
        assert len(done_seq) - 1 <= env.max_steps // 2
    assert len(missions) == 10  # ten distinct tasks


@pytest.mark.parametrize("workspace", list(WORKSPACES))
def test_a_task_is_a_fixed_layout_and_mission(workspace):
    env = BabyAIWorkspaceEnv(workspace, render_rgb=False)
    a, _ = env.reset(options={"task": 3})
    env.step(2)
    b, _ = env.reset(seed=123, options={"task": 3})
    assert a["mission"] == b["mission"] and np.array_equal(a["grid"], b["grid"])
    pose = (tuple(env.level.agent_pos), env.level.agent_dir, env.level.grid.encode().tobytes())
    other = BabyAIWorkspaceEnv(workspace, render_rgb=False)
    other.reset(options={"task": 3})
    assert pose == (tuple(other.level.agent_pos), other.level.agent_dir, other.level.grid.encode().tobytes())


def test_step_limit_truncates_without_success():
    env = BabyAIWorkspaceEnv("KeyUnlock", render_rgb=False, max_steps=12)
    env.reset(options={"task": 0})
    for _ in range(12):
        _, _, term, trunc, info = env.step(0)  # turning in place never finishes anything
    assert trunc and not term and not info["success"] and info["subtasks_done"] == 0


def test_second_subtask_before_the_first_does_not_count():
    # GoToPickup: pick up B without having gone to A first: nothing is done, and it stays so.
    env = BabyAIWorkspaceEnv("GoToPickup", render_rgb=False)
    env.reset(options={"task": 1})
    level = env.level
    target = level.instrs.instr_b.desc.obj_set[0]
    bx, by = target.cur_pos
    for d, (dx, dy) in enumerate([(1, 0), (0, 1), (-1, 0), (0, -1)]):
        x, y = bx - dx, by - dy  # stand here, facing direction d, to face the target
        if level.grid.get(x, y) is None:
            level.agent_pos, level.agent_dir = (x, y), d
            break
    assert tuple(level.front_pos) == (bx, by)
    _, _, term, _, info = env.step(ACTION_NAMES.index("Pickup"))
    assert level.carrying is target
    assert info["subtasks_done"] == 0 and not info["success"] and not term


def test_bot_demo_with_noise_still_records_consistent_episode():
    env = BabyAIWorkspaceEnv("PickupPutNext", render_rgb=True)
    run = bot_solve(env, 2, noise=0.2, rng=np.random.default_rng(1))
    assert len(run["obs"]) == len(run["actions"]) + 1
    assert all(o["rgb"].shape == (224, 224, 3) for o in run["obs"])

"""Four BabyAI workspaces of ten fixed two-step tasks, registered as gymnasium envs `alva/...`.

The protocol of the paper (four ALFRED floor plans, ten two-step tasks each, success only when
both sub-tasks are done, egocentric RGB frames for the evaluator) rebuilt on BabyAI:

| id | mission pattern | rooms |
|---|---|---|
| `alva/PickupPutNext-v0` | pick up the A, then put the A next to the B | one room |
| `alva/OpenPickup-v0` | open the C door, then pick up the A | two rooms, closed door |
| `alva/KeyUnlock-v0` | pick up the C key, then open the C door | two rooms, locked door |
| `alva/GoToPickup-v0` | go to the A, then pick up the B | one room |

A *task* is a fixed layout and mission: the level generator run with one fixed seed from
`TASK_SEEDS`, so reset() with the same task always gives the same grid, agent pose and mission.
The sub-tasks are BabyAI's own verifiers (`BeforeInstr(a, b)`: b only counts once a is done),
which the oracle evaluator and the `info` dict read; the BabyAI bot solves every task.

Observation (a dict): `rgb` the egocentric 224x224 RGB frame (what the evaluator sees; left out
when the env is made with `render_rgb=False`, which the oracle trainer does to save time),
`mission` the instruction, `grid` minigrid's 7x7x3 egocentric symbolic encoding and
`direction` the agent's heading (the compact observation the policy uses).
"""

from __future__ import annotations

import contextlib
import io
import string
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from minigrid.core.world_object import WorldObj
from minigrid.envs.babyai.core.roomgrid_level import RoomGridLevel
from minigrid.envs.babyai.core.verifier import (
    BeforeInstr,
    GoToInstr,
    ObjDesc,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
    pos_next_to,
)

# Readable action names, close to ALFRED's; index i is minigrid's action i. minigrid's `done`
# (a no-op in BabyAI) is left out: an episode ends on success or at the step limit.
ACTION_NAMES: tuple[str, ...] = ("RotateLeft", "RotateRight", "MoveAhead", "Pickup", "Put", "Toggle")


@dataclass(frozen=True)
class WorkspaceSpec:
    name: str
    kind: str
    room_size: int
    num_cols: int
    num_objs: int
    max_steps: int
    description: str


WORKSPACES: dict[str, WorkspaceSpec] = {
    spec.name: spec
    for spec in (
        WorkspaceSpec(
            "PickupPutNext", "pickup_putnext", 7, 1, 4, 48, "pick up the A, then put the A next to the B (one room)"
        ),
        WorkspaceSpec(
            "OpenPickup", "open_pickup", 6, 2, 2, 48, "open the C door, then pick up the A behind it (two rooms)"
        ),
        WorkspaceSpec(
            "KeyUnlock", "key_unlock", 6, 2, 2, 48, "pick up the C key, then open the locked C door (two rooms)"
        ),
        WorkspaceSpec("GoToPickup", "goto_pickup", 7, 1, 4, 48, "go to the A, then pick up the B (one room)"),
    )
}

# Ten fixed tasks per workspace: the level seeds. Chosen by `python -m trainer.envs --search`
# (the first seeds from 1000*k whose bot solution takes at most half the step limit).
TASK_SEEDS: dict[str, tuple[int, ...]] = {
    "PickupPutNext": (1000, 1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008, 1009),
    "OpenPickup": (2000, 2001, 2002, 2003, 2004, 2005, 2006, 2007, 2008, 2009),
    "KeyUnlock": (3000, 3001, 3002, 3003, 3004, 3005, 3006, 3007, 3008, 3009),
    "GoToPickup": (4000, 4001, 4002, 4003, 4004, 4005, 4006, 4007, 4008, 4009),
}

ENV_IDS: dict[str, str] = {name: f"alva/{name}-v0" for name in WORKSPACES}


def _desc(obj) -> ObjDesc:
    return ObjDesc(obj.type, obj.color)


class TwoStepLevel(RoomGridLevel):
    """A BabyAI level whose mission is `BeforeInstr(a, b)`: two ordered sub-tasks."""

    def __init__(self, spec: WorkspaceSpec, **kwargs):
        # not `self.spec`: gymnasium.Env.spec is the registry EnvSpec
        self.workspace = spec
        super().__init__(
            room_size=spec.room_size, num_rows=1, num_cols=spec.num_cols, max_steps=spec.max_steps, **kwargs
        )

    # BabyAI's level generator loops on rejection; we build valid layouts directly.
    def gen_mission(self):
        getattr(self, "_gen_" + self.workspace.kind)()

    def _objects(self, i: int, n: int, exclude: Iterable[tuple[str, str]] = frozenset(), kinds=("key", "ball", "box")):
        """n objects of distinct (type, color) in room (i, 0), none matching `exclude`."""
        objs: list[WorldObj] = []
        seen = set(exclude)
        while len(objs) < n:
            kind = self._rand_elem(list(kinds))
            color = self._rand_color()
            if (kind, color) in seen:
                continue
            seen.add((kind, color))
            obj, _ = self.add_object(i, 0, kind, color)
            objs.append(obj)
        return objs

    def _gen_pickup_putnext(self):
        objs = self._objects(0, self.workspace.num_objs)
        self.place_agent(0, 0)
        while True:
            a, b = self._rand_subset(objs, 2)
            if not pos_next_to(a.cur_pos, b.cur_pos):
                break
        self.instrs = BeforeInstr(PickupInstr(_desc(a)), PutNextInstr(_desc(a), _desc(b)))

    def _gen_goto_pickup(self):
        objs = self._objects(0, self.workspace.num_objs)
        self.place_agent(0, 0)
        a, b = self._rand_subset(objs, 2)
        self.instrs = BeforeInstr(GoToInstr(_desc(a)), PickupInstr(_desc(b)))

    def _gen_open_pickup(self):
        door, _ = self.add_door(0, 0, door_idx=0, locked=False)
        target = self._objects(1, 1, kinds=("key", "ball"))[0]
        self._objects(1, self.workspace.num_objs - 1, exclude={(target.type, target.color)})
        self._objects(0, self.workspace.num_objs, exclude={(target.type, target.color)})
        self.place_agent(0, 0)
        self.instrs = BeforeInstr(OpenInstr(_desc(door)), PickupInstr(_desc(target)))

    def _gen_key_unlock(self):
        door, _ = self.add_door(0, 0, door_idx=0, locked=True)
        key, _ = self.add_object(0, 0, "key", door.color)
        self._objects(0, self.workspace.num_objs - 1, exclude={("key", door.color)}, kinds=("ball", "box"))
        self._objects(1, self.workspace.num_objs, exclude={("key", door.color)})
        self.place_agent(0, 0)
        self.instrs = BeforeInstr(PickupInstr(_desc(key)), OpenInstr(_desc(door)))


class BabyAIWorkspaceEnv(gym.Env):
    """One workspace: ten fixed two-step tasks; `reset(options={"task": i})` picks one.

    Without a task option, reset uses the `task` given at construction, or else draws one of
    the ten uniformly from the env's seeded generator.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        workspace: str = "PickupPutNext",
        task: int | None = None,
        render_rgb: bool = True,
        max_steps: int | None = None,
        tile_size: int = 32,
        render_mode: str | None = "rgb_array",
    ):
        if workspace not in WORKSPACES:
            raise ValueError(f"unknown workspace {workspace!r}; one of {sorted(WORKSPACES)}")
        spec = WORKSPACES[workspace]
        if max_steps is not None:
            spec = WorkspaceSpec(**{**spec.__dict__, "max_steps": int(max_steps)})
        self.spec_ws = spec
        self.workspace = workspace
        self.task_seeds = TASK_SEEDS[workspace]
        self.num_tasks = len(self.task_seeds)
        self.fixed_task = task
        self.render_rgb = render_rgb
        self.tile_size = tile_size
        self.render_mode = render_mode
        self.action_names = ACTION_NAMES
        self.level = TwoStepLevel(spec)
        self.max_steps = spec.max_steps
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        obs_spaces: dict[str, spaces.Space] = {
            "mission": spaces.Text(max_length=256, charset=string.printable),
            "grid": spaces.Box(0, 255, (7, 7, 3), np.uint8),
            "direction": spaces.Discrete(4),
        }
        if render_rgb:
            side = 7 * tile_size
            obs_spaces["rgb"] = spaces.Box(0, 255, (side, side, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)
        self.task: int | None = None

    # -- helpers ----------------------------------------------------------------------------
    @property
    def mission(self) -> str:
        return self.level.mission

    def subtask_texts(self) -> list[str]:
        return list(self._subtask_texts)

    def subtasks_done(self) -> list[bool]:
        instrs = self.level.instrs
        a = instrs.a_done == "success"
        return [a, a and instrs.b_done == "success"]

    def frame(self) -> np.ndarray:
        """The egocentric RGB frame (224x224 with the default tile size)."""
        return self.level.get_pov_render(self.tile_size)

    def _obs(self, raw: dict) -> dict[str, Any]:
        obs = {
            "mission": self.level.mission,
            "grid": raw["image"].astype(np.uint8),
            "direction": int(raw["direction"]),
        }
        if self.render_rgb:
            obs["rgb"] = self.frame()
        return obs

    def _info(self) -> dict[str, Any]:
        done = self.subtasks_done()
        return {
            "task": self.task,
            "workspace": self.workspace,
            "subtasks": self.subtask_texts(),
            "subtasks_done": int(sum(done)),
            "success": bool(done[1]),
        }

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        task = (options or {}).get("task", self.fixed_task)
        if task is None:
            task = int(self.np_random.integers(self.num_tasks))
        if not 0 <= int(task) < self.num_tasks:
            raise ValueError(f"task must be in 0..{self.num_tasks - 1}, got {task}")
        self.task = int(task)
        with contextlib.redirect_stdout(io.StringIO()):  # minigrid prints on rejection sampling
            raw, _ = self.level.reset(seed=self.task_seeds[self.task])
        # surface() re-resolves the objects from the grid, so it is read once, here (mid-episode
        # a carried object is off the grid and the verifier's object set would be cleared).
        instrs = self.level.instrs
        self._subtask_texts = (instrs.instr_a.surface(self.level), instrs.instr_b.surface(self.level))
        return self._obs(raw), self._info()

    def step(self, action):
        raw, _, terminated, truncated, _ = self.level.step(int(action))
        info = self._info()
        reward = 1.0 if info["success"] else 0.0
        return self._obs(raw), reward, bool(terminated), bool(truncated and not terminated), info

    def render(self):
        return self.frame()

    def bot(self):
        """A fresh BabyAI bot for the current episode (call right after reset)."""
        from minigrid.utils.baby_ai_bot import BabyAIBot

        return BabyAIBot(self.level)


def register_envs() -> None:
    for name, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="trainer.envs:BabyAIWorkspaceEnv", kwargs={"workspace": name})


register_envs()


def bot_solve(
    env: BabyAIWorkspaceEnv,
    task: int,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
    render: bool | None = None,
):
    """Roll the BabyAI bot out on `task` (with probability `noise` a random action instead).

    Returns a dict with `obs` (list of observations, T+1), `actions` (T ints), `info` (final).
    """
    rng = rng or np.random.default_rng(0)
    obs, info = env.reset(options={"task": task})
    bot = env.bot()
    observations, actions = [obs], []
    taken = None
    terminated = truncated = False
    while not (terminated or truncated):
        suggested = bot.replan(taken)
        if noise > 0 and rng.random() < noise:
            action = int(rng.integers(len(ACTION_NAMES)))
        else:
            action = int(suggested)
        if action >= len(ACTION_NAMES):  # the bot says `done` before success: give up
            break
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        taken = action
    return {"obs": observations, "actions": actions, "info": info}


def _search(start: int, workspace: str, count: int = 10) -> list[int]:
    """Seeds (from `start`) of layouts the bot solves in at most half the step limit."""
    env = BabyAIWorkspaceEnv(workspace, render_rgb=False)
    found: list[int] = []
    seed = start
    while len(found) < count and seed < start + 1000:
        env.task_seeds = (seed,)
        env.num_tasks = 1
        try:
            run = bot_solve(env, 0)
            ok = run["info"]["success"] and len(run["actions"]) <= env.max_steps // 2
        except Exception:  # noqa: BLE001 - the bot fails on some layouts: skip them
            ok = False
        if ok:
            found.append(seed)
        seed += 1
    return found


if __name__ == "__main__":  # pragma: no cover
    import sys

    if "--search" in sys.argv:
        for k, name in enumerate(WORKSPACES, start=1):
            print(name, _search(1000 * k, name))
    else:
        for name in WORKSPACES:
            env = BabyAIWorkspaceEnv(name, render_rgb=False)
            for t in range(env.num_tasks):
                run = bot_solve(env, t)
                print(name, t, env.mission, "| bot steps", len(run["actions"]), run["info"]["success"])

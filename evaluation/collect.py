"""`alva eval collect`: labelled trajectories from the four BabyAI workspaces (trainer/envs.py).

Controllers of graded skill roll out on the workspaces' fixed tasks:

| controller | what it does |
|---|---|
| `bot` | the BabyAI bot (solves every task) |
| `bot-noise-P` | the bot, but with probability P each step a uniformly random action instead |
| `bot-first-subtask` | the bot until the first sub-task is done, then random actions |
| `random` | uniformly random actions (`bot-noise-1.00`) |

For every task, trajectories are kept until each outcome class (`success`: both sub-tasks done;
`partial`: the first only; `failure`: none) has `per_outcome` of them, trying the controllers
most likely to give the missing class first (in turn, starting from a different one on each
task, so every class mixes controllers of several skills), for at most `max_attempts` roll-outs per task.
Every roll-out is seeded from (seed, workspace, task, attempt), so a collection is reproducible.
The ground truth comes from BabyAI's own verifiers (`info["subtasks_done"]`, `info["success"]`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evaluation.dataset import write_index, write_trajectory
from evaluation.dataset import outcome as outcome_of

OUTCOMES = ("success", "partial", "failure")


@dataclass(frozen=True)
class Controller:
    name: str
    noise: float  # probability of a random action at each step
    first_subtask_only: bool = False  # random actions once the first sub-task is done

    @property
    def uses_bot(self) -> bool:
        return self.noise < 1.0


def bot_with_noise(p: float) -> Controller:
    if p <= 0:
        return Controller("bot", 0.0)
    if p >= 1:
        return Controller("random", 1.0)
    return Controller(f"bot-noise-{p:.2f}", float(p))


FIRST_SUBTASK = Controller("bot-first-subtask", 0.0, first_subtask_only=True)

# The controllers tried first for each missing outcome class.
PREFERRED: dict[str, list[Controller]] = {
    "success": [bot_with_noise(0.0), bot_with_noise(0.25), bot_with_noise(0.5)],
    "partial": [FIRST_SUBTASK, bot_with_noise(0.5), bot_with_noise(0.75)],
    "failure": [bot_with_noise(1.0), bot_with_noise(0.75)],
}


def _new_bot(env):
    try:
        return env.bot()
    except Exception:  # noqa: BLE001 - the bot cannot plan from some states: act randomly
        return None


def rollout(env, task: int, controller: Controller, rng: np.random.Generator) -> dict:
    """One episode of `controller` on `task`: frames (T+1 RGB), action names (T), final info."""
    from trainer.envs import ACTION_NAMES

    obs, info = env.reset(options={"task": task})
    frames, actions = [obs["rgb"]], []
    bot = _new_bot(env) if controller.uses_bot else None
    taken = None
    terminated = truncated = False
    while not (terminated or truncated):
        random_now = controller.first_subtask_only and info["subtasks_done"] >= 1
        suggested = None
        if controller.uses_bot and not random_now:
            if bot is None:
                bot, taken = _new_bot(env), None
            if bot is not None:
                try:
                    suggested = int(bot.replan(taken))
                except Exception:  # noqa: BLE001 - a confused bot: a random step, then a fresh bot
                    bot = None
        if random_now or suggested is None or suggested >= len(ACTION_NAMES) or rng.random() < controller.noise:
            action = int(rng.integers(len(ACTION_NAMES)))
        else:
            action = suggested
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs["rgb"])
        actions.append(ACTION_NAMES[action])
        taken = action
    return {"frames": np.stack(frames), "actions": actions, "info": info}


def _seed(seed: int, workspace_index: int, task: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, workspace_index, task, attempt]).generate_state(1)[0])


def collect(
    out: Path,
    workspaces: list[str],
    tasks_per_workspace: int = 3,
    per_outcome: int = 2,
    seed: int = 0,
    max_attempts: int = 40,
    max_steps: int | None = None,
    tile_size: int = 32,
    progress: bool = True,
    name: str | None = None,
) -> tuple[list[dict], list[str]]:
    """Write a data set to `out`; returns (index entries, warnings about unfilled classes)."""
    from tqdm import tqdm

    from trainer.envs import WORKSPACES, BabyAIWorkspaceEnv

    out = Path(out)
    for ws in workspaces:
        if ws not in WORKSPACES:
            raise ValueError(f"unknown workspace {ws!r}; one of {', '.join(WORKSPACES)}")
    entries: list[dict] = []
    warnings: list[str] = []
    jobs = [(ws, t) for ws in workspaces for t in range(tasks_per_workspace)]
    with tqdm(total=len(jobs) * per_outcome * len(OUTCOMES), unit="traj", desc="collect", disable=not progress) as bar:
        for ws in workspaces:
            env = BabyAIWorkspaceEnv(ws, max_steps=max_steps, tile_size=tile_size)
            if tasks_per_workspace > env.num_tasks:
                raise ValueError(f"{ws} has {env.num_tasks} tasks; asked for {tasks_per_workspace}")
            wi = list(WORKSPACES).index(ws)
            for task in range(tasks_per_workspace):
                need = {o: per_outcome for o in OUTCOMES}
                tries = {o: 0 for o in OUTCOMES}
                attempt = 0
                while any(need.values()) and attempt < max_attempts:
                    wanted = max(OUTCOMES, key=lambda o: (need[o], -tries[o]))
                    controllers = PREFERRED[wanted]
                    controller = controllers[(tries[wanted] + task) % len(controllers)]
                    tries[wanted] += 1
                    episode_seed = _seed(seed, wi, task, attempt)
                    run = rollout(env, task, controller, np.random.default_rng(episode_seed))
                    attempt += 1
                    info = run["info"]
                    label = {
                        "workspace": ws,
                        "task": task,
                        "subtasks_done": int(info["subtasks_done"]),
                        "num_subtasks": len(info["subtasks"]),
                        "success": bool(info["success"]),
                    }
                    got = outcome_of(label)
                    if need[got] <= 0:
                        continue
                    need[got] -= 1
                    tid = f"{ws}-t{task}-{got}-{per_outcome - need[got] - 1}"
                    rel = f"trajectories/{tid}.npz"
                    write_trajectory(out / rel, run["frames"], run["actions"], env.mission)
                    entries.append(
                        {
                            "id": tid,
                            "file": rel,
                            **label,
                            "instruction": env.mission,
                            "subtasks": list(info["subtasks"]),
                            "num_actions": len(run["actions"]),
                            "controller": controller.name,
                            "noise": controller.noise if not controller.first_subtask_only else None,
                            "seed": episode_seed,
                        }
                    )
                    bar.update(1)
                for o, n in need.items():
                    if n:
                        warnings.append(f"{ws} task {task}: {n} {o} trajectory(ies) missing after {max_attempts} roll-outs")
                        bar.update(n)
    info = {
        "name": name or out.name,
        "source": "alva eval collect (BabyAI workspaces of trainer/envs.py)",
        "scene": "gridworld",  # the prompts' options.scene for these trajectories (alva eval run reads it)
        "params": {
            "workspaces": workspaces,
            "tasks_per_workspace": tasks_per_workspace,
            "per_outcome": per_outcome,
            "seed": seed,
            "max_attempts": max_attempts,
            "max_steps": max_steps,
            "tile_size": tile_size,
        },
        "count": len(entries),
    }
    write_index(out, entries, info)
    if warnings:
        (out / "warnings.txt").write_text("\n".join(warnings) + "\n")
    return entries, warnings


def describe(entries: list[dict]) -> str:
    counts: dict[str, dict[str, int]] = {}
    for e in entries:
        counts.setdefault(e["workspace"], {o: 0 for o in OUTCOMES})[outcome_of(e)] += 1
    lines = [f"{'workspace':<16} {'success':>8} {'partial':>8} {'failure':>8}"]
    for ws, row in counts.items():
        lines.append(f"{ws:<16} {row['success']:>8} {row['partial']:>8} {row['failure']:>8}")
    return "\n".join(lines)


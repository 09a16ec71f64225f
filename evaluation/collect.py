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

Every trajectory that fails (not `success`) is also labelled with `deviation_step`, the first
action that leaves the expert's plan (`first_deviation`: the BabyAI bot replanned at every step),
the ground truth of the `explain` option. `--action-failure p` and `--occlusion p` degrade the
data (`rollout`, `occlude`), seeded, the index recording which steps failed and which frames
were covered.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from evaluation.dataset import outcome as outcome_of
from evaluation.dataset import write_index, write_trajectory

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


def rollout(
    env,
    task: int,
    controller: Controller,
    rng: np.random.Generator,
    action_failure: float = 0.0,
    failure_rng: np.random.Generator | None = None,
) -> dict:
    """One episode of `controller` on `task`: frames (T+1 RGB), action names (T), final info, and
    `failed_steps`, the steps whose action silently did nothing.

    With `action_failure` p, each chosen action fails with probability p (drawn from
    `failure_rng`, apart from `rng` so the controller's own draws are those of a clean roll-out):
    the env is not stepped, the frame repeats, and the log still names the intended action. The
    episode then ends at the env's step limit counted in logged actions.
    """
    from trainer.envs import ACTION_NAMES

    obs, info = env.reset(options={"task": task})
    frames, actions, failed = [obs["rgb"]], [], []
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
        actions.append(ACTION_NAMES[action])
        if action_failure > 0 and failure_rng is not None and failure_rng.random() < action_failure:
            failed.append(len(actions) - 1)
            frames.append(frames[-1].copy())
            taken = int(env.level.actions.done)  # for the bot: nothing happened
            truncated = len(actions) >= env.max_steps
            continue
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs["rgb"])
        taken = action
        truncated = truncated or len(actions) >= env.max_steps
    return {"frames": np.stack(frames), "actions": actions, "info": info, "failed_steps": failed}


def first_deviation(
    workspace: str,
    task: int,
    actions: list[str],
    failed_steps: Iterable[int] = (),
    max_steps: int | None = None,
) -> tuple[int | None, str]:
    """The first action of a logged trajectory that leaves the expert's plan: replay it on a fresh
    copy of the task, ask the BabyAI bot (replanned at every step from the current state, told
    what was executed) what it would do, and return the first step whose logged action differs,
    with a note. None with the reason when the expert was never left, or could not plan (a bot
    exception, or `done` before the end). Steps in `failed_steps` executed nothing; their logged
    action is still compared with the plan.
    """
    from trainer.envs import ACTION_NAMES, BabyAIWorkspaceEnv

    env = BabyAIWorkspaceEnv(workspace, render_rgb=False, max_steps=max_steps)
    env.reset(options={"task": task})
    expert = env.bot()
    failed = set(failed_steps)
    executed = None
    for t, name in enumerate(actions):
        try:
            plan = int(expert.replan(executed))
        except Exception as exc:  # noqa: BLE001 - the bot cannot plan from some states
            return None, f"the expert could not plan at step {t} ({type(exc).__name__})"
        if plan >= len(ACTION_NAMES):
            return None, f"the expert said done at step {t}"
        action = ACTION_NAMES.index(name)
        if action != plan:
            return t, f"step {t}: {name}, the expert's plan {ACTION_NAMES[plan]}"
        if t in failed:
            executed = int(env.level.actions.done)
            continue
        env.step(action)
        executed = action
    return None, "never left the expert's plan"


def occlude(frames: np.ndarray, p: float, rng: np.random.Generator) -> tuple[np.ndarray, list[list[int]]]:
    """Each frame, with probability p, gets a grey rectangle over one of its four quarters (drawn
    uniformly); returns the frames and [[frame index, quarter 0-3], ...] (quarters row-major:
    0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right)."""
    out = frames.copy()
    covered = []
    h, w = frames.shape[1] // 2, frames.shape[2] // 2
    for i in range(len(frames)):
        if rng.random() < p:
            q = int(rng.integers(4))
            r0, c0 = (q // 2) * h, (q % 2) * w
            out[i, r0 : r0 + h, c0 : c0 + w] = 128
            covered.append([i, q])
    return out, covered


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
    action_failure: float = 0.0,
    occlusion: float = 0.0,
) -> tuple[list[dict], list[str]]:
    """Write a data set to `out`; returns (index entries, warnings about unfilled classes).

    `action_failure` p: each action silently does nothing with probability p (`rollout`);
    `occlusion` p: each frame gets a grey quarter with probability p (`occlude`). Both are drawn
    from generators seeded by the episode's seed, apart from the controller's.
    """
    for what, value in (("action_failure", action_failure), ("occlusion", occlusion)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{what} must be a probability in [0, 1], got {value}")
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
                got, missing = _collect_task(
                    out, env, ws, wi, task, per_outcome, seed, max_attempts, bar, action_failure, occlusion
                )
                entries += got
                warnings += missing
    params = {
        "workspaces": workspaces,
        "tasks_per_workspace": tasks_per_workspace,
        "per_outcome": per_outcome,
        "seed": seed,
        "max_attempts": max_attempts,
        "max_steps": max_steps,
        "tile_size": tile_size,
        "action_failure": action_failure,
        "occlusion": occlusion,
    }
    _write_dataset(out, entries, warnings, name or out.name, params)
    return entries, warnings


def _collect_task(
    out: Path,
    env,
    ws: str,
    wi: int,
    task: int,
    per_outcome: int,
    seed: int,
    max_attempts: int,
    bar,
    action_failure: float = 0.0,
    occlusion: float = 0.0,
) -> tuple[list[dict], list[str]]:
    """Roll out controllers on one task until it has `per_outcome` trajectories of every outcome
    (or `max_attempts` roll-outs); writes them; returns (index entries, warnings)."""
    entries: list[dict] = []
    need = {o: per_outcome for o in OUTCOMES}
    tries = {o: 0 for o in OUTCOMES}
    attempt = 0
    while any(need.values()) and attempt < max_attempts:
        wanted = max(OUTCOMES, key=lambda o: (need[o], -tries[o]))
        controllers = PREFERRED[wanted]
        controller = controllers[(tries[wanted] + task) % len(controllers)]
        tries[wanted] += 1
        episode_seed = _seed(seed, wi, task, attempt)
        run = rollout(
            env,
            task,
            controller,
            np.random.default_rng(episode_seed),
            action_failure,
            np.random.default_rng([episode_seed, 1]),
        )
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
        frames, extra = run["frames"], {}
        if action_failure > 0:
            extra["failed_steps"] = run["failed_steps"]
        if occlusion > 0:
            frames, extra["occluded_frames"] = occlude(frames, occlusion, np.random.default_rng([episode_seed, 2]))
        if not label["success"]:
            step, note = first_deviation(ws, task, run["actions"], run["failed_steps"], env.max_steps)
            extra["deviation_step"], extra["deviation_note"] = step, note
        write_trajectory(out / rel, frames, run["actions"], env.mission)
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
                **extra,
            }
        )
        bar.update(1)
    warnings = []
    for o, n in need.items():
        if n:
            warnings.append(f"{ws} task {task}: {n} {o} trajectory(ies) missing after {max_attempts} roll-outs")
            bar.update(n)
    return entries, warnings


def _write_dataset(out: Path, entries: list[dict], warnings: list[str], name: str, params: dict) -> None:
    """The index (index.jsonl, dataset.json) of a collected data set, and its warnings.txt."""
    info = {
        "name": name,
        "source": "alva eval collect (BabyAI workspaces of trainer/envs.py)",
        "scene": "gridworld",  # the prompts' options.scene for these trajectories (alva eval run reads it)
        "params": params,
        "count": len(entries),
    }
    write_index(out, entries, info)
    if warnings:
        (out / "warnings.txt").write_text("\n".join(warnings) + "\n")


def describe(entries: list[dict]) -> str:
    counts: dict[str, dict[str, int]] = {}
    for e in entries:
        counts.setdefault(e["workspace"], {o: 0 for o in OUTCOMES})[outcome_of(e)] += 1
    lines = [f"{'workspace':<16} {'success':>8} {'partial':>8} {'failure':>8}"]
    for ws, row in counts.items():
        lines.append(f"{ws:<16} {row['success']:>8} {row['partial']:>8} {row['failure']:>8}")
    failing = [e for e in entries if not e["success"] and "deviation_step" in e]
    if failing:
        labelled = sum(e["deviation_step"] is not None for e in failing)
        lines.append(f"localisation labels: {labelled} of {len(failing)} failing trajectories left the expert's plan")
    return "\n".join(lines)


# --- the paper's data: controllers at different training stages ------------------------------


def find_policy_runs(paths: list[Path]) -> list[Path]:
    """Trainer run folders (config.json + snapshots/ or checkpoint.pt), given or anywhere below."""
    found: list[Path] = []
    for p in map(Path, paths):
        candidates = (
            [p]
            if (p / "config.json").is_file()
            else sorted(c.parent for c in p.rglob("config.json"))
            if p.is_dir()
            else []
        )
        runs = [c for c in candidates if (c / "snapshots").is_dir() or (c / "checkpoint.pt").is_file()]
        if not runs:
            raise ValueError(
                f"{p}: no trainer run folder here (config.json with snapshots/ or checkpoint.pt); "
                "train with `alva train --set snapshots=true` to keep the policy of every evaluation point"
            )
        found += runs
    return list(dict.fromkeys(found))


def policy_stages(run_dir: Path, max_stages: int | None = None) -> list[Path]:
    """The run's policy snapshots in training order (spread evenly when there are more than
    `max_stages`), or its last checkpoint when it kept none."""
    snaps = sorted((run_dir / "snapshots").glob("step_*.pt")) if (run_dir / "snapshots").is_dir() else []
    if not snaps:
        return [run_dir / "checkpoint.pt"]
    if max_stages and len(snaps) > max_stages:
        keep = np.unique(np.linspace(0, len(snaps) - 1, max_stages).round().astype(int))
        snaps = [snaps[i] for i in keep]
    return snaps


class Policy:
    """A trainer policy loaded from a snapshot or checkpoint, acting as it did in training."""

    def __init__(self, cfg, path: Path):
        import torch

        from trainer.features import FeatureSpec, MissionTokenizer

        state = torch.load(path, map_location="cpu", weights_only=False)
        self.path = path
        self.spec = FeatureSpec.from_dict(state["spec"])
        self.tokenizer = MissionTokenizer(cfg.mission_max_len, cfg.hash_buckets)
        self.cfg = cfg
        self.env_steps = int(
            state.get("counters", {}).get("env_steps") or (state.get("metrics") or {}).get("env_steps") or 0
        )
        self.success_rate = (state.get("metrics") or {}).get("success_rate")
        self.agent: Any = None  # an IQLAgent once bound to the env's action count
        self._state = state

    def bind(self, num_actions: int) -> None:
        from trainer.iql import IQLAgent

        self.agent = IQLAgent(self.spec, num_actions, self.tokenizer.size, self.cfg.iql())
        if "policy" in self._state:  # a snapshot keeps the policy only
            self.agent.policy.load_state_dict(self._state["policy"])
        else:  # checkpoint.pt: the whole agent
            self.agent.load_state_dict(self._state["agent"])
        self.agent.eval()


def rollout_policy(env, policy: Policy, task: int, seed: int, generator) -> dict:
    """One episode of the policy on `task`, actions sampled as in training (softmax / temperature)."""
    from trainer.loop import EpisodeRecorder, contexts

    obs, info = env.reset(seed=seed, options={"task": task})
    rec = EpisodeRecorder(policy.spec, keep_frames=True)
    rec.start(obs, info)
    names = list(env.get_wrapper_attr("action_names"))
    terminated = truncated = False
    while not (terminated or truncated):
        ctx = contexts([rec], policy.cfg.context_len, len(names), policy.tokenizer)
        action = int(policy.agent.act(ctx, temperature=policy.cfg.sample_temperature, generator=generator)[0])
        obs, _, terminated, truncated, info = env.step(action)
        rec.step(action, obs)
    return {
        "frames": np.stack(rec.frames),
        "actions": [names[a] for a in rec.actions],
        "info": info,
        "instruction": rec.mission,
    }


def collect_from_checkpoints(
    out: Path,
    run_dirs: list[Path],
    per_workspace: int = 500,
    seed: int = 0,
    max_stages: int | None = None,
    progress: bool = True,
    name: str | None = None,
    tasks: int | None = None,
) -> tuple[list[dict], list[str]]:
    """The paper's data (Section 4.3): trajectories of the policies a training run kept at several
    stages, about `per_workspace` per workspace, stages in turn, the first `tasks` tasks in turn
    (all ten by default): the outcomes come as they come (no balancing). Returns (index entries,
    warnings)."""
    import torch
    from tqdm import tqdm

    from trainer.config import config_from_dict
    from trainer.loop import make_envs

    out = Path(out)
    runs = find_policy_runs(run_dirs)
    by_workspace: dict[str, list[tuple[Any, Path]]] = {}
    for run in runs:
        cfg = config_from_dict(json.loads((run / "config.json").read_text()))
        for stage in policy_stages(run, max_stages):
            by_workspace.setdefault(cfg.workspace, []).append((cfg, stage))
    warnings = [
        f"{run}: no snapshots/, only its last checkpoint (one training stage); train with --set snapshots=true"
        for run in runs
        if not (run / "snapshots").is_dir()
    ]
    entries: list[dict] = []
    stages_info: dict[str, list[dict]] = {}
    with tqdm(total=per_workspace * len(by_workspace), unit="traj", desc="collect", disable=not progress) as bar:
        for wi, (ws, stages) in enumerate(sorted(by_workspace.items())):
            policies = [Policy(cfg, path) for cfg, path in stages]
            env = make_envs(stages[0][0], 1, render_rgb=True)[0]
            num_tasks = int(env.get_wrapper_attr("num_tasks"))
            if tasks is not None:
                if not 1 <= tasks <= num_tasks:
                    raise ValueError(f"{ws} has {num_tasks} tasks; asked for {tasks}")
                num_tasks = tasks
            for p in policies:
                p.bind(int(env.action_space.n))  # type: ignore[attr-defined]  # a Discrete space
            stages_info[ws] = [
                {"file": str(p.path), "env_steps": p.env_steps, "success_rate": p.success_rate} for p in policies
            ]
            ws_name = ws.split("/")[-1].removesuffix("-v0")
            for k in range(per_workspace):
                policy, task = policies[k % len(policies)], (k // len(policies)) % num_tasks
                episode_seed = _seed(seed, wi, task, k)
                episode = rollout_policy(env, policy, task, episode_seed, torch.Generator().manual_seed(episode_seed))
                final = episode["info"]
                label = {
                    "workspace": ws_name,
                    "task": task,
                    "subtasks_done": int(final["subtasks_done"]),
                    "num_subtasks": len(final["subtasks"]),
                    "success": bool(final["success"]),
                }
                tid = f"{ws_name}-{k:04d}"
                rel = f"trajectories/{tid}.npz"
                write_trajectory(out / rel, episode["frames"], episode["actions"], episode["instruction"])
                deviation = {}
                if not label["success"]:
                    step, note = first_deviation(ws_name, task, episode["actions"])
                    deviation = {"deviation_step": step, "deviation_note": note}
                entries.append(
                    {
                        "id": tid,
                        "file": rel,
                        **label,
                        "instruction": episode["instruction"],
                        "subtasks": list(final["subtasks"]),
                        "num_actions": len(episode["actions"]),
                        "controller": f"policy@{policy.env_steps}",
                        "stage_env_steps": policy.env_steps,
                        "checkpoint": policy.path.name,
                        "seed": episode_seed,
                        **deviation,
                    }
                )
                bar.update(1)
            env.close()
    about = {
        "name": name or out.name,
        "source": "alva eval collect --from-checkpoints (trainer policies at several training stages)",
        "params": {
            "runs": [str(r) for r in runs],
            "per_workspace": per_workspace,
            "seed": seed,
            "max_stages": max_stages,
            "tasks": tasks,
        },
        "stages": stages_info,
        "count": len(entries),
    }
    write_index(out, entries, about)
    return entries, warnings

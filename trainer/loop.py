"""The closed loop (the paper's Algorithm 1): roll out, evaluate, store, update.

    demos (BabyAI bot) -> buffer
    repeat:
        step `num_envs` envs with the policy (sampled actions, the last `context_len` steps);
        each finished episode -> evaluator.submit()      (never waits for the reward)
        evaluator.poll() -> store (score as the last reward) or count invalid / failed
        every `iteration_env_steps` env steps: `update_period` IQL gradient steps
        every `eval_every_steps`: greedy episodes on the fixed evaluation tasks -> metrics.csv
        every `checkpoint_every_steps`: checkpoint.pt (resumable)

One learning protocol whatever the evaluator: the updates are counted in env steps only, so
an evaluator's latency never buys extra gradient steps. When it has `max_in_flight` episodes
pending, collection pauses (the time counts as `reward_wait_s`) and nothing else happens
(`train_while_waiting` changes that; it is off by default and not the paper's protocol).
Demonstrations are labelled by the run's evaluator before training starts, and evaluators
that do not declare `needs_ground_truth` get episodes without the env's success flag.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import SupportsFloat, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from .buffer import Episode, ReplayBuffer
from .config import TrainConfig, config_from_dict
from .evaluators import Evaluator, Result, make_evaluator
from .features import FeatureSpec, Featurizer, MissionTokenizer, infer_spec, step_features
from .iql import IQLAgent
from .rewards import Reward, step_rewards

log = logging.getLogger("alva.trainer")

METRIC_FIELDS = [
    "time_s",
    "env_steps",
    "updates",
    "episodes",
    "workspace",
    "evaluator",
    "seed",
    "success_rate",
    "subtask_rate",
    "eval_episodes",
    "train_success_rate",
    "buffer_transitions",
    "buffer_episodes",
    "pending",
    "stored",
    "invalid",
    "failed",
    "rejected",
    "reward_wait_s",
    "reward_latency_s",
    "loss_q",
    "loss_v",
    "loss_pi",
    "q_mean",
    "v_mean",
    "post_retries",
    "poll_errors",
]


# Seeds of the env resets. Training episode u of a run with seed s starts from seed
# s * TRAIN_SEED_STRIDE + u: a prime stride, so two runs' episode seeds coincide only after
# 100 003 episodes. Evaluation episode k of a task starts from s * EVAL_SEED_STRIDE + k (fewer
# than 1000 episodes per task), or, on an env without tasks, from EVAL_SEED_BASE + its index;
# the greedy-or-sampled evaluation actions draw from a generator seeded s + EVAL_GENERATOR_OFFSET,
# apart from the training generator.
TRAIN_SEED_STRIDE = 100_003
EVAL_SEED_STRIDE = 1000
EVAL_SEED_BASE = 10_000
EVAL_GENERATOR_OFFSET = 12345
# Polling periods: how long collection sleeps while `max_in_flight` episodes are pending, and how
# often the final drain looks for rewards.
WAIT_FOR_ROOM_SLEEP_S = 0.02
DRAIN_POLL_S = 0.1


# Where the trainer's wall clock goes (Trainer.time_breakdown): acting (contexts and the policy),
# env_steps (env.step, resets, features), recording (the episode recorders; with streaming, handing
# each step to the evaluator), submit (finishing an episode and handing it over), ingest (taking in
# rewards, placing them, the buffer), updates (IQL gradient steps), waiting (collection stands still:
# `max_in_flight` pending), final_drain, evaluation, checkpoints.
TIME_ACTIVITIES = (
    "acting",
    "env_steps",
    "recording",
    "submit",
    "ingest",
    "updates",
    "waiting",
    "final_drain",
    "evaluation",
    "checkpoints",
)


def _p50(values: list[float]) -> float | None:
    return round(float(np.median(values)), 3) if values else None


# -- environments ---------------------------------------------------------------------------
def make_envs(cfg: TrainConfig, n: int, render_rgb: bool) -> list[gym.Env]:
    from . import envs as alva_envs  # registers alva/*

    env_id = alva_envs.ENV_IDS.get(cfg.workspace, cfg.workspace)
    kwargs = dict(cfg.env_kwargs)
    if env_id in alva_envs.ENV_IDS.values():
        kwargs.setdefault("render_rgb", render_rgb)
    return [gym.make(env_id, **kwargs) for _ in range(n)]


def action_names_of(env: gym.Env) -> list[str]:
    try:
        names = env.get_wrapper_attr("action_names")
    except AttributeError:
        names = None
    if names is None:
        raise ValueError("the env must expose `action_names` (one readable name per discrete action)")
    n = cast(spaces.Discrete, env.action_space).n  # the trainer's envs have discrete actions
    if len(names) != n:
        raise ValueError(f"{len(names)} action names for {n} actions")
    return list(names)


def num_tasks_of(env: gym.Env) -> int | None:
    try:
        return int(env.get_wrapper_attr("num_tasks"))
    except AttributeError:
        return None


def success_of(info: dict, reward: SupportsFloat, terminated: bool) -> bool:
    if "success" in info:
        return bool(info["success"])
    return bool(terminated and float(reward) > 0)


class EpisodeRecorder:
    """One env's episode in progress: features, actions and (optionally) frames."""

    def __init__(self, spec: FeatureSpec, keep_frames: bool, streamer=None):
        self.spec, self.keep_frames = spec, keep_frames
        # streaming to the evaluator, if any (the trainer sets `names` before the first step)
        self.streamer, self.token = streamer, None
        self.names: list[str] = []
        self.feats: list[np.ndarray] = []
        self.dirs: list[int] = []
        self.actions: list[int] = []
        self.frames: list[np.ndarray] = []
        self.mission = ""
        self.task = None

    def start(self, obs: dict, info: dict, feat: tuple[np.ndarray, int] | None = None) -> None:
        """A new episode from its first observation; `feat` (features, heading) when computed in a batch."""
        self.feats, self.dirs, self.actions, self.frames = [], [], [], []
        self.mission = str(obs["mission"])
        self.task = info.get("task")
        self._add(obs, feat)
        if self.streamer is not None:
            self.token = self.streamer.stream_start(self.mission, self.frames[-1])

    def _add(self, obs: dict, feat: tuple[np.ndarray, int] | None) -> None:
        f, d = feat if feat is not None else step_features(obs, self.spec)
        self.feats.append(f)
        self.dirs.append(int(d))
        if self.keep_frames:
            self.frames.append(np.asarray(obs["rgb"], dtype=np.uint8))

    def step(self, action: int, obs: dict, feat: tuple[np.ndarray, int] | None = None) -> None:
        self.actions.append(int(action))
        self._add(obs, feat)
        if self.streamer is not None:
            self.streamer.stream_step(self.token, self.names[int(action)], self.frames[-1])

    def finish(self, uid: int, names: list[str], info: dict, success: bool, demo: bool = False) -> Episode:
        return Episode(
            uid=uid,
            mission=self.mission,
            feats=np.stack(self.feats),
            direction=np.array(self.dirs, np.int8),
            actions=np.array(self.actions, np.int64),
            action_names=[names[a] for a in self.actions],
            task=self.task,
            frames=list(self.frames) if self.keep_frames else None,
            success=success,
            subtasks_done=info.get("subtasks_done"),
            demo=demo,
            stream=self.token,
        )


def contexts(
    recs: list[EpisodeRecorder], L: int, num_actions: int, tokenizer: MissionTokenizer
) -> dict[str, torch.Tensor]:
    """The acting batch: each recorder's last L steps (left-padded), as the buffer samples them."""
    B = len(recs)
    shape = recs[0].spec.shape
    feats: np.ndarray = np.zeros((B, L, *shape), recs[0].spec.dtype)
    direction = np.zeros((B, L), np.int64)
    prev = np.full((B, L), num_actions, np.int64)
    mask = np.zeros((B, L), bool)
    mission = np.zeros((B, tokenizer.max_len), np.int64)
    for b, r in enumerate(recs):
        n = min(L, len(r.feats))
        feats[b, L - n :] = np.stack(r.feats[-n:])
        direction[b, L - n :] = r.dirs[-n:]
        acts = [num_actions] + r.actions  # prev action of obs t is actions[t-1]
        prev[b, L - n :] = acts[len(r.feats) - n : len(r.feats)]
        mask[b, L - n :] = True
        mission[b] = tokenizer.encode(r.mission)
    return to_torch({"feats": feats, "direction": direction, "prev_action": prev, "mask": mask, "mission": mission})


def to_torch(tree):
    if isinstance(tree, dict):
        return {k: to_torch(v) for k, v in tree.items()}
    return torch.from_numpy(np.ascontiguousarray(tree))


class Trainer:
    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: str | os.PathLike | None = None,
        resume: bool = False,
        evaluator: Evaluator | None = None,
    ):
        self.cfg = cfg
        self.run_dir = Path(run_dir) if run_dir else Path(cfg.runs_dir) / cfg.name
        ckpt = self.run_dir / "checkpoint.pt"
        if resume and not ckpt.exists() and (self.run_dir / "metrics.csv").exists():
            raise FileNotFoundError(f"{self.run_dir} has no checkpoint.pt to resume from")
        if resume and ckpt.exists():
            saved = json.loads((self.run_dir / "config.json").read_text())
            keep = {"total_env_steps", "time_budget_s", "progress", "service_url", "api_key"}
            merged = {**saved, **{k: getattr(cfg, k) for k in keep}}
            if cfg.encoder_weights:  # the weights may have moved; the checkpoint's sha256 checks them
                merged["encoder_weights"] = cfg.encoder_weights
            self.cfg = cfg = config_from_dict(merged)
        elif (self.run_dir / "metrics.csv").exists():
            raise FileExistsError(f"{self.run_dir} holds a run already: pass --resume, or another --run-name")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(max(1, cfg.torch_threads))
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.torch_gen = torch.Generator().manual_seed(cfg.seed)

        self.evaluator = evaluator or make_evaluator(cfg)
        self.keep_frames = bool(self.evaluator.needs_frames)
        self.ground_truth_to_evaluator = bool(getattr(self.evaluator, "needs_ground_truth", False))
        self.policy_reads_frames = cfg.obs != "symbolic"
        self.envs = make_envs(cfg, cfg.num_envs, render_rgb=self.keep_frames or self.policy_reads_frames)
        probe_obs, _ = self.envs[0].reset(seed=cfg.seed)
        self.spec = infer_spec(probe_obs, cfg.obs, cfg.rgb_size)
        self.frame_encoder = None
        if self.spec.encoder == "resnet18":
            from .resnet import FrozenResNet18

            if not cfg.encoder_weights:  # validate() refuses obs=rgb without weights
                raise ValueError("--obs rgb needs --encoder-weights PATH")
            self.frame_encoder = FrozenResNet18.from_file(cfg.encoder_weights)
        self.featurize = Featurizer(self.spec, self.frame_encoder)
        self.action_names = action_names_of(self.envs[0])
        self.num_actions = len(self.action_names)
        self.num_tasks = num_tasks_of(self.envs[0])
        self.tokenizer = MissionTokenizer(cfg.mission_max_len, cfg.hash_buckets)
        self.agent = IQLAgent(self.spec, self.num_actions, self.tokenizer.size, cfg.iql())
        self.buffer = ReplayBuffer(
            self.spec, self.num_actions, cfg.mission_max_len, cfg.context_len, cfg.buffer_capacity, cfg.keep_demos
        )

        self.env_steps = 0
        self.updates = 0
        self.since_update = 0  # env steps into the current training iteration
        self.iteration_slots = 0  # update slots of this iteration used (taken, or skipped before learning_starts)
        self.start_delay = [0] * cfg.num_envs  # vector steps each env still sits out (stagger_starts)
        self.prepaid = 0  # scheduled gradient steps taken ahead, while collection waited (0 or 1)
        self.updates_prepaid = 0
        self.updates_while_waiting = 0  # only with train_while_waiting
        self.demo_label_s = 0.0  # wall clock spent waiting for the demonstrations' labels
        self.episodes = 0
        self.next_uid = 0
        self.counts: Counter = Counter()
        self.reward_wait_s = 0.0
        self.latencies: list[float] = []  # submit to result, as the evaluator saw it
        self.buffer_latencies: list[float] = []  # episode end to reward in the buffer
        self.time_in: dict[str, float] = dict.fromkeys(TIME_ACTIVITIES, 0.0)  # wall clock by activity, this session
        self.recent_success: list[bool] = []
        self.last_losses: dict[str, float] = {}
        self.elapsed_before = 0.0
        self.next_eval = 0
        self.next_ckpt = cfg.checkpoint_every_steps
        self.demos_done = False
        self.best_success = 0.0
        self._last_eval_at: tuple[int, int] | None = None
        self._last_row: dict = {}
        self.collection_started_at: float | None = None  # time.monotonic() when the env loop began
        self.collection_ended_at: float | None = None  # and when it ended (before the final drain)

        (self.run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        if resume and ckpt.exists():
            self._load(ckpt)

    # -- demonstrations ----------------------------------------------------------------------
    def collect_demos(self) -> None:
        """Bot demonstrations, labelled like every episode of the run (`demo_reward`).

        `evaluator` (the paper's protocol): each demo goes to this run's evaluator, and training
        starts once every label is back (`_await_demo_labels`); invalid or failed ones are
        dropped and counted. `max`: each gets `score_max`, no evaluator asked.
        """
        cfg = self.cfg
        if cfg.demos_per_task <= 0 or self.demos_done:
            self.demos_done = True
            return
        from .envs import BabyAIWorkspaceEnv, bot_solve

        env = self.envs[0].unwrapped
        if not isinstance(env, BabyAIWorkspaceEnv):  # the only envs with the BabyAI bot
            log.warning("the env has no bot: no demonstrations")
            self.demos_done = True
            return

        tasks = range(self.num_tasks or 1)
        rec = EpisodeRecorder(self.spec, self.keep_frames)
        for task in tasks:
            for k in range(cfg.demos_per_task):
                noise = 0.0 if k == 0 else cfg.demo_noise
                try:
                    run = bot_solve(env, task, noise=noise, rng=self.rng)
                except Exception as exc:  # noqa: BLE001 - the bot can fail on a perturbed state
                    log.info("bot failed on task %s: %s", task, exc)
                    continue
                if not run["actions"]:
                    continue
                feats, dirs = self.featurize(run["obs"])
                rec.start(run["obs"][0], {"task": task}, (feats[0], dirs[0]))
                for i, (a, o) in enumerate(zip(run["actions"], run["obs"][1:], strict=True), start=1):
                    rec.step(a, o, (feats[i], dirs[i]))
                info = run["info"]
                ep = self._finish(rec, info, bool(info.get("success")), demo=True)
                ep.meta = {"demo": True, "task": task}
                if cfg.demo_reward == "max":
                    self._store(Result(ep, cfg.score_max, "done"))
                else:  # "evaluator" (and "oracle", which validation allows only for the oracle evaluator)
                    self._submit_blocking(ep)
        self.demos_done = True

    def _await_demo_labels(self) -> None:
        """Before the first env step: wait until the evaluator returned every demonstration."""
        t0 = time.monotonic()
        last_log = t0
        self._ingest()
        while self.evaluator.pending():
            if self.cfg.time_budget_s and self.elapsed() >= self.cfg.time_budget_s:
                break
            time.sleep(0.05)
            self._ingest()
            if time.monotonic() - last_log > 30:
                last_log = time.monotonic()
                log.warning(
                    "waiting for the evaluator to label the demonstrations: %d pending", self.evaluator.pending()
                )
        self.demo_label_s += time.monotonic() - t0

    def _finish(self, rec: EpisodeRecorder, info: dict, success: bool, demo: bool = False) -> Episode:
        """The finished Episode; the env's success flag stays off it unless the evaluator is the oracle."""
        ep = rec.finish(self._uid(), self.action_names, info, success, demo=demo)
        if not self.ground_truth_to_evaluator:
            ep.success, ep.subtasks_done = None, None
        return ep

    def _submit_blocking(self, ep: Episode) -> None:
        t0 = time.monotonic()
        while not self.evaluator.can_submit():
            self._ingest()
            time.sleep(0.05)
        self.demo_label_s += time.monotonic() - t0
        self.evaluator.submit(ep)

    def _uid(self) -> int:
        self.next_uid += 1
        return self.next_uid - 1

    # -- storing results ---------------------------------------------------------------------
    def _store(self, res: Result) -> None:
        """A returned episode into the buffer, its rewards placed by `--reward` (trainer/rewards.py)."""
        ep = res.episode
        if res.status != "done" or res.reward is None:
            self.counts[res.status] += 1
            return
        try:
            rewards = step_rewards(ep.length, Reward(float(res.reward), None, res.progress, res.segment_ends))
        except ValueError as exc:  # segments that do not match the episode: a malformed result
            log.warning("episode %s: %s; not stored", ep.uid, exc)
            self.counts["failed"] += 1
            return
        self.counts["stored"] += 1
        self.latencies.append(res.latency_s)
        self.buffer.add(ep, rewards, self.tokenizer.encode(ep.mission))
        if ep.ended_at is not None:
            self.buffer_latencies.append(time.monotonic() - ep.ended_at)

    def _ingest(self) -> int:
        with self._timed("ingest"):
            results = self.evaluator.poll()
            for r in results:
                self._store(r)
        return len(results)

    @contextmanager
    def _timed(self, activity: str) -> Iterator[None]:
        """Adds the block's wall clock to `time_in[activity]` (the summary's `time_breakdown_s`)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.time_in[activity] += time.perf_counter() - t0

    # -- learning ------------------------------------------------------------------------------
    def _update(self, n: int) -> None:
        if self.buffer.num_transitions < max(self.cfg.learning_starts, 1):
            return
        with self._timed("updates"):
            for _ in range(n):
                batch = self.buffer.sample(self.cfg.batch_size, self.rng)
                self.last_losses = self.agent.update(to_torch(batch))
                self.updates += 1

    # -- evaluation points -----------------------------------------------------------------------
    def evaluate(self) -> dict:
        cfg = self.cfg
        n_tasks = self.num_tasks or 10
        jobs = [(t, k) for t in range(n_tasks) for k in range(cfg.eval_episodes_per_task)]
        if not hasattr(self, "_eval_envs"):
            self._eval_envs = make_envs(cfg, len(jobs), render_rgb=self.policy_reads_frames)
        recs = [EpisodeRecorder(self.spec, False) for _ in jobs]
        done = [False] * len(jobs)
        success = [False] * len(jobs)
        subtasks = [0.0] * len(jobs)
        starts = []
        for i, ((t, k), env) in enumerate(zip(jobs, self._eval_envs, strict=True)):
            if self.num_tasks:
                starts.append(env.reset(seed=cfg.seed * EVAL_SEED_STRIDE + k, options={"task": t}))
            else:
                starts.append(env.reset(seed=EVAL_SEED_BASE + i))
        feats, dirs = self.featurize([obs for obs, _ in starts])
        for i, (obs, info) in enumerate(starts):
            recs[i].start(obs, info, (feats[i], dirs[i]))
        gen = torch.Generator().manual_seed(cfg.seed + EVAL_GENERATOR_OFFSET)
        while not all(done):
            live = [i for i in range(len(jobs)) if not done[i]]
            acts = self.agent.act(
                contexts([recs[i] for i in live], cfg.context_len, self.num_actions, self.tokenizer),
                greedy=cfg.eval_greedy,
                generator=gen,
            ).numpy()
            steps = [self._eval_envs[i].step(int(a)) for i, a in zip(live, acts, strict=True)]
            feats, dirs = self.featurize([st[0] for st in steps])
            for j, (i, a, (obs, r, term, trunc, info)) in enumerate(zip(live, acts, steps, strict=True)):
                recs[i].step(int(a), obs, (feats[j], dirs[j]))
                if term or trunc:
                    done[i] = True
                    success[i] = success_of(info, r, term)
                    if "subtasks_done" in info:
                        n_sub = len(info.get("subtasks", [0, 0])) or 2
                        subtasks[i] = info["subtasks_done"] / n_sub
                    else:
                        subtasks[i] = float(success[i])
        return {
            "success_rate": float(np.mean(success)),
            "subtask_rate": float(np.mean(subtasks)),
            "eval_episodes": len(jobs),
        }

    def _metrics_row(self, ev: dict) -> dict:
        stats = self.evaluator.stats()
        recent = self.recent_success[-100:]
        row = {
            "time_s": round(self.elapsed(), 1),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "workspace": self.cfg.workspace,
            "evaluator": self.cfg.evaluator,
            "seed": self.cfg.seed,
            **ev,
            "train_success_rate": round(float(np.mean(recent)), 4) if recent else "",
            "buffer_transitions": self.buffer.num_transitions,
            "buffer_episodes": self.buffer.num_episodes,
            "pending": self.evaluator.pending(),
            "stored": self.counts["stored"],
            "invalid": self.counts["invalid"],
            "failed": self.counts["failed"],
            "rejected": self.counts["rejected"],
            "reward_wait_s": round(self.reward_wait_s, 2),
            "reward_latency_s": round(float(np.mean(self.latencies[-100:])), 3) if self.latencies else "",
        }
        for k in ("loss_q", "loss_v", "loss_pi", "q_mean", "v_mean"):
            v = self.last_losses.get(k)
            row[k] = round(v, 5) if v is not None else ""
        row["post_retries"] = stats.get("post_retries", "")
        row["poll_errors"] = stats.get("poll_errors", "")
        return row

    def _log_eval(self) -> dict:
        with self._timed("evaluation"):
            ev = self.evaluate()
        row = self._metrics_row(ev)
        path = self.run_dir / "metrics.csv"
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
            if new:
                w.writeheader()
            w.writerow(row)
        self.best_success = max(self.best_success, ev["success_rate"])
        self._last_eval_at = (self.env_steps, self.updates)
        self._last_row = row
        if self.cfg.snapshots:
            self.save_snapshot(row)
        return row

    # -- the loop ----------------------------------------------------------------------------------
    def elapsed(self) -> float:
        return self.elapsed_before + (time.monotonic() - self._t0)

    def run(self) -> dict:
        """Train until `total_env_steps` (or `time_budget_s`); returns the run's summary."""
        cfg = self.cfg
        self._t0 = time.monotonic()
        bar = self._progress_bar()
        try:
            self.collect_demos()
            if self.env_steps == 0:  # (also after a resume that stopped while they were labelled)
                self._await_demo_labels()
            recs = self._start_episodes()
            if self.next_eval <= self.env_steps:
                row = self._log_eval()
                self.next_eval = self.env_steps + cfg.eval_every_steps
                if bar:
                    bar.set_postfix(success=row["success_rate"])
            self.collection_started_at = time.monotonic()  # (for benchmarks: the loop proper)
            while self.env_steps < cfg.total_env_steps:
                if cfg.time_budget_s and self.elapsed() >= cfg.time_budget_s:
                    break
                self._iteration(recs, bar)
            self.collection_ended_at = time.monotonic()
            self._drain()
            if self._last_eval_at != (self.env_steps, self.updates):
                self._log_eval()
            self.save()
            return self._summary()
        finally:
            if bar:
                bar.close()

    def _progress_bar(self):
        if not self.cfg.progress:
            return None
        from tqdm import tqdm

        return tqdm(
            total=self.cfg.total_env_steps,
            initial=self.env_steps,
            unit="step",
            dynamic_ncols=True,
            desc=f"{self.cfg.evaluator}:{self.cfg.workspace}",
        )

    def _start_episodes(self) -> list[EpisodeRecorder]:
        """A recorder per training env, each on a fresh episode."""
        streamer = self.evaluator if getattr(self.evaluator, "stream", False) else None
        recs = [EpisodeRecorder(self.spec, self.keep_frames, streamer) for _ in self.envs]
        for rec in recs:
            rec.names = self.action_names
        seed0 = self.cfg.seed * TRAIN_SEED_STRIDE + self.next_uid
        starts = [env.reset(seed=seed0 + i) for i, env in enumerate(self.envs)]
        feats, dirs = self.featurize([obs for obs, _ in starts])
        for i, (rec, (obs, info)) in enumerate(zip(recs, starts, strict=True)):
            rec.start(obs, info, (feats[i], dirs[i]))
        limit = self._episode_limit()
        stagger = self.cfg.stagger_starts if self.cfg.stagger_starts is not None else self.cfg.evaluator == "alva"
        if stagger and limit and len(self.envs) > 1:
            # env i sits out its first i * limit / num_envs vector steps, so that episodes cut at the
            # step limit end one after another rather than all at once: the evaluator then gets a
            # steady flow of episodes (and, streamed, of segments) instead of bursts
            self.start_delay = [i * limit // len(self.envs) for i in range(len(self.envs))]
        return recs

    def _episode_limit(self) -> int | None:
        """The training env's step limit, where it declares one."""
        env = self.envs[0]
        limit = getattr(env.unwrapped, "max_steps", None) or getattr(env.spec, "max_episode_steps", None)
        return int(limit) if limit else None

    def _iteration(self, recs: list[EpisodeRecorder], bar) -> None:
        """One turn of the loop: take in rewards, step the envs (or wait for room), and update,
        evaluate and checkpoint when their schedules (in env steps) say so."""
        cfg = self.cfg
        self._ingest()
        if not self.evaluator.can_submit():  # too many in flight: collection waits
            self._wait_for_room()
            return
        self._collect_step(recs)
        if bar:
            bar.update(len(self.envs))
        self._scheduled_updates()
        if self.env_steps >= self.next_eval:
            row = self._log_eval()
            self.next_eval += cfg.eval_every_steps
            if bar:
                bar.set_postfix(
                    success=row["success_rate"],
                    best=self.best_success,
                    pending=self.evaluator.pending(),
                    buffer=self.buffer.num_transitions,
                )
        if self.env_steps >= self.next_ckpt:
            self.save()
            self.next_ckpt += cfg.checkpoint_every_steps

    def _scheduled_updates(self) -> None:
        """`update_period` gradient steps per `iteration_env_steps` env steps, exactly.

        `update_schedule = "spread"` (default) takes them evenly through the iteration (one after
        every iteration_env_steps / update_period env steps: with 8 envs, one per vector step), so
        the learner never holds collection, and with it the stream of work to the evaluator, for a
        whole iteration's updates at once; `batched` takes all of them at the iteration's end.
        """
        cfg = self.cfg
        while True:
            into = min(self.since_update, cfg.iteration_env_steps)
            if cfg.update_schedule == "batched":
                target = cfg.update_period if into == cfg.iteration_env_steps else 0
            else:
                target = into * cfg.update_period // cfg.iteration_env_steps
            owed = target - self.iteration_slots
            if owed > 0:
                self.iteration_slots += owed
                paid, self.prepaid = min(owed, self.prepaid), max(0, self.prepaid - owed)
                self._update(owed - paid)
            if self.since_update < cfg.iteration_env_steps:
                return
            self.since_update -= cfg.iteration_env_steps
            self.iteration_slots = 0

    def _prepay_update(self) -> bool:
        """Take the next vector step's scheduled gradient step now (see _wait_for_room)."""
        cfg = self.cfg
        live = sum(d == 0 for d in self.start_delay)
        if cfg.update_schedule != "spread" or self.prepaid or self.env_steps + live > cfg.total_env_steps:
            return False
        into = min(self.since_update + live, cfg.iteration_env_steps)
        if into * cfg.update_period // cfg.iteration_env_steps <= self.iteration_slots:
            return False  # the next vector step owes none
        before = self.updates
        self._update(1)
        self.prepaid = self.updates - before
        self.updates_prepaid += self.prepaid
        return bool(self.prepaid)

    def _summary(self) -> dict:
        return {
            "run_dir": str(self.run_dir),
            "best_success_rate": self.best_success,
            "final_success_rate": self._last_row.get("success_rate"),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "updates_while_waiting": self.updates_while_waiting,
            "updates_prepaid": self.updates_prepaid,  # of `updates`: scheduled ones taken during a wait
            "stored": self.counts["stored"],
            "invalid": self.counts["invalid"],
            "failed": self.counts["failed"],
            "rejected": self.counts["rejected"],
            "reward_wait_s": round(self.reward_wait_s, 2),
            "demo_label_s": round(self.demo_label_s, 2),
            "reward": self.cfg.reward,
            "samples": self.cfg.samples,
            "demos_per_task": self.cfg.demos_per_task,
            "demonstration_free": self.cfg.demos_per_task == 0,
            "demo_episodes": int(self.buffer.ep_demo.view().sum()),
            "reward_latency_p50_s": _p50(self.buffer_latencies),
            "time_breakdown_s": self.time_breakdown(),
        }

    def time_breakdown(self) -> dict[str, float]:
        """This session's wall clock by activity (TIME_ACTIVITIES); `other` is the rest (bookkeeping,
        the progress bar, the demonstrations and the wait for their labels)."""
        out: dict[str, float] = {k: round(self.time_in[k], 3) for k in TIME_ACTIVITIES}
        out["total"] = round(time.monotonic() - self._t0, 3)
        out["other"] = round(out["total"] - sum(self.time_in[k] for k in TIME_ACTIVITIES), 3)
        return out

    def _collect_step(self, recs: list[EpisodeRecorder]) -> None:
        """One step of every env with the policy; finished episodes go to the evaluator."""
        cfg = self.cfg
        live = [i for i, delay in enumerate(self.start_delay) if delay == 0]
        self.start_delay = [max(0, d - 1) for d in self.start_delay]
        with self._timed("acting"):
            ctx = contexts([recs[i] for i in live], cfg.context_len, self.num_actions, self.tokenizer)
            acts = self.agent.act(ctx, temperature=cfg.sample_temperature, generator=self.torch_gen).numpy()
        with self._timed("env_steps"):
            steps = [self.envs[i].step(int(a)) for i, a in zip(live, acts, strict=True)]
            feats, dirs = self.featurize([st[0] for st in steps])
        restarted = []
        for j, (i, a, (obs, r, term, trunc, info)) in enumerate(zip(live, acts, steps, strict=True)):
            rec = recs[i]
            with self._timed("recording"):  # (with streaming: hands the step to the evaluator's sender)
                rec.step(int(a), obs, (feats[j], dirs[j]))
            self.env_steps += 1
            self.since_update += 1
            if term or trunc:
                ended_at = time.monotonic()
                with self._timed("submit"):
                    ok = success_of(info, r, term)  # ground truth: for the metrics (and the oracle) only
                    ep = self._finish(rec, info, ok)
                    ep.meta = {"task": ep.task, "workspace": cfg.workspace, "env_steps": self.env_steps}
                    ep.ended_at = ended_at
                    self.episodes += 1
                    self.recent_success.append(ok)
                    self.evaluator.submit(ep)
                with self._timed("env_steps"):
                    restarted.append((i, self.envs[i].reset()))
        if restarted:
            with self._timed("env_steps"):
                feats, dirs = self.featurize([obs for _, (obs, _) in restarted])
            with self._timed("recording"):
                for j, (i, (obs, info)) in enumerate(restarted):
                    recs[i].start(obs, info, (feats[j], dirs[j]))

    def _wait_for_room(self) -> None:
        """`max_in_flight` episodes pending: collection stands still until a result comes back.

        No extra gradient step is taken here (the update schedule is in env steps, the same for
        every evaluator), unless `train_while_waiting` is set. With the spread schedule, the one
        gradient step the next vector step will owe is taken now instead of then (`prepaid`, at
        most one ahead, never past `total_env_steps`): the same steps at the same env-step
        count, but the wait absorbs the learner's time instead of the collection.
        """
        t0 = time.monotonic()
        if self.cfg.train_while_waiting and self.buffer.num_transitions >= max(self.cfg.learning_starts, 1):
            before = self.updates
            self._update(1)
            self.updates_while_waiting += self.updates - before
        elif self._prepay_update():
            pass
        else:
            with self._timed("waiting"):
                time.sleep(WAIT_FOR_ROOM_SLEEP_S)
        self.reward_wait_s += time.monotonic() - t0

    def _drain(self) -> None:
        """At the end: wait up to `final_drain_s` for pending rewards (the rest stay in the checkpoint)."""
        t0 = time.monotonic()
        self._ingest()
        while self.evaluator.pending() and time.monotonic() - t0 < self.cfg.final_drain_s:
            with self._timed("final_drain"):
                time.sleep(DRAIN_POLL_S)
            self._ingest()
        self.reward_wait_s += time.monotonic() - t0

    def close(self) -> None:
        self.evaluator.close()
        for env in self.envs + getattr(self, "_eval_envs", []):
            env.close()

    # -- checkpoints -----------------------------------------------------------------------------
    def save(self) -> Path:
        with self._timed("checkpoints"):
            return self._save()

    def _save(self) -> Path:
        path = self.run_dir / "checkpoint.pt"
        state = {
            "agent": self.agent.state_dict(),
            "optim": self.agent.optim_state(),
            "buffer": self.buffer.state(),
            "evaluator": self.evaluator.state(),
            "counters": {
                "env_steps": self.env_steps,
                "updates": self.updates,
                "episodes": self.episodes,
                "next_uid": self.next_uid,
                "counts": dict(self.counts),
                "reward_wait_s": self.reward_wait_s,
                "since_update": self.since_update,
                "iteration_slots": self.iteration_slots,
                "prepaid": self.prepaid,
                "updates_while_waiting": self.updates_while_waiting,
                "demo_label_s": self.demo_label_s,
                "elapsed": self.elapsed(),
                "next_eval": self.next_eval,
                "next_ckpt": self.next_ckpt,
                "demos_done": self.demos_done,
                "best_success": self.best_success,
                "recent_success": self.recent_success[-100:],
            },
            "rng": self.rng.bit_generator.state,
            "torch_gen": self.torch_gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "spec": self.spec.to_dict(),
            "encoder_sha256": self.frame_encoder.weights_sha256 if self.frame_encoder is not None else None,
        }
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, path)
        return path

    def save_snapshot(self, row: dict) -> Path:
        """The policy at this evaluation point, with its metrics: snapshots/step_<env steps>.pt."""
        path = self.run_dir / "snapshots" / f"step_{self.env_steps:09d}.pt"
        path.parent.mkdir(exist_ok=True)
        torch.save({"policy": self.agent.policy.state_dict(), "spec": self.spec.to_dict(), "metrics": row}, path)
        return path

    def _load(self, path: Path) -> None:
        state = torch.load(path, weights_only=False)
        saved_sha = state.get("encoder_sha256")
        current_sha = self.frame_encoder.weights_sha256 if self.frame_encoder is not None else None
        if saved_sha != current_sha:
            raise ValueError(
                f"encoder_weights: {self.cfg.encoder_weights} (sha256 {current_sha}) is not the file "
                f"this run started with (sha256 {saved_sha}): give the same weights to --resume"
            )
        self.agent.load_state_dict(state["agent"])
        self.agent.load_optim_state(state["optim"])
        self.buffer.load_state(state["buffer"])
        self.evaluator.load_state(state["evaluator"])
        c = state["counters"]
        self.env_steps, self.updates, self.episodes = c["env_steps"], c["updates"], c["episodes"]
        self.next_uid, self.reward_wait_s = c["next_uid"], c["reward_wait_s"]
        self.counts = Counter(c["counts"])
        self.elapsed_before = c["elapsed"]
        self.next_eval, self.next_ckpt = c["next_eval"], c["next_ckpt"]
        self.demos_done, self.best_success = c["demos_done"], c["best_success"]
        self.recent_success = list(c["recent_success"])
        self.since_update = c.get("since_update", 0)
        self.iteration_slots = c.get("iteration_slots", 0)  # (older checkpoints: batched, none used yet)
        self.prepaid = c.get("prepaid", 0)
        self.updates_while_waiting = c.get("updates_while_waiting", 0)
        self.demo_label_s = c.get("demo_label_s", 0.0)
        self.rng.bit_generator.state = state["rng"]
        self.torch_gen.set_state(state["torch_gen"])
        torch.set_rng_state(state["torch_rng"])


def train(
    cfg: TrainConfig, run_dir: str | None = None, resume: bool = False, evaluator: Evaluator | None = None
) -> dict:
    trainer = Trainer(cfg, run_dir=run_dir, resume=resume, evaluator=evaluator)
    try:
        return trainer.run()
    except KeyboardInterrupt:
        if hasattr(trainer, "_t0"):
            trainer.save()
        raise
    finally:
        trainer.close()

"""Episodes and the replay buffer.

An `Episode` is what the collector hands to an evaluator: the compact per-step features the
policy uses (T+1 of them), the T actions (ids and readable names), the mission and, for
evaluators that need them, the T+1 RGB frames.

The buffer stores evaluated episodes only, with the per-transition rewards the trainer gives it
(trainer/rewards.py: by default every transition gets 0 except the last, which gets the
evaluator's score); the last transition is terminal (no bootstrap past the score). Samples
are transitions with their context: the last `context_len` steps ending at s (left-padded
within the episode) and the same for s'.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .features import FeatureSpec


@dataclass
class Episode:
    uid: int
    mission: str
    feats: np.ndarray  # [T+1, *spec.shape] of spec.dtype (uint8 grid/frame, float16 ResNet features)
    direction: np.ndarray  # int8 [T+1]
    actions: np.ndarray  # int64 [T]
    action_names: list[str]
    task: int | None = None
    frames: list[np.ndarray] | None = None  # T+1 RGB uint8 frames, for the evaluator
    success: bool | None = None  # the env's ground truth, when it reports one
    subtasks_done: int | None = None
    demo: bool = False
    meta: dict = field(default_factory=dict)
    stream: int | None = None  # the evaluator's streaming token, when it was streamed while it ran
    ended_at: float | None = None  # time.monotonic() at its last step: the start of its reward latency

    @property
    def length(self) -> int:
        return int(len(self.actions))

    def to_npz(self) -> bytes:
        """The `.npz` of the HTTP contract: frames uint8 [T+1,H,W,3], actions [T] str, instruction."""
        if self.frames is None:
            raise ValueError("this episode was collected without RGB frames")
        from alva.client import write_npz

        return write_npz(self.frames, self.action_names, self.mission)

    def compact(self) -> dict:
        """Everything but the frames, as plain arrays (for checkpoints)."""
        return {
            "uid": self.uid,
            "mission": self.mission,
            "feats": self.feats,
            "direction": self.direction,
            "actions": self.actions,
            "action_names": list(self.action_names),
            "task": self.task,
            "success": self.success,
            "subtasks_done": self.subtasks_done,
            "demo": self.demo,
            "meta": self.meta,
        }

    @classmethod
    def from_compact(cls, d: dict) -> "Episode":
        return cls(**d)


class _Grow:
    """An append-only numpy array with amortised doubling."""

    def __init__(self, shape: tuple[int, ...], dtype, capacity: int = 1024):
        self.data = np.zeros((capacity, *shape), dtype=dtype)
        self.n = 0

    def extend(self, rows: np.ndarray) -> None:
        k = len(rows)
        if self.n + k > len(self.data):
            new = max(2 * len(self.data), self.n + k)
            grown = np.zeros((new, *self.data.shape[1:]), dtype=self.data.dtype)
            grown[: self.n] = self.data[: self.n]
            self.data = grown
        self.data[self.n : self.n + k] = rows
        self.n += k

    def view(self) -> np.ndarray:
        return self.data[: self.n]

    def keep(self, mask: np.ndarray) -> None:
        kept = self.data[: self.n][mask]
        self.n = 0
        self.extend(kept)


class ReplayBuffer:
    def __init__(
        self,
        spec: FeatureSpec,
        num_actions: int,
        mission_len: int,
        context_len: int = 8,
        capacity: int = 200_000,
        keep_demos: bool = True,
    ):
        self.spec = spec
        self.num_actions = num_actions
        self.context_len = context_len
        self.capacity = capacity
        self.keep_demos = keep_demos
        self.mission_len = mission_len
        self._reset_storage()

    def _reset_storage(self) -> None:
        # per observation
        self.feats = _Grow(self.spec.shape, self.spec.dtype)
        self.direction = _Grow((), np.int8)
        self.prev_action = _Grow((), np.int8)
        self.obs_start = _Grow((), np.int64)  # index of the episode's first observation
        self.obs_episode = _Grow((), np.int64)  # row in the per-episode arrays
        # per transition
        self.tr_obs = _Grow((), np.int64)
        self.action = _Grow((), np.int64)
        self.reward = _Grow((), np.float32)
        self.done = _Grow((), np.float32)
        # per episode
        self.mission = _Grow((self.mission_len,), np.int64)
        self.ep_demo = _Grow((), bool)
        self.ep_reward = _Grow((), np.float32)
        self.ep_len = _Grow((), np.int64)

    # -- adding -----------------------------------------------------------------------------
    def add(self, ep: Episode, rewards: float | np.ndarray, mission_tokens: np.ndarray) -> None:
        """Store an evaluated episode; the last transition is terminal.

        `rewards`: one per transition (trainer/rewards.py places them), or a number, the terminal
        reward of the paper's placement (0 everywhere else).
        """
        T = ep.length
        if T < 1:
            return
        if len(ep.feats) != T + 1:
            raise ValueError(f"episode {ep.uid}: {len(ep.feats)} observations for {T} actions")
        if np.ndim(rewards) == 0:
            per_step = np.zeros(T, np.float32)
            per_step[-1] = float(rewards)
        else:
            per_step = np.asarray(rewards, np.float32)
            if per_step.shape != (T,):
                raise ValueError(f"episode {ep.uid}: {per_step.shape} rewards for {T} actions")
        base = self.feats.n
        e = self.mission.n
        self.feats.extend(ep.feats.astype(self.spec.dtype, copy=False))
        self.direction.extend(ep.direction.astype(np.int8))
        prev = np.concatenate([[self.num_actions], ep.actions]).astype(np.int8)
        self.prev_action.extend(prev)
        self.obs_start.extend(np.full(T + 1, base, np.int64))
        self.obs_episode.extend(np.full(T + 1, e, np.int64))
        self.tr_obs.extend(base + np.arange(T, dtype=np.int64))
        self.action.extend(ep.actions.astype(np.int64))
        self.reward.extend(per_step)
        dones = np.zeros(T, np.float32)
        dones[-1] = 1.0
        self.done.extend(dones)
        self.mission.extend(mission_tokens[None])
        self.ep_demo.extend(np.array([ep.demo]))
        self.ep_reward.extend(np.array([per_step.sum()], np.float32))  # the return (the score in every mode)
        self.ep_len.extend(np.array([T]))
        if self.num_transitions > self.capacity:
            self._evict()

    def _evict(self) -> None:
        """Drop the oldest episodes (demos kept if `keep_demos`) down to 90% of capacity."""
        lens = self.ep_len.view()
        removable = ~self.ep_demo.view() if self.keep_demos else np.ones(len(lens), bool)
        excess = self.num_transitions - int(0.9 * self.capacity)
        drop = np.zeros(len(lens), bool)
        total = 0
        for i in np.flatnonzero(removable):
            if total >= excess:
                break
            drop[i] = True
            total += lens[i]
        keep_ep = ~drop
        keep_obs = keep_ep[self.obs_episode.view()]
        keep_tr = keep_ep[self.obs_episode.view()[self.tr_obs.view()]]
        # new indices
        new_obs_index = np.cumsum(keep_obs) - 1
        new_ep_index = np.cumsum(keep_ep) - 1
        tr_obs = new_obs_index[self.tr_obs.view()[keep_tr]]
        obs_start = new_obs_index[self.obs_start.view()[keep_obs]]
        obs_episode = new_ep_index[self.obs_episode.view()[keep_obs]]
        for g in (self.feats, self.direction, self.prev_action):
            g.keep(keep_obs)
        for g in (self.action, self.reward, self.done):
            g.keep(keep_tr)
        for g in (self.mission, self.ep_demo, self.ep_reward, self.ep_len):
            g.keep(keep_ep)
        self.tr_obs.n = self.obs_start.n = self.obs_episode.n = 0
        self.tr_obs.extend(tr_obs)
        self.obs_start.extend(obs_start)
        self.obs_episode.extend(obs_episode)

    # -- reading ----------------------------------------------------------------------------
    @property
    def num_transitions(self) -> int:
        return self.tr_obs.n

    @property
    def num_episodes(self) -> int:
        return self.mission.n

    def __len__(self) -> int:
        return self.num_transitions

    def context(self, obs_idx: np.ndarray, length: int | None = None) -> dict[str, np.ndarray]:
        """Contexts of `length` (default L) steps ending at the observations `obs_idx`.

        [B, length, ...] arrays, oldest step first; steps before the episode's start are
        zero-padded, with `mask` False and `prev_action` the start token.
        """
        L = length or self.context_len
        idx = obs_idx[:, None] - np.arange(L - 1, -1, -1)[None, :]  # [B, L], oldest first
        start = self.obs_start.view()[obs_idx][:, None]
        mask = idx >= start
        idx = np.where(mask, idx, obs_idx[:, None])
        feats = self.feats.view()[idx]
        direction = self.direction.view()[idx]
        prev = self.prev_action.view()[idx]
        feats[~mask] = 0
        direction[~mask] = 0
        prev[~mask] = self.num_actions
        mission = self.mission.view()[self.obs_episode.view()[obs_idx]]
        return {"feats": feats, "direction": direction, "prev_action": prev, "mask": mask, "mission": mission}

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict:
        t = rng.integers(0, self.num_transitions, size=batch_size)
        o = self.tr_obs.view()[t]
        return {
            "window": self.context(o + 1, self.context_len + 1),  # s: steps 0..L-1, s': 1..L
            "action": self.action.view()[t],
            "reward": self.reward.view()[t],
            "done": self.done.view()[t],
        }

    def episode_rewards(self, index: int) -> np.ndarray:
        """The stored per-step rewards of episode `index` (tests and debugging)."""
        obs_ep = self.obs_episode.view()[self.tr_obs.view()]
        return self.reward.view()[obs_ep == index]

    # -- checkpoints ------------------------------------------------------------------------
    _FIELDS = (
        "feats",
        "direction",
        "prev_action",
        "obs_start",
        "obs_episode",
        "tr_obs",
        "action",
        "reward",
        "done",
        "mission",
        "ep_demo",
        "ep_reward",
        "ep_len",
    )

    def state(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).view().copy() for name in self._FIELDS}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self._reset_storage()
        for name in self._FIELDS:
            getattr(self, name).extend(np.asarray(state[name]))

"""Reward placement, contexts and eviction of the replay buffer."""

from __future__ import annotations

import numpy as np

from trainer.buffer import Episode, ReplayBuffer
from trainer.features import FeatureSpec, MissionTokenizer

SPEC = FeatureSpec("grid", (7, 7, 3), True)
TOK = MissionTokenizer()


def episode(uid, T, demo=False, base=0):
    feats = np.zeros((T + 1, 7, 7, 3), np.uint8)
    feats[:, 0, 0, 0] = base + np.arange(T + 1)  # tag each observation with its index
    return Episode(
        uid=uid,
        mission="pick up the red ball, then put it next to the key",
        feats=feats,
        direction=(np.arange(T + 1) % 4).astype(np.int8),
        actions=np.arange(T) % 6,
        action_names=["MoveAhead"] * T,
        demo=demo,
    )


def buffer(**kw):
    return ReplayBuffer(SPEC, 6, TOK.max_len, context_len=kw.pop("context_len", 3), **kw)


def test_reward_only_on_the_last_transition_which_is_terminal():
    b = buffer()
    b.add(episode(0, 5), 2.0, TOK.encode("x"))
    b.add(episode(1, 3), 3.0, TOK.encode("x"))
    assert b.num_transitions == 8 and b.num_episodes == 2
    assert b.episode_rewards(0).tolist() == [0, 0, 0, 0, 2]
    assert b.episode_rewards(1).tolist() == [0, 0, 3]
    assert b.done.view().tolist() == [0, 0, 0, 0, 1, 0, 0, 1]
    assert b.reward.view().sum() == 5.0


def test_zero_score_is_stored_as_a_zero_reward():
    b = buffer()
    b.add(episode(0, 2), 0.0, TOK.encode("x"))
    assert b.episode_rewards(0).tolist() == [0, 0]
    assert b.done.view().tolist() == [0, 1]


def test_context_is_left_padded_within_the_episode():
    b = buffer(context_len=3)
    b.add(episode(0, 4, base=0), 1.0, TOK.encode("a"))
    b.add(episode(1, 4, base=100), 1.0, TOK.encode("b"))
    # observation 6 is the second episode's observation 1
    ctx = b.context(np.array([6]))
    assert ctx["mask"].tolist() == [[False, True, True]]
    assert ctx["feats"][0, :, 0, 0, 0].tolist() == [0, 100, 101]
    assert ctx["prev_action"][0].tolist() == [6, 6, 0]  # start token, start token (first obs), action 0
    assert np.array_equal(ctx["mission"][0], TOK.encode("b"))


def test_sampled_window_holds_s_and_next_s():
    b = buffer(context_len=3)
    b.add(episode(0, 6), 3.0, TOK.encode("a"))
    batch = b.sample(64, np.random.default_rng(0))
    w = batch["window"]
    assert w["feats"].shape == (64, 4, 7, 7, 3)
    for k in range(64):
        tags = [int(t) for t in w["feats"][k, :, 0, 0, 0][w["mask"][k]]]
        last = tags[-1]  # s' = observation `last`, s = `last - 1`, action a_{last-1}
        assert batch["action"][k] == (last - 1) % 6
        assert batch["done"][k] == (last == 6)
        assert batch["reward"][k] == (3.0 if last == 6 else 0.0)
        assert list(tags) == list(range(last - len(tags) + 1, last + 1))


def test_eviction_drops_oldest_online_episodes_and_keeps_demos():
    b = buffer(capacity=30)
    b.add(episode(0, 10, demo=True), 3.0, TOK.encode("demo"))
    for i in range(1, 6):
        b.add(episode(i, 10, base=10 * i), float(i), TOK.encode("x"))
    assert b.num_transitions <= 30
    assert b.ep_demo.view()[0]  # the demo is still there
    assert b.ep_reward.view().tolist()[-1] == 5.0
    # indices stay consistent after compaction
    for e in range(b.num_episodes):
        assert b.episode_rewards(e)[-1] == b.ep_reward.view()[e]
    batch = b.sample(32, np.random.default_rng(1))
    assert batch["window"]["mask"][:, -1].all()


def test_state_round_trip():
    b = buffer()
    b.add(episode(0, 4), 3.0, TOK.encode("x"))
    c = buffer()
    c.load_state(b.state())
    assert c.num_transitions == 4 and c.episode_rewards(0).tolist() == [0, 0, 0, 3]

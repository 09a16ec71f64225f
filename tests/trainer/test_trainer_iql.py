"""IQL pieces against hand-computed values, and one full update step."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from trainer.features import FeatureSpec, MissionTokenizer
from trainer.iql import IQLAgent, IQLConfig, awr_weights, expectile_loss, polyak_update, td_target


def test_expectile_loss_by_hand():
    diff = torch.tensor([1.0, -2.0])  # target - prediction
    # τ = 0.7: weights 0.7 (positive) and 0.3 (negative): (0.7·1 + 0.3·4) / 2
    assert expectile_loss(diff, 0.7).item() == pytest.approx(0.95)
    # τ = 0.5 is half the mean squared error: 0.5 · (1 + 4) / 2
    assert expectile_loss(diff, 0.5).item() == pytest.approx(1.25)
    # τ = 0.9 on a single negative residual: 0.1 · 9
    assert expectile_loss(torch.tensor([-3.0]), 0.9).item() == pytest.approx(0.9)


def test_expectile_regression_finds_the_expectile():
    # minimising the loss over a constant gives the τ-expectile of the sample
    x = torch.tensor([0.0, 0.0, 0.0, 3.0])
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.5)
    for _ in range(500):
        opt.zero_grad()
        expectile_loss(x - v, 0.5).backward()
        opt.step()
    assert v.item() == pytest.approx(0.75, abs=1e-3)  # τ = 0.5: the mean
    # τ = 0.9: solves 0.9·(3 - v) = 0.1·3·v  ->  v = 2.7 / 1.2 = 2.25
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.5)
    for _ in range(2000):
        opt.zero_grad()
        expectile_loss(x - v, 0.9).backward()
        opt.step()
    assert v.item() == pytest.approx(2.25, abs=1e-3)


def test_advantage_weights_and_their_clip():
    adv = torch.tensor([0.0, 0.1, 2.0, -1.0, 0.9])
    w = awr_weights(adv, beta=5.0, clip_min=0.0, clip_max=100.0)
    expected = [1.0, math.exp(0.5), 100.0, math.exp(-5.0), 90.0171313]  # exp(10) and exp(4.5) -> clip 100 / kept
    assert w.tolist() == pytest.approx(expected, rel=1e-5)
    assert w.max().item() == 100.0 and w.min().item() >= 0.0
    assert awr_weights(torch.tensor([-100.0]), 5.0).item() == 0.0  # underflows to the lower clip


def test_td_target_bootstraps_only_before_the_end():
    r = torch.tensor([0.0, 3.0])
    d = torch.tensor([0.0, 1.0])
    v_next = torch.tensor([1.0, 2.0])
    assert td_target(r, d, v_next, 0.97).tolist() == pytest.approx([0.97, 3.0])


def test_polyak_target_update_by_hand():
    src, tgt = nn.Linear(2, 1), nn.Linear(2, 1)
    with torch.no_grad():
        for p in src.parameters():
            p.fill_(1.0)
        for p in tgt.parameters():
            p.fill_(0.0)
    polyak_update(tgt, src, 0.005)
    assert all(torch.allclose(p, torch.full_like(p, 0.005)) for p in tgt.parameters())
    polyak_update(tgt, src, 0.005)  # 0.995 · 0.005 + 0.005
    assert all(torch.allclose(p, torch.full_like(p, 0.009975)) for p in tgt.parameters())


def _batch(B=16, L=8, A=6, tok=None):
    rng = np.random.default_rng(0)
    tok = tok or MissionTokenizer()
    window = {
        "feats": torch.from_numpy(rng.integers(0, 6, (B, L + 1, 7, 7, 3)).astype(np.uint8)),
        "direction": torch.from_numpy(rng.integers(0, 4, (B, L + 1))),
        "prev_action": torch.from_numpy(rng.integers(0, A + 1, (B, L + 1))),
        "mask": torch.ones(B, L + 1, dtype=torch.bool),
        "mission": torch.from_numpy(np.stack([tok.encode("pick up the red ball, then open the door")] * B)),
    }
    return {
        "window": window,
        "action": torch.from_numpy(rng.integers(0, A, B)),
        "reward": torch.zeros(B),
        "done": torch.zeros(B),
    }


def test_paper_defaults():
    c = IQLConfig()
    assert (c.batch_size, c.lr, c.weight_decay, c.dropout, c.gamma, c.polyak) == (128, 1e-4, 0.1, 0.1, 0.97, 0.005)
    assert (c.beta, c.expectile, c.adv_clip_min, c.adv_clip_max, c.context_len) == (5.0, 0.5, 0.0, 100.0, 8)


def test_one_update_moves_all_nets_and_the_target_by_polyak():
    torch.manual_seed(0)
    tok = MissionTokenizer()
    agent = IQLAgent(FeatureSpec("grid", (7, 7, 3), True), 6, tok.size, IQLConfig())
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    assert isinstance(agent.opt_critic, torch.optim.AdamW)
    out = agent.update(_batch(tok=tok))
    assert all(math.isfinite(v) for v in out.values())
    after = agent.state_dict()
    name = "heads.q1.weight"
    assert not torch.equal(before["critic." + name], after["critic." + name])
    assert not torch.equal(before["policy.heads.logits.weight"], after["policy.heads.logits.weight"])
    # target = 0.995 · old target + 0.005 · new critic
    expected = 0.995 * before["critic_target." + name] + 0.005 * after["critic." + name]
    assert torch.allclose(after["critic_target." + name], expected, atol=1e-7)


def test_q_learns_the_terminal_reward():
    # one-step episodes with reward 3 for action 1 and 0 otherwise: Q(s, 1) -> 3, and π prefers 1
    torch.manual_seed(0)
    tok = MissionTokenizer()
    cfg = IQLConfig(lr=3e-3, dropout=0.0, weight_decay=0.0)
    agent = IQLAgent(FeatureSpec("grid", (7, 7, 3), True), 6, tok.size, cfg)
    b = _batch(B=64, tok=tok)
    for key in ("feats", "direction", "prev_action"):  # one state, every action tried
        b["window"][key][:] = 1
    b["action"] = torch.arange(64) % 6
    b["reward"] = (b["action"] == 1).float() * 3.0
    b["done"] = torch.ones(64)
    for _ in range(300):
        agent.update(b)
    obs = {k: (v if k == "mission" else v[:, :8]) for k, v in b["window"].items()}
    q = agent.critic(obs)["q1"][0]
    assert q[1].item() == pytest.approx(3.0, abs=0.3)
    assert q[0].item() == pytest.approx(0.0, abs=0.3)
    assert agent.logits(obs)[0].argmax().item() == 1

"""Discrete-action Implicit Q-Learning (Kostrikov et al., 2022).

- V(s) is fitted to min(Q1', Q2')(s, a) of the target critics by expectile regression (τ);
- Q1, Q2 are fitted to r + γ (1 - done) V(s');
- the target critics follow Q1, Q2 by Polyak averaging (ρ);
- the policy is extracted by advantage-weighted regression: maximise
  w · log π(a|s) with w = clip(exp(β (Q'(s, a) - V(s))), 0, clip_max).

The pieces are plain functions so the tests can check them against hand-computed values.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .features import FeatureSpec
from .model import Net


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """mean(|τ - 1[diff < 0]| · diff²), diff = target - prediction."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def awr_weights(advantage: torch.Tensor, beta: float, clip_min: float = 0.0, clip_max: float = 100.0) -> torch.Tensor:
    """exp(β · A), clipped to [clip_min, clip_max]."""
    return torch.exp(beta * advantage).clamp(min=clip_min, max=clip_max)


def td_target(reward: torch.Tensor, done: torch.Tensor, next_v: torch.Tensor, gamma: float) -> torch.Tensor:
    return reward + gamma * (1.0 - done) * next_v


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, rate: float) -> None:
    """θ' ← (1 - ρ) θ' + ρ θ."""
    for tp, sp in zip(target.parameters(), source.parameters(), strict=True):
        tp.mul_(1.0 - rate).add_(sp, alpha=rate)


@dataclass
class IQLConfig:
    """The learner's hyperparameters, declared here once (TrainConfig inherits them).

    Defaults are the paper's Table A1 where it gives one; docs/trainer.md says how each is read.
    """

    batch_size: int = 128  # transitions per gradient step (Table A1)
    lr: float = 1e-4  # AdamW learning rate of the critic and of π (Table A1)
    weight_decay: float = 0.1  # AdamW's decoupled weight decay (Table A1)
    dropout: float = 0.1  # after each hidden layer of the online nets; off when acting and in the target (Table A1)
    gamma: float = 0.97  # discount in the TD target (Table A1)
    polyak: float = 0.005  # ρ of the target critic, after every gradient step (Table A1)
    beta: float = 5.0  # IQL inverse temperature: AWR weight exp(β A) (Table A1)
    expectile: float = 0.5  # τ of V's expectile regression (Table A1)
    adv_clip_min: float = 0.0  # clip of the AWR weight exp(β A), lower end (Table A1 "advantage clipping")
    adv_clip_max: float = 100.0  # ... upper end
    context_len: int = 8  # steps of history the nets see (Table A1 "maximum context length")
    mission_max_len: int = 24  # mission tokens kept (ours)
    step_dim: int = 64  # width of one step's encoding (ours; the paper does not give its widths)
    hidden: int = 256  # width of the MLP after the context (ours)
    grad_clip: float = 10.0  # global gradient-norm clip per network (ours, for stability)


def first_steps(window: dict[str, torch.Tensor], length: int) -> dict[str, torch.Tensor]:
    """The context of s from a window of L+1 steps (its first L steps)."""
    return {k: (v if k == "mission" else v[:, :length]) for k, v in window.items()}


class IQLAgent(nn.Module):
    """The critic (one Net: twin Q heads and a V head), its Polyak target, and the policy.

    The target critic always runs in eval mode (no dropout): it only gives the regression target
    Q'(s, a), and a target that dropped units at random would add noise to every V and π update.
    `train()` keeps it so.
    """

    def __init__(self, spec: FeatureSpec, num_actions: int, vocab_size: int, cfg: IQLConfig):
        super().__init__()
        self.cfg = cfg
        self.num_actions = num_actions

        def net(heads: dict[str, int]) -> Net:
            return Net(
                spec,
                num_actions,
                vocab_size,
                heads,
                context_len=cfg.context_len,
                mission_len=cfg.mission_max_len,
                step_dim=cfg.step_dim,
                hidden=cfg.hidden,
                dropout=cfg.dropout,
            )

        self.critic = net({"q1": num_actions, "q2": num_actions, "v": 1})
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False).eval()
        self.policy = net({"logits": num_actions})
        self.opt_critic = torch.optim.AdamW(self.critic.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.opt_policy = torch.optim.AdamW(self.policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def train(self, mode: bool = True) -> IQLAgent:
        super().train(mode)
        self.critic_target.eval()  # never dropout in the target
        return self

    # -- acting -----------------------------------------------------------------------------
    @torch.no_grad()
    def logits(self, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        was = self.policy.training
        self.policy.eval()
        out = self.policy(ctx)["logits"]
        self.policy.train(was)
        return out

    @torch.no_grad()
    def act(
        self,
        ctx: dict[str, torch.Tensor],
        greedy: bool = False,
        temperature: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        logits = self.logits(ctx)
        if greedy:
            return logits.argmax(-1)
        probs = F.softmax(logits / temperature, -1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    # -- learning ---------------------------------------------------------------------------
    def update(self, batch: dict) -> dict[str, float]:
        """One gradient step on the critic (V and Q1/Q2) and one on π, then the target update.

        `batch["window"]`: L+1 steps ending at s' (s is its first L steps).
        """
        cfg = self.cfg
        window = batch["window"]
        obs = first_steps(window, cfg.context_len)
        a = batch["action"].long()[:, None]
        r, d = batch["reward"].float(), batch["done"].float()

        with torch.no_grad():
            t = self.critic_target(obs)
            q_t = torch.min(t["q1"], t["q2"]).gather(1, a).squeeze(1)

        out, out_next = self.critic.forward_pair(window)
        v = out["v"].squeeze(1)
        next_v = out_next["v"].squeeze(1).detach()
        target = td_target(r, d, next_v, cfg.gamma)
        q1a = out["q1"].gather(1, a).squeeze(1)
        q2a = out["q2"].gather(1, a).squeeze(1)
        loss_v = expectile_loss(q_t - v, cfg.expectile)  # V: expectile regression on the target Qs
        loss_q = F.mse_loss(q1a, target) + F.mse_loss(q2a, target)  # Q: TD towards r + γ V(s')
        self.opt_critic.zero_grad(set_to_none=True)
        (loss_v + loss_q).backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.grad_clip)
        self.opt_critic.step()

        # π: advantage-weighted regression with the clipped exponentiated advantage.
        adv = q_t - v.detach()
        w = awr_weights(adv, cfg.beta, cfg.adv_clip_min, cfg.adv_clip_max)
        logp = F.log_softmax(self.policy(obs)["logits"], -1).gather(1, a).squeeze(1)
        loss_pi = -(w * logp).mean()
        self.opt_policy.zero_grad(set_to_none=True)
        loss_pi.backward()
        nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
        self.opt_policy.step()

        polyak_update(self.critic_target, self.critic, cfg.polyak)
        return {
            "loss_v": loss_v.item(),
            "loss_q": loss_q.item(),
            "loss_pi": loss_pi.item(),
            "v_mean": v.mean().item(),
            "q_mean": q1a.mean().item(),
            "adv_weight_mean": w.mean().item(),
        }

    def optim_state(self) -> dict:
        return {"critic": self.opt_critic.state_dict(), "policy": self.opt_policy.state_dict()}

    def load_optim_state(self, state: dict) -> None:
        self.opt_critic.load_state_dict(state["critic"])
        self.opt_policy.load_state_dict(state["policy"])

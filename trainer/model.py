"""The networks: a small encoder over the last `context_len` steps and the mission.

A `Net` maps a context (the last L = `context_len` steps and the mission) to named heads:

- each step, by the spec's encoder:
  - `grid` (obs symbolic): the egocentric grid as per-cell one-hot codes (object 11, colour 6,
    state 3 for minigrid's 7x7x3 encoding) through one linear layer;
  - `resnet18` (obs rgb, the paper's): the frozen ResNet-18's 512x7x7 feature map through a
    trained head, a 1x1 convolution to 64 channels and a 3x3 stride-2 one to 32 (the paper
    gives no head; this one keeps the spatial layout), flattened, one linear layer;
  - `cnn` (obs cnn): a 3-layer CNN on a downsampled RGB frame;
  plus embeddings of the heading and of the previous action. Steps before the episode start
  are zeroed (left padding);
- the mission: word embeddings at fixed positions (24 tokens), flattened, one linear layer;
- the L step vectors, concatenated in order with the mission vector, go through an MLP with
  dropout, then the heads.

With the grid this is cheap on one CPU thread (a training step of batch 128 takes ~15-25 ms);
docs/trainer.md explains the grid default against the paper's frozen ResNet-18.

The critic is one Net with heads `q1`, `q2` (twin Q heads) and `v`; the policy is a second Net
with the head `logits`. `forward_pair` encodes a window of L+1 steps once and reads the
contexts of s (steps 0..L-1) and s' (steps 1..L) from it.
"""

from __future__ import annotations

import torch
from torch import nn

from .features import FeatureSpec

MINIGRID_SIZES = (11, 6, 3)  # object type, colour, state value ranges in minigrid's encoding


def grid_sizes(spec: FeatureSpec) -> tuple[int, ...]:
    c = spec.shape[-1]
    return MINIGRID_SIZES if c == 3 else (16,) * c


class StepEncoder(nn.Module):
    limits: torch.Tensor  # buffers of the grid encoder (register_buffer), declared for the type checker
    offsets: torch.Tensor

    def __init__(self, spec: FeatureSpec, num_actions: int, dim: int):
        super().__init__()
        self.spec = spec
        self.dim = dim
        if spec.encoder == "grid":
            h, w, c = spec.shape
            sizes = grid_sizes(spec)
            self.register_buffer("limits", torch.tensor([s - 1 for s in sizes]), persistent=False)
            self.register_buffer("offsets", torch.tensor([sum(sizes[:i]) for i in range(c)]), persistent=False)
            self.codes = sum(sizes)
            self.cells = h * w
            self.proj = nn.Linear(self.cells * self.codes, dim)
        elif spec.encoder == "resnet18":
            c, h, w = spec.shape
            self.cnn = nn.Sequential(
                nn.Conv2d(c, 64, 1),
                nn.ReLU(),
                nn.Conv2d(64, 32, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                n = self.cnn(torch.zeros(1, c, h, w)).shape[1]
            self.proj = nn.Linear(n, dim)
        elif spec.encoder == "cnn":
            s = spec.shape[0]
            self.cnn = nn.Sequential(
                nn.Conv2d(3, 16, 5, stride=2, padding=2),
                nn.ReLU(),
                nn.Conv2d(16, 32, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Conv2d(32, 32, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                n = self.cnn(torch.zeros(1, 3, s, s)).shape[1]
            self.proj = nn.Linear(n, dim)
        else:
            raise ValueError(f"unknown step encoder {spec.encoder!r} (grid, resnet18 or cnn)")
        self.direction = nn.Embedding(4, dim) if spec.has_direction else None
        self.prev_action = nn.Embedding(num_actions + 1, dim)  # index num_actions: episode start

    def forward(
        self, feats: torch.Tensor, direction: torch.Tensor, prev_action: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        B, W = feats.shape[:2]
        flat = feats.reshape(B * W, *feats.shape[2:])
        if self.spec.encoder == "grid":
            idx = torch.minimum(flat.long().reshape(B * W, self.cells, -1), self.limits) + self.offsets
            onehot = torch.zeros(B * W, self.cells, self.codes)
            onehot.scatter_(2, idx, 1.0)
            x = self.proj(onehot.view(B * W, -1))
        elif self.spec.encoder == "resnet18":
            x = self.proj(self.cnn(flat.float()))
        else:
            x = self.proj(self.cnn(flat.permute(0, 3, 1, 2).float().div_(255.0)))
        x = torch.relu(x).view(B, W, self.dim)
        if self.direction is not None:
            x = x + self.direction(direction.long())
        x = x + self.prev_action(prev_action.long())
        return x * mask.unsqueeze(-1).to(x.dtype)


class MissionEncoder(nn.Module):
    def __init__(self, vocab_size: int, max_len: int, dim: int):
        super().__init__()
        self.emb = nn.Embedding(vocab_size, 16, padding_idx=0)
        self.proj = nn.Linear(max_len * 16, dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.proj(self.emb(tokens.long()).flatten(1)))


class Net(nn.Module):
    def __init__(
        self,
        spec: FeatureSpec,
        num_actions: int,
        vocab_size: int,
        heads: dict[str, int],
        context_len: int = 8,
        mission_len: int = 24,
        step_dim: int = 64,
        hidden: int = 256,
        mission_dim: int = 64,
        dropout: float = 0.1,
    ):
        super().__init__()
        self.context_len = context_len
        self.step = StepEncoder(spec, num_actions, step_dim)
        self.mission = MissionEncoder(vocab_size, mission_len, mission_dim)
        self.body = nn.Sequential(
            nn.Linear(context_len * step_dim + mission_dim, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
        )
        self.heads = nn.ModuleDict({name: nn.Linear(hidden, n) for name, n in heads.items()})

    def _steps(self, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.step(ctx["feats"], ctx["direction"], ctx["prev_action"], ctx["mask"])

    def _read(self, steps: torch.Tensor, m: torch.Tensor) -> dict[str, torch.Tensor]:
        h = self.body(torch.cat([steps.flatten(1), m], -1))
        return {name: head(h) for name, head in self.heads.items()}

    def forward(self, ctx: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Heads for contexts of exactly `context_len` steps ([B, L, ...] inputs)."""
        return self._read(self._steps(ctx), self.mission(ctx["mission"]))

    def forward_pair(self, window: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        """Heads for s and s' from one window of L+1 steps (s: steps 0..L-1, s': steps 1..L)."""
        steps = self._steps(window)
        m = self.mission(window["mission"])
        L = self.context_len
        return self._read(steps[:, :L], m), self._read(steps[:, 1 : L + 1], m)

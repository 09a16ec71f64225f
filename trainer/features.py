"""What the policy sees: a compact observation per step and the tokenised mission.

The env interface (docs/trainer.md): an observation is a dict with `rgb` (uint8 HxWx3, the
evaluator's frame), `mission` (str) and optionally `grid` (a small uint8 HxWxC symbolic array,
e.g. minigrid's 7x7x3 egocentric encoding) and `direction` (int heading). The policy uses
`grid` (+ `direction`) when the env gives it (encoder `grid`), else a downsampled `rgb` frame
(encoder `rgb`).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import numpy as np

# The fixed vocabulary of mission words (BabyAI's language); any other word is hashed into
# `hash_buckets` extra ids, so other envs' missions still tokenise deterministically.
VOCAB: tuple[str, ...] = (
    "<pad>", "<unk>", ",", "a", "the", "then", "pick", "up", "put", "next", "to", "open", "go",
    "red", "green", "blue", "purple", "yellow", "grey", "ball", "box", "key", "door", "object",
    "it", "and", "after", "you", "in", "front", "of", "behind", "on", "your", "left", "right",
)

_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")


class MissionTokenizer:
    def __init__(self, max_len: int = 24, hash_buckets: int = 256, vocab: tuple[str, ...] = VOCAB):
        self.vocab = vocab
        self.index = {w: i for i, w in enumerate(vocab)}
        self.max_len = max_len
        self.hash_buckets = hash_buckets
        self.size = len(vocab) + hash_buckets
        self._cache: dict[str, np.ndarray] = {}

    def word_id(self, word: str) -> int:
        if word in self.index:
            return self.index[word]
        if self.hash_buckets <= 0:
            return self.index["<unk>"]
        return len(self.vocab) + zlib.crc32(word.encode()) % self.hash_buckets

    def encode(self, text: str) -> np.ndarray:
        """int64 [max_len], 0-padded at the end (a longer mission is cut)."""
        hit = self._cache.get(text)
        if hit is not None:
            return hit
        ids = [self.word_id(w) for w in _WORD.findall(text.lower())][: self.max_len]
        out = np.zeros(self.max_len, dtype=np.int64)
        out[: len(ids)] = ids
        self._cache[text] = out
        return out


@dataclass(frozen=True)
class FeatureSpec:
    """Shapes of the per-step features the buffer stores and the encoder reads."""

    encoder: str  # "grid" or "rgb"
    shape: tuple[int, ...]  # grid: (H, W, C) symbolic; rgb: (S, S, 3) downsampled frame
    has_direction: bool

    def to_dict(self) -> dict:
        return {"encoder": self.encoder, "shape": list(self.shape), "has_direction": self.has_direction}

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        return cls(d["encoder"], tuple(d["shape"]), bool(d["has_direction"]))


def infer_spec(obs: dict, encoder: str = "auto", rgb_size: int = 56) -> FeatureSpec:
    if encoder == "auto":
        encoder = "grid" if "grid" in obs else "rgb"
    if encoder == "grid":
        if "grid" not in obs:
            raise ValueError("encoder 'grid' needs a `grid` entry in the observation")
        shape = tuple(np.asarray(obs["grid"]).shape)
    elif encoder == "rgb":
        if "rgb" not in obs:
            raise ValueError("encoder 'rgb' needs an `rgb` entry in the observation")
        shape = (rgb_size, rgb_size, 3)
    else:
        raise ValueError(f"unknown encoder {encoder!r} (auto, grid or rgb)")
    return FeatureSpec(encoder, shape, "direction" in obs)


def downsample(frame: np.ndarray, size: int) -> np.ndarray:
    """Area-average an HxWx3 uint8 frame to size x size (nearest crop to a multiple first)."""
    frame = np.asarray(frame)
    h, w = frame.shape[:2]
    fy, fx = max(1, h // size), max(1, w // size)
    crop = frame[: fy * size, : fx * size]
    if crop.shape[0] < size or crop.shape[1] < size:  # smaller than the target: nearest upsample
        ys = np.linspace(0, h - 1, size).astype(int)
        xs = np.linspace(0, w - 1, size).astype(int)
        return frame[ys][:, xs].astype(np.uint8)
    return crop.reshape(size, fy, size, fx, 3).mean(axis=(1, 3)).astype(np.uint8)


def step_features(obs: dict, spec: FeatureSpec) -> tuple[np.ndarray, int]:
    """(features uint8 [*spec.shape], direction int) of one observation."""
    if spec.encoder == "grid":
        feat = np.asarray(obs["grid"], dtype=np.uint8)
    else:
        feat = downsample(obs["rgb"], spec.shape[0])
    direction = int(obs.get("direction", 0)) if spec.has_direction else 0
    return feat, direction

"""What the policy sees: per-step features and the tokenised mission.

The env interface (docs/trainer.md): an observation is a dict with `rgb` (uint8 HxWx3, the
evaluator's frame), `mission` (str) and optionally `grid` (a small uint8 HxWxC symbolic array,
e.g. minigrid's 7x7x3 egocentric encoding) and `direction` (int heading). The config's `obs`
picks the per-step features (the spec's `encoder`):

- `symbolic` -> `grid`: the env's grid as is (uint8 HxWxC), plus the heading;
- `rgb` -> `resnet18`: the frame through the frozen ResNet-18 (trainer/resnet.py), float16
  512x7x7, the paper's observation (Appendix A.2);
- `cnn` -> `cnn`: the frame downsampled to `rgb_size`, for a small CNN trained with the nets.

`Featurizer` turns a batch of observations into features at once (the ResNet runs batched).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import numpy as np

# The fixed vocabulary of mission words (BabyAI's language); any other word is hashed into
# `hash_buckets` extra ids, so other envs' missions still tokenise deterministically.
VOCAB: tuple[str, ...] = (
    "<pad>",
    "<unk>",
    ",",
    "a",
    "the",
    "then",
    "pick",
    "up",
    "put",
    "next",
    "to",
    "open",
    "go",
    "red",
    "green",
    "blue",
    "purple",
    "yellow",
    "grey",
    "ball",
    "box",
    "key",
    "door",
    "object",
    "it",
    "and",
    "after",
    "you",
    "in",
    "front",
    "of",
    "behind",
    "on",
    "your",
    "left",
    "right",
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


ENCODER_OF_OBS = {"symbolic": "grid", "rgb": "resnet18", "cnn": "cnn"}


@dataclass(frozen=True)
class FeatureSpec:
    """Shapes of the per-step features the buffer stores and the encoder reads."""

    encoder: str  # grid | resnet18 | cnn
    shape: tuple[int, ...]  # grid: (H, W, C) symbolic; resnet18: (512, 7, 7); cnn: (S, S, 3) frame
    has_direction: bool

    @property
    def dtype(self) -> type:
        return np.float16 if self.encoder == "resnet18" else np.uint8

    def to_dict(self) -> dict:
        return {"encoder": self.encoder, "shape": list(self.shape), "has_direction": self.has_direction}

    @classmethod
    def from_dict(cls, d: dict) -> FeatureSpec:
        return cls(d["encoder"], tuple(d["shape"]), bool(d["has_direction"]))


def infer_spec(obs: dict, obs_kind: str = "symbolic", rgb_size: int = 56) -> FeatureSpec:
    """The features of config `obs` (symbolic | rgb | cnn) for an env whose observations look like `obs`."""
    if obs_kind not in ENCODER_OF_OBS:
        raise ValueError(f"obs must be symbolic, rgb or cnn, not {obs_kind!r}")
    if obs_kind == "symbolic":
        if "grid" not in obs:
            raise ValueError(
                "obs=symbolic needs a `grid` entry in the env's observations: this env has none; "
                "use --obs rgb (the paper's frozen ResNet-18, with --encoder-weights) or --obs cnn "
                "(a small CNN trained from scratch on the frames)"
            )
        return FeatureSpec("grid", tuple(np.asarray(obs["grid"]).shape), "direction" in obs)
    if "rgb" not in obs:
        raise ValueError(f"obs={obs_kind} needs an `rgb` frame in the env's observations")
    if obs_kind == "rgb":
        from .resnet import FEATURE_SHAPE

        return FeatureSpec("resnet18", FEATURE_SHAPE, "direction" in obs)
    return FeatureSpec("cnn", (rgb_size, rgb_size, 3), "direction" in obs)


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
    """(features [*spec.shape], direction int) of one observation (grid and cnn; resnet18: Featurizer)."""
    if spec.encoder == "grid":
        feat = np.asarray(obs["grid"], dtype=np.uint8)
    elif spec.encoder == "cnn":
        feat = downsample(obs["rgb"], spec.shape[0])
    else:
        raise ValueError("resnet18 features come from a Featurizer (batched), not step_features")
    direction = int(obs.get("direction", 0)) if spec.has_direction else 0
    return feat, direction


class Featurizer:
    """Features of many observations at once: [N, *spec.shape] (spec.dtype) and headings [N].

    With the `resnet18` encoder the frames go through the frozen ResNet-18 in one batch.
    """

    def __init__(self, spec: FeatureSpec, encoder=None):
        if spec.encoder == "resnet18" and encoder is None:
            raise ValueError("resnet18 features need the frozen encoder (trainer.resnet.FrozenResNet18)")
        self.spec, self.encoder = spec, encoder

    def __call__(self, observations: list[dict]) -> tuple[np.ndarray, np.ndarray]:
        spec = self.spec
        dirs = np.array([int(o.get("direction", 0)) if spec.has_direction else 0 for o in observations], np.int64)
        if spec.encoder == "resnet18":
            return self.encoder.encode([np.asarray(o["rgb"], np.uint8) for o in observations]), dirs
        return np.stack([step_features(o, spec)[0] for o in observations]), dirs

"""Small synthetic trajectories for tests and benchmarks: frames, PNGs, `.npz` uploads, actions."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image


def make_frames(n: int, size: tuple[int, int] = (48, 64), seed: int = 0) -> np.ndarray:
    """n distinct RGB frames [n, H, W, 3]: a moving square on a gradient."""
    h, w = size
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, h, w, 3), np.uint8)
    frames[..., 0] = np.linspace(0, 120, w, dtype=np.uint8)[None, :]
    frames[..., 2] = rng.integers(0, 60)
    for t in range(n):
        y, x = (t * 3) % (h - 8), (t * 5) % (w - 8)
        frames[t, y : y + 8, x : x + 8] = (255, 255, 0)
    return frames


def png_bytes(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def npz_bytes(frames: np.ndarray, actions: list[str], instruction: str | None = "pick up the ball") -> bytes:
    """An upload in the `.npz` form: `frames`, `actions` and (unless None) `instruction`."""
    buf = io.BytesIO()
    arrays = {"frames": frames, "actions": np.array(actions, dtype=str)}
    if instruction is not None:
        arrays["instruction"] = np.array(instruction)
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def action_names(n: int) -> list[str]:
    cycle = ["MoveAhead", "RotateLeft", "MoveAhead", "RotateRight", "Pickup", "Toggle"]
    return [cycle[i % len(cycle)] for i in range(n)]

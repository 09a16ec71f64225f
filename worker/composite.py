"""The composite image Ω of one segment: its frames in a grid, in temporal order, each labelled.

Frames go left to right, top to bottom, on a near-square grid; the whole is scaled down (never
up) so that its longest side is at most `max_side`. Labels `t=12` sit in a white box in each
tile's top-left corner, scaled with the tile so they stay legible.
"""

from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

# Bump when the drawing changes: the answer cache keys composites by their inputs and this.
COMPOSITE_VERSION = 1
GAP = 4  # pixels of white between tiles, so frames read as separate pictures
FONT = cv2.FONT_HERSHEY_SIMPLEX


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) of a near-square grid for n frames."""
    cols = math.ceil(math.sqrt(n))
    return math.ceil(n / cols), cols


def _label(tile: np.ndarray, text: str) -> None:
    h = tile.shape[0]
    scale = max(0.4, h / 224 * 0.8)
    thickness = max(1, round(scale * 2))
    (tw, th), base = cv2.getTextSize(text, FONT, scale, thickness)
    pad = max(2, round(scale * 4))
    cv2.rectangle(tile, (0, 0), (tw + 2 * pad, th + base + 2 * pad), (255, 255, 255), thickness=-1)
    cv2.putText(tile, text, (pad, th + pad), FONT, scale, (0, 0, 0), thickness, cv2.LINE_AA)


def build_composite(
    frames: Sequence[np.ndarray], timesteps: Sequence[int] | None, max_side: int
) -> np.ndarray:
    """One BGR image of `frames` (BGR, one size); `timesteps=None` draws no labels (the ablation)."""
    n = len(frames)
    rows, cols = grid_shape(n)
    h, w = frames[0].shape[:2]
    scale = min(1.0, (max_side - GAP * (cols - 1)) / (cols * w), (max_side - GAP * (rows - 1)) / (rows * h))
    th, tw = max(1, int(h * scale)), max(1, int(w * scale))
    canvas = np.full((rows * th + GAP * (rows - 1), cols * tw + GAP * (cols - 1), 3), 255, np.uint8)
    for i, frame in enumerate(frames):
        tile = frame if (th, tw) == (h, w) else cv2.resize(frame, (tw, th), interpolation=cv2.INTER_AREA)
        tile = np.ascontiguousarray(tile)
        if timesteps is not None:
            _label(tile, f"t={timesteps[i]}")
        r, c = divmod(i, cols)
        y, x = r * (th + GAP), c * (tw + GAP)
        canvas[y : y + th, x : x + tw] = tile
    return canvas


def encode_image(image: np.ndarray, fmt: str) -> bytes:
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90]) if fmt == "jpeg" else (".png", [])
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError("the composite image could not be encoded")
    return buf.tobytes()


def decode_frames(encoded: Sequence[bytes]) -> list[np.ndarray]:
    frames = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in encoded]
    if any(f is None for f in frames):
        raise ValueError("a stored frame could not be decoded")
    return frames

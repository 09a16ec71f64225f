"""The composite image Ω of one segment: its frames in a grid, in temporal order, each labelled.

Frames go left to right, top to bottom, on a near-square grid; the whole is scaled down (never
up) so that its longest side is at most `max_side`. A label `t=12` sits in a white band above
each frame, never on it: every pixel of every frame reaches the VLM (scaled only when the grid
must shrink to fit). With `timesteps=None` (the ablation) there is no band and no label.
"""

from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

# Bump when the drawing changes: the answer cache keys composites by their inputs and this.
COMPOSITE_VERSION = 2
GAP = 4  # pixels of white between tiles, so frames read as separate pictures
FONT = cv2.FONT_HERSHEY_SIMPLEX


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) of a near-square grid for n frames."""
    cols = math.ceil(math.sqrt(n))
    return math.ceil(n / cols), cols


def _font(tile_h: int) -> tuple[float, int, int]:
    """(font scale, stroke, padding) of a label for a tile `tile_h` high: legible, scaled with the tile."""
    scale = max(0.4, tile_h / 224 * 0.8)
    return scale, max(1, round(scale * 2)), max(2, round(scale * 4))


def band_height(tile_h: int) -> int:
    """Height of the label band above a tile; it grows with the tile, never shrinks as it grows."""
    scale, thickness, pad = _font(tile_h)
    (_, th), base = cv2.getTextSize("t=0", FONT, scale, thickness)
    return th + base + 2 * pad


def _band(text: str, tile_h: int, tile_w: int, height: int) -> np.ndarray:
    """A white band with `text` in black; text wider than the tile is shrunk, then clipped to the band."""
    band = np.full((height, tile_w, 3), 255, np.uint8)
    scale, thickness, pad = _font(tile_h)
    (tw, th), _ = cv2.getTextSize(text, FONT, scale, thickness)
    if tw > tile_w - 2 * pad:
        scale = max(0.25, scale * (tile_w - 2 * pad) / tw)
        thickness = max(1, round(scale * 2))
        (_, th), _ = cv2.getTextSize(text, FONT, scale, thickness)
    cv2.putText(band, text, (pad, pad + th), FONT, scale, (0, 0, 0), thickness, cv2.LINE_AA)
    return band


def _tile_size(h: int, w: int, rows: int, cols: int, max_side: int, labelled: bool) -> tuple[int, int, int]:
    """(tile height, tile width, band height): the largest tiles (at most 1:1) whose grid fits `max_side`."""

    def fit(band: int) -> float:
        usable_h = max(rows, max_side - GAP * (rows - 1) - rows * band)  # at least 1 px a row
        return min(1.0, (max_side - GAP * (cols - 1)) / (cols * w), usable_h / (rows * h))

    scale = fit(0)
    if labelled:  # the band shrinks with the tile, so a second fit that leaves room for it holds
        scale = fit(band_height(max(1, int(h * scale))))
    th, tw = max(1, int(h * scale)), max(1, int(w * scale))
    if not labelled:
        return th, tw, 0
    # Only a `max_side` too small for legible labels gets here with too little room: thinner bands.
    return th, tw, max(1, min(band_height(th), (max_side - GAP * (rows - 1)) // rows - th))


def build_composite(frames: Sequence[np.ndarray], timesteps: Sequence[int] | None, max_side: int) -> np.ndarray:
    """One BGR image of `frames` (BGR, one size); `timesteps=None` draws no labels (the ablation)."""
    n = len(frames)
    rows, cols = grid_shape(n)
    h, w = frames[0].shape[:2]
    th, tw, bh = _tile_size(h, w, rows, cols, max_side, timesteps is not None)
    pitch_y, pitch_x = bh + th + GAP, tw + GAP
    canvas = np.full((rows * pitch_y - GAP, cols * pitch_x - GAP, 3), 255, np.uint8)
    for i, frame in enumerate(frames):
        tile = frame if (th, tw) == (h, w) else cv2.resize(frame, (tw, th), interpolation=cv2.INTER_AREA)
        r, c = divmod(i, cols)
        y, x = r * pitch_y, c * pitch_x
        if timesteps is not None:
            canvas[y : y + bh, x : x + tw] = _band(f"t={timesteps[i]}", th, tw, bh)
        canvas[y + bh : y + bh + th, x : x + tw] = tile
    return canvas


def changed_frames(frames: Sequence[np.ndarray], tolerance: float = 0.0) -> list[int]:
    """The indices of the frames frame_selection="changed" keeps: the first, then each frame that
    differs from the last kept one (tolerance 0: any pixel differs; above 0: the mean absolute
    difference over all pixels and channels, in 0-255 levels, is above `tolerance`).

    Compared with the last kept frame, not the one just before, so slow drift under the tolerance
    cannot add up to a change that is never shown.
    """
    kept = [0]
    for i in range(1, len(frames)):
        last, frame = frames[kept[-1]], frames[i]
        if tolerance == 0:
            changed = not np.array_equal(last, frame)
        else:
            changed = float(cv2.absdiff(last, frame).mean()) > tolerance
        if changed:
            kept.append(i)
    return kept


def encode_image(image: np.ndarray, fmt: str, jpeg_quality: int = 90) -> bytes:
    """The composite as sent: JPEG at `jpeg_quality` (ALVA_COMPOSITE_JPEG_QUALITY), or PNG."""
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]) if fmt == "jpeg" else (".png", [])
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError("the composite image could not be encoded")
    return buf.tobytes()


def decode_frames(encoded: Sequence[bytes]) -> list[np.ndarray]:
    decoded = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in encoded]
    frames = [f for f in decoded if f is not None]
    if len(frames) != len(decoded):
        raise ValueError("a stored frame could not be decoded")
    return frames

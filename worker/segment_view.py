"""What the VLM sees of one segment: the frames its composite Ω shows, their labels, and Ω itself.

Shared by Stage 1 (worker/jobs.py) and the one-stage call (worker/one_stage.py), and by
bench/image_tokens.py, which measures what is sent. With `frame_selection: "all"` (the default,
the paper's) every frame of the segment is shown. With `"changed"` a frame that shows no change
from the last kept frame (ALVA_FRAME_CHANGE_TOLERANCE) is left out; the kept frames keep their
true timestep labels, and the prompts' action lists note each merge (worker/prompts.py).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from alva.settings import Settings
from worker.composite import COMPOSITE_VERSION, build_composite, changed_frames, decode_frames, encode_image


@dataclass(frozen=True)
class SegmentView:
    """One segment as the VLM sees it. `merged`: the frames (absolute indices) left out."""

    start: int
    end: int
    encoded: list[bytes]  # the kept frames, as stored
    timesteps: list[int] | None  # the kept frames' labels; None without use_timesteps (no labels)
    merged: frozenset[int]
    layout: bytes  # everything but the frames that decides the composite (part of the cache key)
    decoded: list[np.ndarray] | None = None  # the kept frames, when selection already decoded them

    @property
    def content(self) -> list[bytes]:
        """What determines the composite: its layout and the kept frames' bytes (for the cache key)."""
        return [self.layout, *self.encoded]

    def image(self, settings: Settings) -> bytes:
        """The composite Ω, encoded as sent."""
        frames = self.decoded if self.decoded is not None else decode_frames(self.encoded)
        composite = build_composite(frames, self.timesteps, settings.composite_max_side)
        return encode_image(composite, settings.composite_format, settings.composite_jpeg_quality)


def view_segment(encoded: list[bytes], start: int, end: int, options: dict, settings: Settings) -> SegmentView:
    """The view of frames start..end (`encoded`, as stored) under a record's options."""
    selection = options.get("frame_selection", "all")  # records from before the option: all
    decoded = None
    kept = list(range(len(encoded)))
    if selection == "changed":
        decoded = decode_frames(encoded)
        kept = changed_frames(decoded, settings.frame_change_tolerance)
        decoded = [decoded[i] for i in kept]
    frames = [start + i for i in kept]
    timesteps = frames if options["use_timesteps"] else None
    layout = [
        COMPOSITE_VERSION,
        settings.composite_max_side,
        settings.composite_format,
        settings.composite_jpeg_quality,
        timesteps,
    ]
    return SegmentView(
        start=start,
        end=end,
        encoded=[encoded[i] for i in kept],
        timesteps=timesteps,
        merged=frozenset(range(start, end + 1)) - set(frames),
        layout=json.dumps(layout).encode(),
        decoded=decoded,
    )

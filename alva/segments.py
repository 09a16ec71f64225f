"""The segment rule (docs/design.md, "Segments").

`segment_length` F counts frames. Consecutive segments share their boundary frame, so every
transition (I_t, u_t, I_{t+1}) lies in exactly one segment: segment k covers frames
k(F-1) ... min(k(F-1)+F-1, T).
"""

from __future__ import annotations

from typing import NamedTuple


class Segment(NamedTuple):
    index: int  # type: ignore[assignment]  # shadows tuple.index on purpose: segments are read as `seg.index`
    frame_start: int  # first frame, inclusive
    frame_end: int  # last frame, inclusive; actions frame_start .. frame_end-1 lie inside


def split_segments(num_frames: int, segment_length: int) -> list[Segment]:
    """Segments of a trajectory of `num_frames` frames (T = num_frames - 1 actions)."""
    if num_frames < 2:
        raise ValueError("a trajectory needs at least 2 frames (1 action)")
    if segment_length < 2:
        raise ValueError("segment_length must be at least 2 frames")
    last = num_frames - 1
    step = segment_length - 1
    return [Segment(k, start, min(start + step, last)) for k, start in enumerate(range(0, last, step))]

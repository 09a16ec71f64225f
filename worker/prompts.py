"""The prompt constructors Ψ_S (Stage 1) and Ψ_C (Stage 2), filled from the files in prompts/."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from importlib import resources


@lru_cache
def templates() -> dict[str, str]:
    folder = resources.files("prompts")
    return {p.name: p.read_text(encoding="utf-8") for p in sorted(folder.iterdir(), key=lambda p: p.name) if p.name.endswith(".txt")}


@lru_cache
def prompt_version() -> str:
    """A hash of the templates: recorded in every result, so a score traces to its prompts."""
    digest = hashlib.sha256()
    for name, text in templates().items():
        digest.update(name.encode() + b"\0" + text.encode() + b"\0")
    return digest.hexdigest()[:12]


def stage1_prompt(
    instruction: str,
    actions: list[str],
    frame_start: int,
    frame_end: int,
    segment_index: int,
    use_actions: bool = True,
    use_timesteps: bool = True,
) -> str:
    """Ψ_S for one segment; `actions` are the segment's own actions u_start … u_end-1."""
    t = templates()
    actions_block = ""
    if use_actions:
        if use_timesteps:
            lines = [f"- t={frame_start + i} -> t={frame_start + i + 1}: {a}" for i, a in enumerate(actions)]
        else:
            lines = [f"{i + 1}. {a}" for i, a in enumerate(actions)]
        actions_block = t["stage1_actions.txt"].format(action_lines="\n".join(lines))
    return t["stage1_summary.txt"].format(
        instruction=instruction,
        num_frames=frame_end - frame_start + 1,
        frame_start=frame_start,
        frame_end=frame_end,
        segment_number=segment_index + 1,
        timestep_note=", each labelled with its timestep t" if use_timesteps else "",
        actions_block=actions_block,
    )


def stage2_prompt(instruction: str, segments: list[tuple[int, int, str]]) -> str:
    """Ψ_C from the ordered (frame_start, frame_end, summary) of every segment."""
    summaries = "\n\n".join(
        f"Segment {k + 1} (timesteps {start}-{end}): {summary.strip()}" for k, (start, end, summary) in enumerate(segments)
    )
    return templates()["stage2_score.txt"].format(
        instruction=instruction, num_segments=len(segments), summaries=summaries
    )

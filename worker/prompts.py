"""The prompt constructors Ψ_S (Stage 1), Ψ_C (Stage 2) and Ψ_P (preference), filled from prompts/.

User text and model text never shape a prompt's structure:
- the instruction goes in as one JSON string literal (quoted, with quotes, backslashes, line
  breaks and control characters escaped), so it is always exactly one line;
- an action name goes on its own line of the action list, its control characters escaped (the
  API refuses them; this is the second line of defence);
- a summary (the VLM's own Stage-1 output) goes in a fence of backticks longer than any run of
  backticks inside it, so no line of it can close the fence, and its line breaks are normalised
  to "\\n" and its other control characters escaped.
With `use_timesteps=false` no frame index reaches a prompt: no "timesteps a to b", no `t=`, and
segment headers without frame ranges.
"""

from __future__ import annotations

import hashlib
import json
import re
from functools import lru_cache
from importlib import resources

from prompts import CONTROL_CHARS, DEFAULT_SCENE, SCENES

LINE_BREAK = re.compile(r"\r\n|[\r\n\x0b\x0c\x1c-\x1e\x85\u2028\u2029]")
BACKTICKS = re.compile("`+")


@lru_cache
def templates() -> dict[str, str]:
    folder = resources.files("prompts")
    return {
        p.name: p.read_text(encoding="utf-8")
        for p in sorted(folder.iterdir(), key=lambda p: p.name)
        if p.name.endswith(".txt")
    }


@lru_cache
def prompt_version() -> str:
    """A hash of the templates (scenes included): recorded in every result, so a score traces to its prompts."""
    digest = hashlib.sha256()
    for name, text in templates().items():
        digest.update(name.encode() + b"\0" + text.encode() + b"\0")
    return digest.hexdigest()[:12]


def scene(name: str = DEFAULT_SCENE) -> dict[str, str]:
    """The template variables of a scene: `scene_setting`, `scene_view`, `scene_changes`."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; the scenes are {', '.join(SCENES)}")
    values = {}
    for line in templates()[f"scene_{name}.txt"].splitlines():
        if line.strip():
            key, _, value = line.partition(":")
            values[f"scene_{key.strip()}"] = value.strip()
    return values


def quoted(text: str) -> str:
    """User text as one JSON string literal: delimited, escaped, always one line.

    JSON escapes quotes, backslashes and C0 controls but leaves DEL, C1 and U+2028/U+2029 as they
    are, so those are escaped too.
    """
    return escape_controls(json.dumps(text, ensure_ascii=False))


def escape_controls(text: str) -> str:
    """Control characters and line separators as visible `\\uXXXX` escapes."""
    return CONTROL_CHARS.sub(lambda m: f"\\u{ord(m.group()):04x}", text)


def fenced(text: str) -> str:
    """Model text in a backtick fence that no line of it can close (longer than any run inside)."""
    lines = LINE_BREAK.sub("\n", text.strip())
    body = "\n".join(escape_controls(line) for line in lines.split("\n"))
    longest = max((len(run) for run in BACKTICKS.findall(body)), default=0)
    fence = "`" * max(3, longest + 1)
    return f"{fence}\n{body}\n{fence}"


def format_summaries(segments: list[tuple[int, int, str]], use_timesteps: bool = True) -> str:
    """The ordered segment summaries of Ψ_C and Ψ_P: a header line each, then its fenced text."""
    blocks = []
    for k, (start, end, summary) in enumerate(segments):
        header = f"Segment {k + 1} (timesteps {start}-{end}):" if use_timesteps else f"Segment {k + 1}:"
        blocks.append(f"{header}\n{fenced(summary)}")
    return "\n\n".join(blocks)


def stage1_prompt(
    instruction: str,
    actions: list[str],
    frame_start: int,
    frame_end: int,
    segment_index: int,
    use_actions: bool = True,
    use_timesteps: bool = True,
    scene_name: str = DEFAULT_SCENE,
) -> str:
    """Ψ_S for one segment; `actions` are the segment's own actions u_start … u_end-1."""
    t = templates()
    actions_block = ""
    if use_actions:
        names = [escape_controls(a) for a in actions]
        if use_timesteps:
            lines = [f"- t={frame_start + i} -> t={frame_start + i + 1}: {a}" for i, a in enumerate(names)]
        else:
            lines = [f"{i + 1}. {a}" for i, a in enumerate(names)]
        actions_block = t["stage1_actions.txt"].format(action_lines="\n".join(lines))
    return t["stage1_summary.txt"].format(
        instruction=quoted(instruction),
        num_frames=frame_end - frame_start + 1,
        frame_range=f" (timesteps {frame_start} to {frame_end})" if use_timesteps else "",
        segment_number=segment_index + 1,
        timestep_note=", each labelled with its timestep t" if use_timesteps else "",
        actions_block=actions_block,
        **scene(scene_name),
    )


def stage2_prompt(
    instruction: str, segments: list[tuple[int, int, str]], use_timesteps: bool = True, scene_name: str = DEFAULT_SCENE
) -> str:
    """Ψ_C from the ordered (frame_start, frame_end, summary) of every segment."""
    return templates()["stage2_score.txt"].format(
        instruction=quoted(instruction),
        num_segments=len(segments),
        summaries=format_summaries(segments, use_timesteps),
        **scene(scene_name),
    )


def explain_prompt(
    instruction: str, segments: list[tuple[int, int, str]], use_timesteps: bool = True, scene_name: str = DEFAULT_SCENE
) -> str:
    """Which segment first went wrong (`options.explain`), from the same ordered summaries as Ψ_C."""
    return templates()["stage2_explain.txt"].format(
        instruction=quoted(instruction),
        num_segments=len(segments),
        summaries=format_summaries(segments, use_timesteps),
        **scene(scene_name),
    )


def compare_prompt(
    instruction: str,
    segments_a: list[tuple[int, int, str]],
    segments_b: list[tuple[int, int, str]],
    use_timesteps: bool = True,
    scene_name: str = DEFAULT_SCENE,
) -> str:
    """Ψ_P from the ordered (frame_start, frame_end, summary) of both trajectories' segments."""
    return templates()["stage2_compare.txt"].format(
        instruction=quoted(instruction),
        num_segments_a=len(segments_a),
        summaries_a=format_summaries(segments_a, use_timesteps),
        num_segments_b=len(segments_b),
        summaries_b=format_summaries(segments_b, use_timesteps),
        **scene(scene_name),
    )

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

`prompt_variant` picks a set of templates (prompts/__init__.py `PROMPT_VARIANTS`): "paper" is the
files in prompts/, any other is prompts/variants/<name>/ over them. Ψ_S and the one-stage prompt
come in two parts (`*_parts`): their first paragraph (up to the first blank line) holds only what
every segment of an episode shares (the scene, the instruction), and the openai provider sends it
as its own text part before the rest and the images, so a provider's prefix cache can serve it.
"""

from __future__ import annotations

import hashlib
import json
import re
from functools import lru_cache
from importlib import resources

from prompts import CONTROL_CHARS, DEFAULT_SCENE, DEFAULT_VARIANT, PROMPT_VARIANTS, SCENES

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
def _variant_files(variant: str) -> dict[str, str]:
    if variant not in PROMPT_VARIANTS:
        raise ValueError(f"unknown prompt variant {variant!r}; the variants are {', '.join(PROMPT_VARIANTS)}")
    if variant == DEFAULT_VARIANT:
        return {}
    folder = resources.files("prompts") / "variants" / variant
    return {p.name: p.read_text(encoding="utf-8") for p in folder.iterdir() if p.name.endswith(".txt")}


def variant_templates(variant: str = DEFAULT_VARIANT) -> dict[str, str]:
    """The templates of a prompt variant: prompts/*.txt with the variant's own files in their place."""
    return {**templates(), **_variant_files(variant)}


@lru_cache
def prompt_version(variant: str = DEFAULT_VARIANT) -> str:
    """A hash of the templates a variant uses (scenes included): recorded in every result, so a
    score traces to its prompts."""
    digest = hashlib.sha256()
    for name, text in sorted(variant_templates(variant).items()):
        digest.update(name.encode() + b"\0" + text.encode() + b"\0")
    return digest.hexdigest()[:12]


def split_shared(template: str) -> tuple[str, str]:
    """A template as (its first paragraph with the blank line after it, the rest): the shared prefix."""
    head, sep, rest = template.partition("\n\n")
    return head + sep, rest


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


def merge_note(use_timesteps: bool, t: int) -> str:
    """What an action line says when the frame after it was left out (frame_selection="changed")."""
    return (
        f" (no visible change: frame t={t} is left out)"
        if use_timesteps
        else " (no visible change: its frame is left out)"
    )


def selection_note(merged: bool, use_actions: bool) -> str:
    if not merged:
        return ""
    where = " The action list marks where." if use_actions else ""
    return f" Frames that show no change from the frame before them are left out.{where}"


def action_lines(
    actions: list[str], frame_start: int, use_timesteps: bool, merged: frozenset[int] = frozenset()
) -> str:
    """One line per action u_start …; `merged` holds the frames (absolute indices) left out."""
    lines = []
    for i, name in enumerate(escape_controls(a) for a in actions):
        t = frame_start + i
        line = f"- t={t} -> t={t + 1}: {name}" if use_timesteps else f"{i + 1}. {name}"
        lines.append(line + (merge_note(use_timesteps, t + 1) if t + 1 in merged else ""))
    return "\n".join(lines)


def stage1_parts(
    instruction: str,
    actions: list[str],
    frame_start: int,
    frame_end: int,
    segment_index: int,
    use_actions: bool = True,
    use_timesteps: bool = True,
    scene_name: str = DEFAULT_SCENE,
    variant: str = DEFAULT_VARIANT,
    merged: frozenset[int] = frozenset(),
) -> tuple[str, str]:
    """Ψ_S for one segment as (the episode's shared prefix, the segment's own part).

    `actions` are the segment's own actions u_start … u_end-1; `merged` the frames left out of its
    composite (frame_selection="changed"), which the action list notes and the frame count omits.
    """
    t = variant_templates(variant)
    actions_block = ""
    if use_actions:
        lines = action_lines(actions, frame_start, use_timesteps, merged)
        actions_block = t["stage1_actions.txt"].format(action_lines=lines)
    values = dict(
        instruction=quoted(instruction),
        num_frames=frame_end - frame_start + 1 - len(merged),
        frame_range=f" (timesteps {frame_start} to {frame_end})" if use_timesteps else "",
        segment_number=segment_index + 1,
        timestep_note=", each labelled with its timestep t" if use_timesteps else "",
        selection_note=selection_note(bool(merged), use_actions),
        actions_block=actions_block,
        **scene(scene_name),
    )
    shared, own = split_shared(t["stage1_summary.txt"])
    return shared.format(**values), own.format(**values)


def stage1_prompt(*args, **kwargs) -> str:
    """Ψ_S for one segment as one text (the arguments of `stage1_parts`)."""
    return "".join(stage1_parts(*args, **kwargs))


def one_stage_parts(
    instruction: str,
    segments: list[tuple[int, int, frozenset[int]]],
    actions: list[str],
    use_actions: bool = True,
    use_timesteps: bool = True,
    scene_name: str = DEFAULT_SCENE,
    variant: str = DEFAULT_VARIANT,
) -> tuple[str, str]:
    """The one-stage prompt (mode="one-stage") as (shared prefix, rest): every segment's header and
    action list, from its (frame_start, frame_end, frames left out); one image per segment follows."""
    t = variant_templates(variant)
    blocks = []
    for k, (start, end, merged) in enumerate(segments):
        header = (
            f"Segment {k + 1} (timesteps {start}-{end}), image {k + 1}:"
            if use_timesteps
            else f"Segment {k + 1}, image {k + 1}:"
        )
        block = header
        if use_actions:
            lines = action_lines(actions[start:end], start, use_timesteps, merged)
            block += t["stage1_actions.txt"].format(action_lines=lines).rstrip("\n")
        blocks.append(block)
    values = dict(
        instruction=quoted(instruction),
        num_segments=len(segments),
        timestep_note=", each labelled with its timestep t" if use_timesteps else "",
        selection_note=selection_note(any(m for _, _, m in segments), use_actions),
        segments_block="\n" + "\n\n".join(blocks) + "\n",
        **scene(scene_name),
    )
    shared, own = split_shared(t["one_stage.txt"])
    return shared.format(**values), own.format(**values)


def stage2_prompt(
    instruction: str,
    segments: list[tuple[int, int, str]],
    use_timesteps: bool = True,
    scene_name: str = DEFAULT_SCENE,
    variant: str = DEFAULT_VARIANT,
) -> str:
    """Ψ_C from the ordered (frame_start, frame_end, summary) of every segment."""
    return variant_templates(variant)["stage2_score.txt"].format(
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

"""The two request forms of POST /assess (multipart and JSON) turned into one checked Trajectory.

The cheap checks (fields, instruction, actions, options, counts, headers) come first: no frame is
decoded for a request that they refuse.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

from starlette.datastructures import FormData, UploadFile

from alva.settings import Settings
from service.errors import InvalidTrajectory
from service.trajectory import (
    NpzUpload,
    Options,
    PixelBudget,
    Trajectory,
    check_consistent,
    check_count,
    check_frame_count,
    decode_video,
    parse_actions,
    parse_instruction,
    parse_options,
    read_image,
)

FRAME_SOURCES = ("frames", "video", "trajectory")
FORM_FIELDS = {"instruction", "actions", "options", *FRAME_SOURCES}
JSON_FIELDS = {"instruction", "actions", "frames", "options"}
ONE_SOURCE = (
    "send exactly one of: frames (one file part per frame, PNG or JPEG, in order), "
    "video (one video file) or trajectory (one .npz)"
)


def _file_part(part: Any, field: str) -> UploadFile:
    if not isinstance(part, UploadFile):
        raise InvalidTrajectory(f"{field}: expected a file part (curl -F {field}=@file), got a text field")
    return part


def _file_bytes(part: Any, field: str) -> bytes:
    part = _file_part(part, field)
    part.file.seek(0)
    return part.file.read()


def _text_field(form: FormData, name: str) -> str | None:
    values = form.getlist(name)
    if len(values) > 1:
        raise InvalidTrajectory(f"{name}: given {len(values)} times; send it once")
    if not values:
        return None
    if not isinstance(values[0], str):
        raise InvalidTrajectory(f"{name}: expected a text field, got a file part")
    return values[0]


def from_form(form: FormData, settings: Settings) -> Trajectory:
    unknown = sorted(set(form.keys()) - FORM_FIELDS)
    if unknown:
        raise InvalidTrajectory(f"unknown form field(s) {unknown}; the fields are {sorted(FORM_FIELDS)}")
    given = [name for name in FRAME_SOURCES if form.getlist(name)]
    if len(given) != 1:
        raise InvalidTrajectory(f"{'none' if not given else ' and '.join(given)} given; {ONE_SOURCE}")
    source = given[0]
    parts = form.getlist(source)
    if source != "frames" and len(parts) > 1:
        raise InvalidTrajectory(f"{source}: {len(parts)} files given; send one")
    for part in parts:
        _file_part(part, source)
    instruction: Any = _text_field(form, "instruction")
    actions: Any = _text_field(form, "actions")
    options = _text_field(form, "options")
    npz = None
    if source == "trajectory":  # its headers are checked and its small text arrays read; no frame yet
        npz = NpzUpload(_file_bytes(parts[0], "trajectory"), settings)
        npz_actions, npz_instruction = npz.texts()
        # Form fields, when given, take precedence over what the archive holds.
        actions = npz_actions if actions is None else actions
        instruction = npz_instruction if instruction is None else instruction
    # The cheap checks come before any frame is decoded.
    text, names, opts = _fields(instruction, actions, options, settings)
    budget = PixelBudget(settings)
    if source == "frames":
        check_frame_count(len(parts), settings, "frames")
        check_count(len(parts), len(names), source)
        frames = [read_image(_file_bytes(p, "frames"), f"frames[{i}]", budget, settings) for i, p in enumerate(parts)]
    elif source == "video":
        frames = decode_video(_file_bytes(parts[0], "video"), settings, budget)
    else:
        assert npz is not None
        check_count(npz.num_frames, len(names), source)
        frames = npz.frames()
    check_consistent(frames, names, source)
    return Trajectory(instruction=text, actions=names, frames=frames, options=opts)


def from_json(body: bytes, settings: Settings) -> Trajectory:
    try:
        data = json.loads(body)
    except (ValueError, RecursionError) as exc:
        raise InvalidTrajectory(f"body: not valid JSON ({exc.__class__.__name__}); send a JSON object") from None
    if not isinstance(data, dict):
        raise InvalidTrajectory('body: expected a JSON object {"instruction", "actions", "frames", "options"}')
    unknown = sorted(set(data) - JSON_FIELDS)
    if unknown:
        raise InvalidTrajectory(f"unknown field(s) {unknown}; the fields are {sorted(JSON_FIELDS)}")
    frames_b64 = data.get("frames")
    if not isinstance(frames_b64, list) or not frames_b64:
        raise InvalidTrajectory("frames: expected a non-empty array of base64-encoded PNG or JPEG images")
    check_frame_count(len(frames_b64), settings, "frames")
    text, names, opts = _fields(data.get("instruction"), data.get("actions"), data.get("options"), settings)
    check_count(len(frames_b64), len(names), "frames")
    budget = PixelBudget(settings)
    frames = []
    for i, item in enumerate(frames_b64):
        if not isinstance(item, str):
            raise InvalidTrajectory(f"frames[{i}]: expected a base64 string")
        try:
            raw = base64.b64decode(item.split(",", 1)[-1] if item.startswith("data:") else item, validate=True)
        except (binascii.Error, ValueError):
            raise InvalidTrajectory(
                f"frames[{i}]: not valid base64; encode the image file's bytes with base64"
            ) from None
        frames.append(read_image(raw, f"frames[{i}]", budget, settings))
    check_consistent(frames, names, "frames")
    return Trajectory(instruction=text, actions=names, frames=frames, options=opts)


def _fields(instruction: Any, actions: Any, options: Any, settings: Settings) -> tuple[str, list[str], Options]:
    return parse_instruction(instruction, settings), parse_actions(actions), parse_options(options, settings)

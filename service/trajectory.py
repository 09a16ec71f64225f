"""Turning an upload into a checked trajectory: decode once, validate, re-encode compactly.

Every check raises an `AlvaError` whose detail names the field and the fix. Frames are held as
RGB uint8 arrays of one size; they leave this module as encoded JPEG or PNG bytes.
"""

from __future__ import annotations

import io
import json
import math
import tempfile
import unicodedata
import zipfile
import zlib
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from alva.settings import Settings
from prompts import CONTROL_CHARS, DEFAULT_SCENE, SCENES
from service.errors import InvalidTrajectory, PayloadTooLarge, UnsupportedMediaType

MAX_ACTION_CHARS = 200
# How deep `metadata` may nest: the response serializer refuses depth ~250, so deeper metadata
# would make every GET of the assessment fail.
MAX_METADATA_DEPTH = 32
IMAGE_FORMATS = {"PNG", "JPEG"}
# Pillow's own bomb guard is replaced by our explicit pixel limit, checked before decoding.
Image.MAX_IMAGE_PIXELS = None


class Options(BaseModel):
    """Per-request options (the `options` field)."""

    model_config = ConfigDict(extra="forbid")

    segment_length: int | None = Field(
        None, description="Frames per segment F (consecutive segments share a frame). Default 10."
    )
    use_actions: bool = Field(True, description="List the executed actions in the Stage-1 prompt.")
    use_timesteps: bool = Field(
        True, description="Give the VLM the timesteps: labels above the composite's frames, frame indices in the prompts."
    )
    scene: Literal[SCENES] = Field(  # type: ignore[valid-type]
        DEFAULT_SCENE,
        description="Which setting the prompts describe (prompts/scene_<name>.txt): household (the paper's) or gridworld (BabyAI).",
    )
    cache: bool = Field(True, description="Reuse cached VLM answers for identical inputs (false: ask the VLM afresh).")
    metadata: Any = Field(None, description="Any JSON; echoed back in the result.")


@dataclass(frozen=True)
class Frame:
    """One frame as it is stored in Redis: encoded JPEG or PNG bytes, and its size."""

    encoded: bytes
    width: int
    height: int


@dataclass
class Trajectory:
    instruction: str
    actions: list[str]
    frames: list[Frame]  # all the same size
    options: Options


def _errors_text(err: ValidationError, prefix: str) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = f"unknown option (allowed: {', '.join(Options.model_fields)})" if e[
            "type"
        ] == "extra_forbidden" else e["msg"]
        parts.append(f"{prefix}.{loc}: {msg}" if loc else f"{prefix}: {msg}")
    return "; ".join(parts)


def load_json_field(value: str, field: str) -> Any:
    try:
        return json.loads(value)
    except (ValueError, RecursionError) as exc:
        raise InvalidTrajectory(f"{field}: not valid JSON ({exc.__class__.__name__}); send a JSON value") from None


def check_text(value: str, field: str) -> str:
    """Refuses text that cannot be sent on as UTF-8 (a lone surrogate, e.g. JSON's "\\ud800")."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise InvalidTrajectory(f"{field}: not valid Unicode text (a lone surrogate); send UTF-8 text") from None
    return value


def check_prompt_text(value: str, field: str, fix: str) -> str:
    """Refuses text bound for a prompt that holds a control character: it could forge the prompt's lines."""
    found = CONTROL_CHARS.search(value)
    if found:
        char = found.group()
        name = unicodedata.name(char, "a control character")
        raise InvalidTrajectory(
            f"{field}: holds U+{ord(char):04X} ({name}) at character {found.start()}; control characters, line "
            f"breaks, tabs and terminal escape sequences are refused in text the VLM reads; {fix}"
        )
    return value


def check_metadata(value: Any, field: str = "options.metadata", depth: int = 0) -> None:
    """Plain JSON that can be echoed back: bounded nesting, valid text, finite numbers."""
    if depth > MAX_METADATA_DEPTH:
        raise InvalidTrajectory(f"{field}: nested deeper than {MAX_METADATA_DEPTH} levels; flatten it")
    if isinstance(value, str):
        check_text(value, field)
    elif isinstance(value, float) and not math.isfinite(value):
        raise InvalidTrajectory(f"{field}: NaN and Infinity are not JSON; send a number or null")
    elif isinstance(value, dict):
        for key, item in value.items():
            check_text(key, field)
            check_metadata(item, field, depth + 1)
    elif isinstance(value, list):
        for item in value:
            check_metadata(item, field, depth + 1)


def parse_instruction(value: Any, settings: Settings) -> str:
    if not isinstance(value, str) or not value.strip():
        raise InvalidTrajectory("instruction: missing or empty; send the task in natural language")
    text = check_text(value.strip(), "instruction")
    check_prompt_text(text, "instruction", "send the instruction as one line of plain text (replace line breaks and tabs with spaces)")
    if len(text) > settings.max_instruction_chars:
        raise InvalidTrajectory(
            f"instruction: {len(text)} characters, over the limit of {settings.max_instruction_chars}; shorten it"
        )
    return text


def parse_actions(value: Any) -> list[str]:
    """`value` is a JSON text (form field) or an already decoded list (JSON body, .npz)."""
    if isinstance(value, str):
        value = load_json_field(value, "actions")
    example = 'e.g. ["MoveAhead","Pickup"]'
    if not isinstance(value, list) or not value:
        raise InvalidTrajectory(f"actions: expected a non-empty JSON array of action names, {example}")
    for i, name in enumerate(value):
        if not isinstance(name, str) or not name.strip():
            raise InvalidTrajectory(f"actions[{i}]: expected a non-empty string (an action name), {example}")
        if len(name) > MAX_ACTION_CHARS:
            raise InvalidTrajectory(f"actions[{i}]: over {MAX_ACTION_CHARS} characters; use the action's name")
        check_text(name, f"actions[{i}]")
        check_prompt_text(name.strip(), f"actions[{i}]", "send each action as its name alone, one line of plain text")
    return [name.strip() for name in value]


def parse_options(value: Any, settings: Settings) -> Options:
    if value is None or value == "":
        value = {}
    if isinstance(value, str):
        value = load_json_field(value, "options")
    if not isinstance(value, dict):
        raise InvalidTrajectory('options: expected a JSON object, e.g. {"segment_length": 10}')
    try:
        options = Options.model_validate(value)
    except ValidationError as err:
        raise InvalidTrajectory(_errors_text(err, "options")) from None
    check_metadata(options.metadata)
    if options.segment_length is None:
        options.segment_length = settings.default_segment_length
    if not 2 <= options.segment_length <= settings.max_segment_length:
        raise InvalidTrajectory(
            f"options.segment_length: {options.segment_length} is out of range; "
            f"use 2 to {settings.max_segment_length} frames"
        )
    return options


class PixelBudget:
    """Bounds the pixels one request may decode, so no upload can exhaust memory."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.left = min(settings.max_frames * settings.max_frame_pixels, settings.max_total_pixels)

    def take(self, width: int, height: int, field: str) -> None:
        pixels = width * height
        if pixels > self.settings.max_frame_pixels:
            raise PayloadTooLarge(
                f"{field}: {width}x{height} is {pixels} pixels, over the limit of "
                f"{self.settings.max_frame_pixels} per frame; downscale the frames"
            )
        self.left -= pixels
        if self.left < 0:
            raise PayloadTooLarge(f"{field}: the trajectory's frames exceed the total pixel limit; send fewer or smaller frames")


def check_frame_count(n: int, settings: Settings, field: str) -> None:
    if n > settings.max_frames:
        raise PayloadTooLarge(f"{field}: {n} frames, over the limit of {settings.max_frames}; split the trajectory")


# What a complete file ends with: a truncated upload is caught without decoding it.
END_MARKERS = {"JPEG": (b"\xff\xd9",), "PNG": (b"IEND\xaeB`\x82",)}
PASSTHROUGH_MODES = {"RGB", "L"}


def read_image(data: bytes, field: str, budget: PixelBudget, settings: Settings) -> Frame:
    """One PNG or JPEG file, checked from its header (format, size, pixel limits, end marker).

    With ALVA_VERIFY_FRAMES=header (the default) an RGB or grey frame that passes is stored as
    sent: no decode, no re-encode, which is most of what a POST costs. Anything else, and every
    frame with ALVA_VERIFY_FRAMES=decode, is decoded in full and re-encoded.
    """
    if not data:
        raise InvalidTrajectory(f"{field}: empty file; send a PNG or JPEG image")
    try:
        image = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:
        raise InvalidTrajectory(f"{field}: not a decodable image; send a PNG or JPEG file") from None
    except (OSError, SyntaxError, ValueError) as exc:  # e.g. a text chunk that inflates past Pillow's limit
        raise InvalidTrajectory(f"{field}: the image is corrupt ({exc}); re-encode it") from None
    if image.format not in IMAGE_FORMATS:
        raise UnsupportedMediaType(f"{field}: {image.format} images are not supported; send PNG or JPEG")
    budget.take(image.width, image.height, field)
    if not data.rstrip(b"\x00").endswith(END_MARKERS[image.format]):
        raise InvalidTrajectory(f"{field}: the image is truncated (no end marker); re-encode it")
    if settings.verify_frames == "header" and image.mode in PASSTHROUGH_MODES:
        return Frame(data, image.width, image.height)
    try:
        image.load()
        rgb = np.asarray(image.convert("RGB"))
    except (OSError, SyntaxError, ValueError) as exc:
        raise InvalidTrajectory(f"{field}: the image is truncated or corrupt ({exc}); re-encode it") from None
    return encode_frames([rgb], settings.frame_format)[0]


def decode_video(data: bytes, settings: Settings, budget: PixelBudget) -> list[np.ndarray]:
    """Every decoded frame of one video file is one I_t."""
    if not data:
        raise InvalidTrajectory("video: empty file; send an MP4, WebM, AVI or MKV video")
    with tempfile.NamedTemporaryFile(suffix=".video") as tmp:
        tmp.write(data)
        tmp.flush()
        capture = cv2.VideoCapture(tmp.name)
        try:
            if not capture.isOpened():
                raise InvalidTrajectory("video: not a decodable video; send an MP4, WebM, AVI or MKV file")
            width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
            frames = []
            while True:
                budget.take(width, height, f"video frame {len(frames)}")
                ok, bgr = capture.read()
                if not ok:
                    break
                frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                check_frame_count(len(frames), settings, "video")
        finally:
            capture.release()
    if not frames:
        raise InvalidTrajectory("video: no frame could be decoded; re-encode the video (e.g. H.264 in MP4)")
    return frames


def load_npz(data: bytes, settings: Settings) -> tuple[list[np.ndarray], list[str], str | None]:
    """A `.npz` with `frames` uint8 [T+1,H,W,3], `actions` [T] strings, optional `instruction`.

    Never unpickles (allow_pickle=False), and checks declared sizes before loading anything.
    """
    field = "trajectory"
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        sizes = {info.filename: info.file_size for info in archive.infolist()}
    except zipfile.BadZipFile:
        raise InvalidTrajectory(f"{field}: not a .npz archive; save it with numpy.savez or savez_compressed") from None
    limit = min(settings.max_frames * settings.max_frame_pixels, settings.max_total_pixels) * 3 + 64 * 1024 * 1024
    if sum(sizes.values()) > limit:
        raise PayloadTooLarge(f"{field}: the archive unpacks to over {limit} bytes; send fewer or smaller frames")
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)
        if "frames" not in npz.files or "actions" not in npz.files:
            raise InvalidTrajectory(f"{field}: needs arrays 'frames' and 'actions' (found {sorted(npz.files)})")
        frames = npz["frames"]
        actions = npz["actions"]
        instruction = npz["instruction"] if "instruction" in npz.files else None
    except ValueError as exc:
        raise InvalidTrajectory(
            f"{field}: {exc}; store strings as unicode arrays (np.array(names, dtype=str)), never objects"
        ) from None
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:  # a bad CRC, corrupt deflate data
        raise InvalidTrajectory(f"{field}: the archive is corrupt ({exc}); save it again") from None
    for name, array in (("frames", frames), ("actions", actions), ("instruction", instruction)):
        if array is not None and not isinstance(array, np.ndarray):  # a member that is no .npy (e.g. a pickle)
            raise InvalidTrajectory(f"{field}.{name}: not a NumPy array (.npy) member; save it with numpy.savez")
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise InvalidTrajectory(
            f"{field}.frames: expected uint8 [T+1, H, W, 3] RGB, got {frames.dtype} {list(frames.shape)}"
        )
    if frames.shape[1] * frames.shape[2] > settings.max_frame_pixels:
        raise PayloadTooLarge(f"{field}.frames: {frames.shape[2]}x{frames.shape[1]} is over the per-frame pixel limit")
    check_frame_count(frames.shape[0], settings, f"{field}.frames")
    if actions.dtype.kind not in "US" or actions.ndim != 1:
        raise InvalidTrajectory(f"{field}.actions: expected a 1-D array of strings, got {actions.dtype} {list(actions.shape)}")
    try:
        names = [a.decode() if isinstance(a, bytes) else str(a) for a in actions.tolist()]
    except UnicodeDecodeError:
        raise InvalidTrajectory(f"{field}.actions: bytes that are not UTF-8; store the names as str") from None
    text = None
    if instruction is not None:
        if instruction.dtype.kind not in "US" or instruction.size != 1:
            raise InvalidTrajectory(f"{field}.instruction: expected one string, got {instruction.dtype} {list(instruction.shape)}")
        item = instruction.reshape(()).item()
        try:
            text = item.decode() if isinstance(item, bytes) else str(item)
        except UnicodeDecodeError:
            raise InvalidTrajectory(f"{field}.instruction: bytes that are not UTF-8; store it as str") from None
    return list(frames), names, text


def check_consistent(frames: list[Frame], actions: list[str], field: str) -> None:
    if len(frames) != len(actions) + 1:
        raise InvalidTrajectory(
            f"{field}: {len(frames)} frames for {len(actions)} actions; a trajectory of T actions "
            f"has T+1 frames (I_0 … I_T), so send {len(actions) + 1} frames or {len(frames) - 1} actions"
        )
    first = frames[0]
    for i, frame in enumerate(frames):
        if frame.width * frame.height == 0:
            raise InvalidTrajectory(f"{field}[{i}]: empty frame")
        if (frame.width, frame.height) != (first.width, first.height):
            raise InvalidTrajectory(
                f"{field}[{i}]: {frame.width}x{frame.height} differs from frame 0's "
                f"{first.width}x{first.height}; all frames must have one size"
            )


def encode_frames(frames: list[np.ndarray], fmt: str) -> list[Frame]:
    """RGB arrays to compact JPEG (quality 95) or PNG frames, the form frames take in Redis."""
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95]) if fmt == "jpeg" else (".png", [cv2.IMWRITE_PNG_COMPRESSION, 3])
    out = []
    for frame in frames:
        if frame.size == 0:
            raise InvalidTrajectory("frames: empty frame")
        ok, buf = cv2.imencode(ext, cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise InvalidTrajectory("frames: a frame could not be re-encoded")
        out.append(Frame(buf.tobytes(), frame.shape[1], frame.shape[0]))
    return out

"""Turning an upload into a checked trajectory: decode once, validate, re-encode compactly.

Every check raises an `AlvaError` whose detail names the field and the fix. Frames are held as
RGB uint8 arrays of one size; they leave this module as encoded JPEG or PNG bytes.
"""

from __future__ import annotations

import io
import json
import math
import unicodedata
import zipfile
import zlib
from dataclasses import dataclass
from typing import Any, Literal

import av
import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from alva.settings import Settings
from prompts import CONTROL_CHARS, DEFAULT_SCENE, DEFAULT_VARIANT, PROMPT_VARIANTS, SCENES
from service.errors import InvalidTrajectory, PayloadTooLarge, UnsupportedMediaType
from service.media import ALLOWED_VIDEOS, DECODE_BUDGET, clean_jpeg, clean_png, open_video, video_container

MAX_ACTION_CHARS = 200
# How deep `metadata` may nest: the response serializer refuses depth ~250, so deeper metadata
# would make every GET of the assessment fail.
MAX_METADATA_DEPTH = 32
IMAGE_FORMATS = {"PNG", "JPEG"}
# Pillow's own bomb guard (Image.MAX_IMAGE_PIXELS, about 89 M pixels: a warning, an error past
# twice that) is left as it is, process-wide: our explicit per-frame limit (ALVA_MAX_FRAME_PIXELS,
# 16.8 M by default) is checked from the header before anything is decoded, and an image past
# Pillow's limit is refused as too large, like one past ours (`_open_image`).


# The options that work on Stage 2's summaries (worker/stage2_options.py): two-stage mode only.
TWO_STAGE_ONLY = ("samples", "distribution", "progress", "explain", "influence")


class Options(BaseModel):
    """Per-request options (the `options` field)."""

    model_config = ConfigDict(extra="forbid")

    segment_length: int | None = Field(
        None, description="Frames per segment F (consecutive segments share a frame). Default 10."
    )
    use_actions: bool = Field(True, description="List the executed actions in the Stage-1 prompt.")
    use_timesteps: bool = Field(
        True,
        description="Give the VLM the timesteps: labels above the composite's frames, frame indices in the prompts.",
    )
    scene: Literal[SCENES] = Field(  # type: ignore[valid-type]
        DEFAULT_SCENE,
        description="Which setting the prompts describe (prompts/scene_<name>.txt): "
        "household (the paper's) or gridworld (BabyAI).",
    )
    cache: bool = Field(True, description="Reuse cached VLM answers for identical inputs (false: ask the VLM afresh).")
    mode: Literal["two-stage", "one-stage"] = Field(
        "two-stage",
        description="`two-stage` (the paper's): a summary per segment, then a text-only score. `one-stage` (the "
        "baseline the paper lacks): one VLM call sees every segment's composite, the action log and the "
        "instruction and answers 0-3 under the same strict rule; segments then show composites, no summaries.",
    )
    prompt_variant: Literal[PROMPT_VARIANTS] = Field(  # type: ignore[valid-type]
        DEFAULT_VARIANT,
        description="Which set of prompt templates (prompts/README.md): `paper` (the paper's wording) or a "
        "paraphrase set, for prompt-sensitivity studies. The result's prompt_version hashes the set used.",
    )
    frame_selection: Literal["all", "changed"] = Field(
        "all",
        description="`all` (the paper's): every frame is in its segment's composite. `changed`: a frame that "
        "shows no change from the frame before it (ALVA_FRAME_CHANGE_TOLERANCE) is left out, fewer image "
        "tokens; the action list still lists every action and notes each merge.",
    )
    samples: int = Field(
        1,
        ge=1,
        le=16,
        description="Ask Stage 2 k times (1-16): `votes` (each 0-3 or null), `score` the most frequent valid vote "
        "(ties to the lower), `agreement`. One request with n=k where the provider takes it, else k requests.",
    )
    distribution: bool = Field(
        False,
        description="Ask Stage 2 for the log-probabilities of its first token: `distribution` (the digits 0-3, "
        "renormalised) and `expected_score`; `distribution: null` and `distribution_error` when the provider has none.",
    )
    progress: bool = Field(
        False,
        description="Also score each prefix of the summaries (segments 1..k, text only): `progress`, K entries "
        "(0-3 or null), the last the full score; in a stream it grows as segments complete.",
    )
    explain: bool = Field(
        False,
        description="One more text-only call: which segment first went wrong (a number 1..K or `none`): "
        '`localisation` {"segment": 0-based or null, "response", "valid"}. Never changes `score`.',
    )
    influence: bool = Field(
        False,
        description="Score again with each segment's summary left out in turn (K text-only calls): `influence`, "
        "K entries of score minus the score without that segment (null where that answer was invalid).",
    )
    metadata: Any = Field(None, description="Any JSON; echoed back in the result.")

    @model_validator(mode="after")
    def _two_stage_only(self) -> "Options":
        """The Stage-2 options read Ψ_C's summaries, which a one-stage assessment has none of."""
        asked = [name for name in TWO_STAGE_ONLY if getattr(self, name) != Options.model_fields[name].default]
        if self.mode == "one-stage" and asked:
            raise ValueError(
                f"mode one-stage has no segment summaries, so {', '.join(asked)} cannot apply; "
                'send mode "two-stage" (the default) or leave them out'
            )
        return self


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
        msg = (
            f"unknown option (allowed: {', '.join(Options.model_fields)})"
            if e["type"] == "extra_forbidden"
            else e["msg"]
        )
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
    check_prompt_text(
        text, "instruction", "send the instruction as one line of plain text (replace line breaks and tabs with spaces)"
    )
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
        self.left = _total_pixel_limit(settings)

    def take(self, width: int, height: int, field: str) -> None:
        pixels = width * height
        if pixels > self.settings.max_frame_pixels:
            raise PayloadTooLarge(
                f"{field}: {width}x{height} is {pixels} pixels, over the limit of "
                f"{self.settings.max_frame_pixels} per frame; downscale the frames"
            )
        self.left -= pixels
        if self.left < 0:
            raise PayloadTooLarge(
                f"{field}: the trajectory's frames exceed the total pixel limit; send fewer or smaller frames"
            )


def check_frame_count(n: int, settings: Settings, field: str) -> None:
    if n > settings.max_frames:
        raise PayloadTooLarge(f"{field}: {n} frames, over the limit of {settings.max_frames}; split the trajectory")


PASSTHROUGH_MODES = {"RGB", "L"}


def _open_image(data: bytes, field: str, settings: Settings) -> Image.Image:
    """`Image.open` (the header only), with Pillow's bomb guard answered as our 413."""
    try:
        return Image.open(io.BytesIO(data))
    except Image.DecompressionBombError:
        raise PayloadTooLarge(
            f"{field}: the image's size is over the limit of {settings.max_frame_pixels} pixels per frame "
            "(ALVA_MAX_FRAME_PIXELS) and over Pillow's decompression-bomb limit; downscale the frames"
        ) from None


def read_image(data: bytes, field: str, budget: PixelBudget, settings: Settings) -> Frame:
    """One PNG or JPEG file, checked from its header (format, bytes, size, pixel limits) and
    its chunk or segment structure (complete up to its end marker).

    Ancillary chunks and segments (text, EXIF, private data) are dropped, so what is stored is
    pixels only. With ALVA_VERIFY_FRAMES=header (the default) an RGB or grey frame that passes is
    then stored without a decode or re-encode, which is most of what a POST costs. Anything else,
    and every frame with ALVA_VERIFY_FRAMES=decode, is decoded in full and re-encoded.
    """
    if not data:
        raise InvalidTrajectory(f"{field}: empty file; send a PNG or JPEG image")
    if len(data) > settings.max_frame_bytes:
        raise PayloadTooLarge(
            f"{field}: {len(data)} bytes, over the limit of {settings.max_frame_bytes} bytes per frame "
            "(ALVA_MAX_FRAME_BYTES); send the frame without embedded metadata, or smaller"
        )
    try:
        image = _open_image(data, field, settings)
    except UnidentifiedImageError:
        raise InvalidTrajectory(f"{field}: not a decodable image; send a PNG or JPEG file") from None
    except (OSError, SyntaxError, ValueError) as exc:  # e.g. a text chunk that inflates past Pillow's limit
        raise InvalidTrajectory(f"{field}: the image is corrupt ({exc}); re-encode it") from None
    if image.format not in IMAGE_FORMATS:
        raise UnsupportedMediaType(f"{field}: {image.format} images are not supported; send PNG or JPEG")
    budget.take(image.width, image.height, field)
    data = clean_png(data, field) if image.format == "PNG" else clean_jpeg(data, field)
    if settings.verify_frames == "header" and image.mode in PASSTHROUGH_MODES:
        return Frame(data, image.width, image.height)
    with DECODE_BUDGET.hold(image.width * image.height, settings.max_decode_pixels, field):
        try:
            image = _open_image(data, field, settings)
            image.load()
            rgb = np.asarray(image.convert("RGB"))
        except (OSError, SyntaxError, ValueError) as exc:
            raise InvalidTrajectory(f"{field}: the image is truncated or corrupt ({exc}); re-encode it") from None
        return encode_frames([rgb], settings.frame_format)[0]


def decode_video(data: bytes, settings: Settings, budget: PixelBudget) -> list[Frame]:
    """Every decoded frame of one video file is one I_t, re-encoded as it is decoded.

    Decoded from memory, and only as the container its magic bytes announce (service.media):
    never as a playlist, never opening anything but the uploaded bytes.
    """
    if not data:
        raise InvalidTrajectory(f"video: empty file; send a video: {ALLOWED_VIDEOS}")
    container = video_container(data)
    frames: list[Frame] = []
    with open_video(data, container, settings.max_frame_pixels) as handle:
        if not handle.streams.video:
            raise InvalidTrajectory(f"video: the {container} file has no video stream; send a video")
        stream = handle.streams.video[0]
        width, height = stream.codec_context.width, stream.codec_context.height
        if width * height == 0:  # probing found no size: none in the file, or one far over the limit
            raise InvalidTrajectory(
                f"video: its frame size could not be read, or is over the limit of {settings.max_frame_pixels} "
                "pixels per frame (ALVA_MAX_FRAME_PIXELS); re-encode or downscale the video"
            )
        decoded_frames = handle.decode(stream)  # a generator: one frame decoded per next()
        try:
            while True:
                budget.take(width, height, f"video frame {len(frames)}")
                with DECODE_BUDGET.hold(width * height, settings.max_decode_pixels, "video"):
                    decoded = next(decoded_frames, None)
                    if decoded is None:
                        break
                    if (decoded.width, decoded.height) != (width, height):
                        raise InvalidTrajectory(
                            f"video frame {len(frames)}: {decoded.width}x{decoded.height} differs from the "
                            f"stream's {width}x{height}; all frames must have one size"
                        )
                    frames.extend(encode_frames([decoded.to_ndarray(format="rgb24")], settings.frame_format))
                check_frame_count(len(frames), settings, "video")
        except av.FFmpegError as exc:
            raise InvalidTrajectory(
                f"video frame {len(frames)}: not decodable ({exc}); re-encode the video (e.g. H.264 in MP4)"
            ) from None
    if not frames:
        raise InvalidTrajectory("video: no frame could be decoded; re-encode the video (e.g. H.264 in MP4)")
    return frames


NPZ_MEMBERS = ("frames", "actions", "instruction")


@dataclass(frozen=True)
class NpyHeader:
    """What a .npy member of an archive declares before its data."""

    member: zipfile.ZipInfo
    shape: tuple[int, ...]
    fortran_order: bool
    dtype: np.dtype
    data_offset: int  # bytes of magic and header before the data

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


class NpzUpload:
    """A `.npz` with `frames` uint8 [T+1,H,W,3], `actions` [T] strings, optional `instruction`.

    Checked from its zip directory and its members' .npy headers (shape, dtype, byte count)
    before any array is read, so no header can make the API allocate more than the limits allow.
    Never unpickles. The small text arrays are read first (`texts`), so the request's fields are
    checked before the frames, which `frames` then reads and re-encodes one at a time.
    """

    field = "trajectory"

    def __init__(self, data: bytes, settings: Settings):
        self.settings = settings
        try:
            self.archive = zipfile.ZipFile(io.BytesIO(data))
            infos = self.archive.infolist()
        except zipfile.BadZipFile:
            raise InvalidTrajectory(
                f"{self.field}: not a .npz archive; save it with numpy.savez or savez_compressed"
            ) from None
        limit = _total_pixel_limit(settings) * 3 + 64 * 1024 * 1024
        if sum(info.file_size for info in infos) > limit:
            raise PayloadTooLarge(
                f"{self.field}: the archive unpacks to over {limit} bytes; send fewer or smaller frames"
            )
        members = {info.filename.removesuffix(".npy"): info for info in infos}
        if "frames" not in members or "actions" not in members:
            raise InvalidTrajectory(f"{self.field}: needs arrays 'frames' and 'actions' (found {sorted(members)})")
        self.headers = {name: self._header(name, members[name]) for name in NPZ_MEMBERS if name in members}
        self._check_headers()

    @property
    def num_frames(self) -> int:
        return self.headers["frames"].shape[0]

    def _corrupt(self, name: str, exc: Exception) -> InvalidTrajectory:
        return InvalidTrajectory(f"{self.field}.{name}: the archive is corrupt ({exc}); save it again")

    def _header(self, name: str, member: zipfile.ZipInfo) -> NpyHeader:
        where = f"{self.field}.{name}"
        try:
            with self.archive.open(member) as f:
                try:
                    version = np.lib.format.read_magic(f)
                except ValueError:
                    raise InvalidTrajectory(
                        f"{where}: not a NumPy array (.npy) member; save it with numpy.savez"
                    ) from None
                if version == (1, 0):
                    shape, fortran_order, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran_order, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise InvalidTrajectory(
                        f"{where}: .npy format version {version} is not supported; save it with numpy.savez"
                    )
                offset = f.tell()
        except ValueError as exc:  # a malformed header
            raise InvalidTrajectory(f"{where}: malformed .npy header ({exc}); save it with numpy.savez") from None
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
            raise self._corrupt(name, exc) from None
        if dtype.hasobject:
            raise InvalidTrajectory(
                f"{where}: an object array is never loaded (it would be unpickled); "
                "store strings as unicode arrays (np.array(names, dtype=str)), never objects"
            )
        return NpyHeader(member, tuple(shape), fortran_order, dtype, offset)

    def _check_headers(self) -> None:
        settings, field = self.settings, self.field
        frames = self.headers["frames"]
        if frames.dtype != np.uint8 or len(frames.shape) != 4 or frames.shape[-1] != 3:
            raise InvalidTrajectory(
                f"{field}.frames: expected uint8 [T+1, H, W, 3] RGB, got {frames.dtype} {list(frames.shape)}"
            )
        count, height, width, _ = frames.shape
        if height * width > settings.max_frame_pixels:
            raise PayloadTooLarge(f"{field}.frames: {width}x{height} is over the per-frame pixel limit")
        check_frame_count(count, settings, f"{field}.frames")
        if count * height * width > _total_pixel_limit(settings):
            raise PayloadTooLarge(
                f"{field}.frames: the trajectory's frames exceed the total pixel limit; send fewer or smaller frames"
            )
        actions = self.headers["actions"]
        if actions.dtype.kind not in "US" or len(actions.shape) != 1:
            raise InvalidTrajectory(
                f"{field}.actions: expected a 1-D array of strings, got {actions.dtype} {list(actions.shape)}"
            )
        check_frame_count(actions.shape[0], settings, f"{field}.actions")
        if actions.dtype.itemsize > 4 * MAX_ACTION_CHARS:
            raise InvalidTrajectory(
                f"{field}.actions: strings of {actions.dtype}; an action name has at most {MAX_ACTION_CHARS} characters"
            )
        instruction = self.headers.get("instruction")
        if instruction is not None:
            if instruction.dtype.kind not in "US" or math.prod(instruction.shape) != 1:
                raise InvalidTrajectory(
                    f"{field}.instruction: expected one string, got {instruction.dtype} {list(instruction.shape)}"
                )
            if instruction.dtype.itemsize > 4 * settings.max_instruction_chars:
                raise InvalidTrajectory(
                    f"{field}.instruction: a string of {instruction.dtype}, over the limit of "
                    f"{settings.max_instruction_chars} characters; shorten it"
                )
        for name, header in self.headers.items():  # within the limits: do the members hold what they declare?
            if header.member.file_size != header.data_offset + header.nbytes:
                raise InvalidTrajectory(
                    f"{field}.{name}: its .npy header declares {list(header.shape)} {header.dtype} "
                    f"({header.nbytes} bytes), "
                    f"the member holds {header.member.file_size - header.data_offset} bytes of data; save it again"
                )

    def _read(self, name: str) -> np.ndarray:
        try:
            with self.archive.open(self.headers[name].member) as f:
                return np.lib.format.read_array(f, allow_pickle=False)
        except (
            ValueError,
            zipfile.BadZipFile,
            zlib.error,
            OSError,
            EOFError,
        ) as exc:  # a bad CRC, corrupt deflate data
            raise self._corrupt(name, exc) from None

    def texts(self) -> tuple[list[str], str | None]:
        """The archive's actions and its instruction (None when it holds none)."""
        try:
            names = [a.decode() if isinstance(a, bytes) else str(a) for a in self._read("actions").tolist()]
        except UnicodeDecodeError:
            raise InvalidTrajectory(f"{self.field}.actions: bytes that are not UTF-8; store the names as str") from None
        if "instruction" not in self.headers:
            return names, None
        item = self._read("instruction").reshape(()).item()
        try:
            return names, item.decode() if isinstance(item, bytes) else str(item)
        except UnicodeDecodeError:
            raise InvalidTrajectory(f"{self.field}.instruction: bytes that are not UTF-8; store it as str") from None

    def frames(self) -> list[Frame]:
        """The frames, read and re-encoded one at a time under the process's decode budget."""
        header = self.headers["frames"]
        count, height, width, _ = header.shape
        limit, fmt = self.settings.max_decode_pixels, self.settings.frame_format
        if header.fortran_order:  # column-major: a frame's bytes are not contiguous, so read it whole
            with DECODE_BUDGET.hold(count * height * width, limit, f"{self.field}.frames"):
                return encode_frames(list(self._read("frames")), fmt)
        frame_bytes = height * width * 3
        out: list[Frame] = []
        try:
            with self.archive.open(header.member) as f:
                f.read(header.data_offset)
                for t in range(count):
                    with DECODE_BUDGET.hold(height * width, limit, f"{self.field}.frames[{t}]"):
                        raw = f.read(frame_bytes)
                        if len(raw) != frame_bytes:
                            raise InvalidTrajectory(
                                f"{self.field}.frames: the archive ends inside frame {t}; save it again"
                            )
                        out.extend(encode_frames([np.frombuffer(raw, np.uint8).reshape(height, width, 3)], fmt))
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
            raise self._corrupt("frames", exc) from None
        return out


def _total_pixel_limit(settings: Settings) -> int:
    return min(settings.max_frames * settings.max_frame_pixels, settings.max_total_pixels)


def check_count(num_frames: int, num_actions: int, field: str) -> None:
    if num_frames != num_actions + 1:
        raise InvalidTrajectory(
            f"{field}: {num_frames} frames for {num_actions} actions; a trajectory of T actions "
            f"has T+1 frames (I_0 … I_T), so send {num_actions + 1} frames or {num_frames - 1} actions"
        )


def check_consistent(frames: list[Frame], actions: list[str], field: str) -> None:
    check_count(len(frames), len(actions), field)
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
    ext, params = (
        (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95]) if fmt == "jpeg" else (".png", [cv2.IMWRITE_PNG_COMPRESSION, 3])
    )
    out = []
    for frame in frames:
        if frame.size == 0:
            raise InvalidTrajectory("frames: empty frame")
        ok, buf = cv2.imencode(ext, cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise InvalidTrajectory("frames: a frame could not be re-encoded")
        out.append(Frame(buf.tobytes(), frame.shape[1], frame.shape[0]))
    return out

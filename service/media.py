"""The bytes of uploaded media, before and while they are decoded.

- Videos are decoded from memory with PyAV, and only as one of three container formats recognised
  from their magic bytes: the demuxer is forced (no probing), so a playlist or concat file can
  never be opened as one, and no protocol or nested file can be opened (FFmpeg's whitelists are
  set to that one demuxer and to no protocol, MOV's external data references are off, and any
  nested open is refused).
- PNG and JPEG frames lose their ancillary chunks and segments (text, metadata, private data)
  before they are stored: what is stored is what the worker decodes.
- `DECODE_BUDGET` bounds the pixels being decoded at once in this process, across requests.
"""

from __future__ import annotations

import io
import re
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import cast

import av

from service.errors import DecodeBusy, InvalidTrajectory, PayloadTooLarge, UnsupportedMediaType

# --- videos -------------------------------------------------------------------------------------

# name shown to users -> FFmpeg demuxer forced for it
VIDEO_CONTAINERS = {"MP4/MOV": "mov", "Matroska/WebM": "matroska", "AVI": "avi"}
ALLOWED_VIDEOS = "MP4/MOV (an 'ftyp' box first), Matroska/WebM (EBML header 1A 45 DF A3) or AVI (RIFF....AVI )"
# Per-demuxer options: MOV's data references could name other files; FFmpeg's default is off,
# kept off here explicitly.
DEMUXER_OPTIONS = {"mov": {"enable_drefs": "0", "use_absolute_path": "0"}}


def video_container(data: bytes) -> str:
    """The allowed container a video's magic bytes announce, e.g. "MP4/MOV"; 415 for any other."""
    if data[4:8] == b"ftyp":
        return "MP4/MOV"
    if data[:4] == b"\x1a\x45\xdf\xa3":
        return "Matroska/WebM"
    if data[:4] == b"RIFF" and data[8:12] == b"AVI ":
        return "AVI"
    raise UnsupportedMediaType(
        f"video: not one of the allowed containers ({ALLOWED_VIDEOS}), judged from its first bytes; "
        "re-encode it, e.g. as H.264 in MP4"
    )


def _refuse_nested_open(url: str, flags: int, options: dict):
    raise PermissionError(f"a video may not open other files or URLs ({url!r})")


@contextmanager
def open_video(data: bytes, container: str, max_pixels: int) -> Iterator[av.container.InputContainer]:
    """The video's bytes, opened from memory with the demuxer of `container` and nothing else.

    Its decoders (the probing ones, and the video stream's) refuse frames of over twice
    `max_pixels` (twice: they count the padding of aligned buffers; the exact limit is checked
    on the stream's size before decoding).
    """
    demuxer = VIDEO_CONTAINERS[container]
    options = {"format_whitelist": demuxer, "protocol_whitelist": "none", **DEMUXER_OPTIONS.get(demuxer, {})}
    decoder_options = {"max_pixels": str(2 * max_pixels)}
    try:
        handle = cast(
            av.container.InputContainer,
            av.open(
                io.BytesIO(data),
                format=demuxer,
                container_options=options,
                options=decoder_options,
                io_open=_refuse_nested_open,
            ),
        )
    except (av.FFmpegError, PermissionError) as exc:
        raise InvalidTrajectory(
            f"video: not a decodable {container} file ({exc}); re-encode it (e.g. H.264 in MP4)"
        ) from None
    try:
        for stream in handle.streams.video:
            stream.codec_context.options = decoder_options
        yield handle
    finally:
        handle.close()


# --- PNG and JPEG: ancillary data is never stored ---------------------------------------------

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Chunks a frame keeps: the critical ones, and tRNS (it changes what palette and grey pixels mean).
PNG_KEPT_CHUNKS = {b"IHDR", b"PLTE", b"IDAT", b"IEND", b"tRNS"}
# JPEG segments a frame keeps among APPn and COM: JFIF (APP0) and Adobe (APP14, which says how
# to read CMYK/YCCK colour). EXIF (APP1) goes too: its orientation would make decoders disagree
# about the frame's size.
JPEG_KEPT_APP = {0xE0, 0xEE}
# The end of a scan's entropy-coded data: the first 0xFF followed by a marker, i.e. not by a
# stuffed 0x00, a restart marker (RST0-RST7) or a fill byte (another 0xFF). A regular expression
# finds it in C: walking the 0xFF bytes of a scan in Python was a third of a POST's CPU.
SCAN_END = re.compile(rb"\xff(?=[^\x00\xd0-\xd7\xff])")


def clean_png(data: bytes, field: str) -> bytes:
    """The PNG with only the chunks in PNG_KEPT_CHUNKS, up to IEND; 422 if it is truncated."""
    kept = [PNG_SIGNATURE]
    at = len(PNG_SIGNATURE)
    while at + 12 <= len(data):
        (length,) = struct.unpack_from(">I", data, at)
        kind = data[at + 4 : at + 8]
        end = at + 12 + length
        if end > len(data):
            break
        if kind in PNG_KEPT_CHUNKS:
            kept.append(data[at:end])
        if kind == b"IEND":
            return b"".join(kept)
        at = end
    raise InvalidTrajectory(f"{field}: the PNG is truncated (no complete IEND chunk); re-encode it")


# Start-of-frame markers read by `jpeg_header`: baseline, extended and progressive Huffman JPEG.
PLAIN_SOF = {0xC0, 0xC1, 0xC2}
# Every start-of-frame marker (0xC4 DHT, 0xC8 JPG and 0xCC DAC share the range but are not one).
ALL_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_header(data: bytes, max_pixels: int) -> tuple[int, int] | None:
    """(width, height) of a plain JPEG, read from its markers up to the first scan; None for
    anything else, which then goes through Pillow's header parser as before.

    Plain: JPEG's start of image, then well-formed segments up to the scan, exactly one start of
    frame (baseline, extended or progressive) of 8-bit samples with 1 (grey) or 3 (colour)
    components, a size over zero and at most `max_pixels`, and no APP2 segment (a multi-picture
    MPO file, which Pillow refuses, keeps Pillow's answer). These are the files Pillow opens as
    "L" or "RGB", the modes stored without a decode: reading the few markers here costs a tenth
    of `Image.open`, which was a quarter of a POST's CPU.
    """
    n = len(data)
    if data[:3] != b"\xff\xd8\xff":
        return None
    at, size = 2, None
    while at + 4 <= n:
        if data[at] != 0xFF:
            return None
        marker = data[at + 1]
        if marker == 0xFF:
            at += 1
            continue
        if 0xD0 <= marker <= 0xD9 or marker == 0x01 or marker == 0xE2:
            return None  # a marker without a length before the scan, or APP2: not plain
        end = at + 2 + int.from_bytes(data[at + 2 : at + 4], "big")
        if end > n or end < at + 4:
            return None
        if marker == 0xDA:  # the first scan: every frame header has been seen
            if size is None or not 0 < size[0] * size[1] <= max_pixels:
                return None
            return size
        if marker in ALL_SOF:
            if size is not None or marker not in PLAIN_SOF or end - at < 10:
                return None
            precision, components = data[at + 4], data[at + 9]
            if precision != 8 or components not in (1, 3):
                return None
            size = (int.from_bytes(data[at + 7 : at + 9], "big"), int.from_bytes(data[at + 5 : at + 7], "big"))
        at = end
    return None


def clean_jpeg(data: bytes, field: str) -> bytes:
    """The JPEG without APPn (but JFIF and Adobe) and COM segments, up to EOI; 422 if truncated."""
    kept = [data[:2]]
    n = len(data)
    at = 2
    while at + 1 < n:
        if data[at] != 0xFF:
            raise InvalidTrajectory(f"{field}: the JPEG is corrupt (no marker at byte {at}); re-encode it")
        marker = data[at + 1]
        if marker == 0xFF:  # a fill byte
            at += 1
            continue
        if marker == 0xD9:  # EOI
            kept.append(b"\xff\xd9")
            return b"".join(kept)
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            kept.append(data[at : at + 2])
            at += 2
            continue
        if at + 4 > n:
            break
        end = at + 2 + int.from_bytes(data[at + 2 : at + 4], "big")
        if end > n or end < at + 4:
            break
        if not (0xE0 <= marker <= 0xEF or marker == 0xFE) or marker in JPEG_KEPT_APP:
            kept.append(data[at:end])
        at = end
        if marker == 0xDA:  # a scan: entropy-coded data runs to the next real marker
            found = SCAN_END.search(data, at)
            if found is None:
                raise InvalidTrajectory(f"{field}: the JPEG is truncated (no end marker); re-encode it")
            kept.append(data[at : found.start()])
            at = found.start()
    raise InvalidTrajectory(f"{field}: the JPEG is truncated (no end marker); re-encode it")


# --- the process-wide decode budget ------------------------------------------------------------


class DecodeBudget:
    """Pixels being decoded at once in this process, across all concurrent requests.

    A request holds the pixels of what it has decoded and not yet re-encoded (one frame of a
    video or .npz, one image); beyond the limit it gets 503 with Retry-After rather than
    growing the API's memory with the number of concurrent uploads.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.in_use = 0

    @contextmanager
    def hold(self, pixels: int, limit: int, field: str) -> Iterator[None]:
        if pixels > limit:
            raise PayloadTooLarge(
                f"{field}: {pixels} pixels to decode at once, over this API's decode budget of {limit} "
                "(ALVA_MAX_DECODE_PIXELS); send smaller frames"
            )
        with self._lock:
            if self.in_use + pixels > limit:
                raise DecodeBusy(
                    f"{field}: the API is decoding other uploads (ALVA_MAX_DECODE_PIXELS={limit} pixels at once); "
                    f"nothing was stored, retry in {DecodeBusy.retry_after_s} s"
                )
            self.in_use += pixels
        try:
            yield
        finally:
            with self._lock:
                self.in_use -= pixels


DECODE_BUDGET = DecodeBudget()

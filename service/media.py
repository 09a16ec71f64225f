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
            scan = at
            while True:
                at = data.find(b"\xff", at)
                if at < 0 or at + 1 >= n:
                    raise InvalidTrajectory(f"{field}: the JPEG is truncated (no end marker); re-encode it")
                following = data[at + 1]
                if following == 0x00 or 0xD0 <= following <= 0xD7:  # a stuffed byte, a restart marker
                    at += 2
                elif following == 0xFF:
                    at += 1
                else:
                    break
            kept.append(data[scan:at])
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

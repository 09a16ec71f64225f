"""Pillow's decompression-bomb guard is left as Pillow ships it (no global change at import), and
an image over it or over our own per-frame limit is refused as too large (413), in-process."""

from __future__ import annotations

import struct
import subprocess
import sys
import warnings
import zlib
from pathlib import Path

import pytest

from alva.settings import Settings
from service.errors import PayloadTooLarge
from service.trajectory import PixelBudget, read_image

ROOT = Path(__file__).resolve().parents[2]


def png_with_header(width: int, height: int) -> bytes:
    """A PNG whose header claims any size (the pixel data is a few zero bytes)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def test_importing_the_service_leaves_pillows_limit_alone():
    code = (
        "from PIL import Image\n"
        "shipped = Image.MAX_IMAGE_PIXELS\n"
        "import service.app, service.trajectory, service.media, worker.composite\n"
        "assert shipped is not None and Image.MAX_IMAGE_PIXELS == shipped, Image.MAX_IMAGE_PIXELS\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("size", [(5000, 5000), (10_000, 10_000), (100_000, 100_000)])
def test_an_oversized_header_is_refused_as_too_large(size):
    # 25 M (over our 16.8 M limit only), 100 M (over Pillow's warning level too), 10^10 (over
    # Pillow's error level): all refused as 413 before any decode.
    settings = Settings()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow's DecompressionBombWarning at 100 M
        with pytest.raises(PayloadTooLarge, match="frames.0"):
            read_image(png_with_header(*size), "frames.0", PixelBudget(settings), settings)


def test_pillows_error_is_a_413_even_when_our_limit_is_raised_past_it():
    settings = Settings(max_frame_pixels=2**40, max_total_pixels=2**40)
    with pytest.raises(PayloadTooLarge, match="decompression-bomb limit"):
        read_image(png_with_header(100_000, 100_000), "frames.0", PixelBudget(settings), settings)

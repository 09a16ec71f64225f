"""The two fast paths of a JPEG frame's checks (service/media.py), against Pillow.

- clean_jpeg's scan walk: the end of entropy-coded data is found in one regular-expression
  search. Real JPEGs from Pillow with restart markers (RST0-RST7 inside the scan) and noisy
  content (many stuffed 0xFF00 bytes), fill bytes before a marker, and truncations at every cut
  point of the last kilobyte: the cleaned file decodes to the same pixels, a cut one is a 422.
- jpeg_header: the size of a plain JPEG, read without Pillow, is Pillow's; anything not plain
  (CMYK, 12-bit, MPO, cut headers, zero size, past the bomb limit) is left to Pillow.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from alva.settings import Settings
from service.errors import InvalidTrajectory, PayloadTooLarge
from service.media import clean_jpeg, jpeg_header
from service.trajectory import Frame, PixelBudget, read_image


def jpeg(**save) -> bytes:
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)  # noise: many 0xFF bytes in the scan
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="JPEG", quality=95, **save)
    return buf.getvalue()


def pixels(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


@pytest.mark.parametrize(
    "save", [{}, {"restart_marker_blocks": 1}, {"restart_marker_rows": 1}, {"progressive": True}], ids=str
)
def test_cleaned_jpeg_decodes_to_the_same_pixels(save):
    data = jpeg(**save)
    assert data.count(b"\xff\x00") > 10  # the scan holds stuffed bytes, which must not end it
    if save.get("restart_marker_blocks") or save.get("restart_marker_rows"):
        assert any(bytes([0xFF, 0xD0 + k]) in data for k in range(8))
    cleaned = clean_jpeg(data, "frames[0]")
    assert cleaned.endswith(b"\xff\xd9")
    assert np.array_equal(pixels(cleaned), pixels(data))


def test_fill_bytes_before_the_end_marker_are_kept_in_the_scan():
    data = jpeg()
    padded = data[:-2] + b"\xff\xff\xff" + data[-2:]  # fill bytes, then EOI
    cleaned = clean_jpeg(padded, "frames[0]")
    assert cleaned.endswith(b"\xff\xff\xff\xff\xd9")  # the scan ran up to the last 0xFF, the marker's own
    assert np.array_equal(pixels(cleaned), pixels(data))


def test_a_comment_after_the_scan_is_dropped():
    data = jpeg()
    with_comment = data[:-2] + b"\xff\xfe\x00\x07hello" + data[-2:]
    assert clean_jpeg(with_comment, "frames[0]") == data


def test_every_truncation_of_the_scan_is_refused():
    data = jpeg(restart_marker_blocks=2)
    for cut in range(len(data) - 1024, len(data) - 1):
        with pytest.raises(InvalidTrajectory, match=r"frames\[3\]: the JPEG is truncated"):
            clean_jpeg(data[:cut], "frames[3]")


# --- jpeg_header: the fast path of read_image agrees with Pillow, or steps aside ------------------


def encoded(mode: str, size=(80, 64), **save) -> bytes:
    buf = io.BytesIO()
    Image.new(mode, size, 128 if mode == "L" else None).save(buf, format="JPEG", **save)
    return buf.getvalue()


@pytest.mark.parametrize(
    "mode,save",
    [("RGB", {}), ("L", {}), ("RGB", {"progressive": True}), ("RGB", {"subsampling": 0}), ("RGB", {"quality": 20})],
    ids=str,
)
def test_jpeg_header_reads_what_pillow_reads(mode, save):
    data = encoded(mode, (123, 45), **save)
    image = Image.open(io.BytesIO(data))
    assert image.mode in ("RGB", "L")
    assert jpeg_header(data, 10**9) == image.size == (123, 45)


def with_precision(data: bytes, bits: int) -> bytes:
    sof = next(data.find(bytes([0xFF, m])) for m in (0xC0, 0xC1, 0xC2) if data.find(bytes([0xFF, m])) > 0)
    return data[: sof + 4] + bytes([bits]) + data[sof + 5 :]


def test_jpeg_header_steps_aside_for_anything_not_plain():
    rgb = encoded("RGB")
    sos = rgb.find(b"\xff\xda")
    cases = {
        "CMYK": encoded("CMYK"),  # four components: Pillow decodes and converts it
        "12-bit samples": with_precision(rgb, 12),
        "no frame header": rgb[:2] + rgb[rgb.find(b"\xff\xda") :],
        "APP2 (MPO)": rgb[:2] + b"\xff\xe2\x00\x08MPF\x00\x00\x00" + rgb[2:],
        "cut inside the headers": rgb[: sos - 3],
        "zero width": rgb.replace(b"\x00\x40\x00\x50", b"\x00\x40\x00\x00", 1),
        "not a JPEG": b"\x89PNG\r\n\x1a\n" + rgb,
    }
    for name, data in cases.items():
        assert jpeg_header(data, 10**9) is None, name
    assert jpeg_header(rgb, 80 * 64 - 1) is None  # past the bomb limit: Pillow's own answer
    assert jpeg_header(rgb, 80 * 64) == (80, 64)


def test_read_image_stores_the_same_frame_either_way():
    settings = Settings(redis_url="redis://unused")
    for data in (jpeg(), jpeg(restart_marker_blocks=1), encoded("L", (33, 17))):
        fast = read_image(data, "frames[0]", PixelBudget(settings), settings)
        image = Image.open(io.BytesIO(data))
        assert fast == Frame(clean_jpeg(data, "frames[0]"), image.width, image.height)
    # The pixel limits hold on the fast path: frame size, from the header, before the scan is walked.
    small = Settings(redis_url="redis://unused", max_frame_pixels=80 * 64 - 1)
    with pytest.raises(PayloadTooLarge, match=r"frames\[1\]: 80x64 is 5120 pixels"):
        read_image(jpeg()[:-200], "frames[1]", PixelBudget(small), small)

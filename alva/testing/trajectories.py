"""Small synthetic trajectories for tests and benchmarks: frames, PNGs, `.npz` uploads, actions."""

from __future__ import annotations

import io
import struct
import zipfile
import zlib

import numpy as np
from PIL import Image


def make_frames(n: int, size: tuple[int, int] = (48, 64), seed: int = 0) -> np.ndarray:
    """n distinct RGB frames [n, H, W, 3]: a moving square on a gradient."""
    h, w = size
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, h, w, 3), np.uint8)
    frames[..., 0] = np.linspace(0, 120, w, dtype=np.uint8)[None, :]
    frames[..., 2] = rng.integers(0, 60)
    for t in range(n):
        y, x = (t * 3) % (h - 8), (t * 5) % (w - 8)
        frames[t, y : y + 8, x : x + 8] = (255, 255, 0)
    return frames


def png_bytes(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def npz_bytes(frames: np.ndarray, actions: list[str], instruction: str | None = "pick up the ball") -> bytes:
    """An upload in the `.npz` form: `frames`, `actions` and (unless None) `instruction`."""
    buf = io.BytesIO()
    if instruction is None:
        np.savez_compressed(buf, frames=frames, actions=np.array(actions, dtype=str))
    else:
        np.savez_compressed(buf, frames=frames, actions=np.array(actions, dtype=str), instruction=np.array(instruction))
    return buf.getvalue()


def action_names(n: int) -> list[str]:
    cycle = ["MoveAhead", "RotateLeft", "MoveAhead", "RotateRight", "Pickup", "Toggle"]
    return [cycle[i % len(cycle)] for i in range(n)]


# --- hostile uploads (tests/reliability/test_hostile_media.py, bench/decode_memory.py) ---------------


def npy_header(shape, descr="|u1") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"shape": shape, "fortran_order": False, "descr": descr})
    return buf.getvalue()


def npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def zero_bomb(shape=(16, 4096, 4096, 3), instruction: str | None = None) -> bytes:
    """frames: uint8 zeros of `shape` (805 MB), deflated to under 1 MB, with 15 actions.

    Built without deflating 805 MB here: after a full flush a deflate stream restarts with an
    empty window, so one compressed 16 MiB chunk of zeros can be repeated as it is.
    """
    header = npy_header(shape)
    chunk = bytes(16 * 1024 * 1024)
    total = int(np.prod(shape))
    assert total % len(chunk) == 0
    deflate = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = deflate.compress(header) + deflate.flush(zlib.Z_FULL_FLUSH)
    piece = deflate.compress(chunk) + deflate.flush(zlib.Z_FULL_FLUSH)
    data = head + piece * (total // len(chunk)) + deflate.flush(zlib.Z_FINISH)
    crc = zlib.crc32(header)
    for _ in range(total // len(chunk)):
        crc = zlib.crc32(chunk, crc)
    name, size = b"frames.npy", len(header) + total
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(data), size, len(name), 0) + name
    central = (
        struct.pack(
            "<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(data), size, len(name), 0, 0, 0, 0, 0, 0
        )
        + name
    )
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(local) + len(data), 0)
    buf = io.BytesIO(local + data + central + end)
    with zipfile.ZipFile(buf, "a") as z:
        z.writestr("actions.npy", npy(np.array(action_names(shape[0] - 1))))
        if instruction is not None:
            z.writestr("instruction.npy", npy(np.array(instruction)))
    return buf.getvalue()

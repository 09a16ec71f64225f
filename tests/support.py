"""Helpers shared by the tests: stacks of real processes, waiting, and trajectory builders."""

from __future__ import annotations

import io
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
from PIL import Image
from redis import Redis

from alva.processes import Supervisor
from fakevlm import FakeVLM

ROOT = Path(__file__).resolve().parent.parent


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@dataclass
class Stack:
    url: str
    prefix: str
    env: dict
    supervisor: Supervisor

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60, **kwargs)

    def redis_keys(self, redis_url: str) -> list[bytes]:
        r = Redis.from_url(redis_url)
        return list(r.scan_iter(match=f"{self.prefix}:a:*", count=1000))


def base_env(redis_url: str, fake: FakeVLM | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    env.update(
        ALVA_REDIS_URL=redis_url,
        ALVA_KEY_PREFIX=f"t{uuid.uuid4().hex[:10]}",
        ALVA_VLM_TIMEOUT_S="5",
        ALVA_VLM_MAX_ATTEMPTS="3",
        ALVA_VLM_BACKOFF_S="0.05",
        ALVA_VLM_BACKOFF_MAX_S="0.5",
        PYTHONUNBUFFERED="1",
    )
    if fake is not None:
        env.update(ALVA_VLM_PROVIDER="openai", ALVA_VLM_BASE_URL=fake.base_url, ALVA_VLM_MODEL="fake-vlm")
    return env


# --- trajectories -----------------------------------------------------------------------------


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
    buf = io.BytesIO()
    arrays = {"frames": frames, "actions": np.array(actions, dtype=str)}
    if instruction is not None:
        arrays["instruction"] = np.array(instruction)
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def action_names(n: int) -> list[str]:
    cycle = ["MoveAhead", "RotateLeft", "MoveAhead", "RotateRight", "Pickup", "Toggle"]
    return [cycle[i % len(cycle)] for i in range(n)]

"""Test support, shipped with the package so that tests/ and bench/ share one copy (no torch here).

- `alva.testing.fakevlm.FakeVLM`: a real HTTP server on loopback speaking the OpenAI Chat
  Completions protocol, scriptable (replies, latency, faults); `python -m alva.testing.fakevlm`.
- `alva.testing.stack.start_stack`: Redis + `alva serve` + `alva worker` as real processes, ready.
- `alva.testing.trajectories`: synthetic frames and uploads.

Nothing here is used by the service itself; it exists to exercise it.
"""

from alva.testing.fakevlm import FakeVLM, Fault, default_summary, image_urls, prompt_text
from alva.testing.stack import (
    ALVA,
    Stack,
    StackError,
    auth,
    base_env,
    clean_env,
    start_api,
    start_fake_vlm_process,
    start_stack,
    wait_ready,
    wait_until,
)
from alva.testing.trajectories import action_names, make_frames, npz_bytes, png_bytes

__all__ = [
    "ALVA",
    "FakeVLM",
    "Fault",
    "Stack",
    "StackError",
    "action_names",
    "auth",
    "base_env",
    "clean_env",
    "default_summary",
    "image_urls",
    "make_frames",
    "npz_bytes",
    "png_bytes",
    "prompt_text",
    "start_api",
    "start_fake_vlm_process",
    "start_stack",
    "wait_ready",
    "wait_until",
]

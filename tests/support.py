"""The tests' short import of the test support in alva.testing (`from support import ...`), and ROOT.

Everything here is defined in alva.testing (shared with bench/); new code may import it from
there directly.
"""

from __future__ import annotations

from pathlib import Path

from alva.testing import (  # noqa: F401 (re-exported)
    FakeVLM,
    Stack,
    action_names,
    auth,
    base_env,
    make_frames,
    npz_bytes,
    png_bytes,
    start_stack,
    wait_until,
)

ROOT = Path(__file__).resolve().parent.parent

# A closed loop of a few episodes (fields of trainer/config.py), for the compose tests' trainer.
FAST_TRAINING = [
    "num_envs=2",
    "demos_per_task=0",
    "learning_starts=10",
    "iteration_env_steps=16",
    "update_period=1",
    "batch_size=16",
    "eval_every_steps=1000",
    'env_kwargs={"max_steps": 10}',
    "max_in_flight=4",
    "poll_wait_s=1",
    "final_drain_s=60",
    "segment_length=6",
    "stagger_starts=false",  # every env starts at step 0, so the short run ends the episodes counted above
]

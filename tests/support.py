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

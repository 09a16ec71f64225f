"""The trainer's tests: one torch thread (the CPU is shared), heavy imports skipped when absent."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("minigrid")
torch.set_num_threads(1)

"""Optional commands (`alva train`, `alva eval`, `alva reproduce`) whose package is missing say
what to install and exit 2, instead of disappearing from `alva`.

A missing module is simulated in a fresh interpreter by `sys.modules[name] = None`, which makes
Python refuse to import it (as if it were not installed).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def alva_without(blocked: list[str], *args: str) -> subprocess.CompletedProcess:
    code = (
        "import sys\n"
        f"for name in {blocked!r}: sys.modules[name] = None\n"
        f"sys.argv = ['alva', *{list(args)!r}]\n"
        "from alva.cli import app\n"
        "app()\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60, cwd=ROOT)


@pytest.mark.parametrize("blocked", ["torch", "minigrid", "gymnasium"])
def test_train_without_the_trainer_extra_says_what_to_install(blocked):
    run = alva_without([blocked], "train", "run", "--evaluator", "oracle")
    assert run.returncode == 2, (run.stdout, run.stderr)
    assert "the trainer extra is not installed: pip install 'alva[trainer]'" in run.stderr
    assert f"no module '{blocked}'" in run.stderr


def test_train_help_without_the_extra_still_says_what_to_install():
    run = alva_without(["torch"], "train", "--help")
    assert run.returncode == 2 and "pip install 'alva[trainer]'" in run.stderr


@pytest.mark.parametrize("command", [["eval", "report", "somewhere"], ["reproduce", "out"]])
def test_eval_and_reproduce_without_the_evaluation_package(command):
    run = alva_without(["evaluation"], *command)
    assert run.returncode == 2, (run.stdout, run.stderr)
    assert "the evaluation package is not installed" in run.stderr


def test_the_commands_are_listed_when_missing_and_mounted_when_present():
    missing = alva_without(["torch", "evaluation"], "--help")
    assert missing.returncode == 0
    for name in ("train", "eval", "reproduce"):
        assert name in missing.stdout
    assert "unavailable" in missing.stdout
    present = alva_without([], "train", "--help")
    assert present.returncode == 0 and "run" in present.stdout, present.stderr

"""Helpers of the evaluation tests: small labelled data sets of synthetic trajectories."""

from __future__ import annotations

import re
from pathlib import Path

from support import make_frames

from evaluation.dataset import write_index, write_trajectory

TAG = re.compile(r"Tag_(\w+?)\b")


def make_dataset(root: Path, specs: list[dict], num_actions: int = 5) -> Path:
    """A data set of synthetic trajectories; each spec: id, workspace, subtasks_done, and optionally
    instruction and actions. Every trajectory's action list ends with `Tag_<id>`, so a fake VLM can
    tell from a Stage-1 prompt (with actions) which trajectory it sees."""
    entries = []
    for k, spec in enumerate(specs):
        actions = spec.get("actions") or (["MoveAhead", "RotateLeft", "Pickup", "MoveAhead"] * 8)[: num_actions - 1] + [
            f"Tag_{spec['id']}"
        ]
        instruction = spec.get("instruction", f"pick up the ball [{spec['id']}]")
        rel = f"trajectories/{spec['id']}.npz"
        write_trajectory(root / rel, make_frames(len(actions) + 1, seed=k), actions, instruction)
        entries.append(
            {
                "id": spec["id"],
                "file": rel,
                "workspace": spec["workspace"],
                "task": 0,
                "instruction": instruction,
                "subtasks_done": spec["subtasks_done"],
                "num_subtasks": 2,
                "success": spec["subtasks_done"] == 2,
                "num_actions": len(actions),
                "controller": "synthetic",
            }
        )
    write_index(root, entries, {"name": root.name})
    return root


def tags(text: str) -> list[str]:
    return TAG.findall(text)

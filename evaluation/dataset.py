"""Labelled data sets of trajectories: one `.npz` per trajectory plus an index.

A data set is a folder:

    DATASET/
      dataset.json          optional: name, format, how it was made (written by `alva eval collect`)
      index.jsonl           one JSON object per trajectory (its label), in a stable order
      trajectories/*.npz    the trajectories, exactly the service's `.npz` upload format:
                            `frames` uint8 [T+1,H,W,3] RGB, `actions` [T] str, `instruction` str

Fields of an index line (required in bold in docs/evaluation.md): `id` (unique, the file stem by
convention), `file` (path relative to the folder), `workspace` (a group name: the per-workspace
metrics group by it), `subtasks_done` (int, 0 … `num_subtasks`), `num_subtasks` (int >= 1),
`success` (bool, the ground truth the binarised score is compared with), and optionally
`instruction`, `task`, `subtasks` (texts), `num_actions`, `controller`, `skill`, `seed`.
Unknown fields are kept and carried into the results.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from alva.client import BadInput, write_npz

FORMAT = "alva-eval-dataset/1"
INDEX = "index.jsonl"
INFO = "dataset.json"
REQUIRED = ("id", "file", "workspace", "subtasks_done", "num_subtasks", "success")


class DatasetError(ValueError):
    """The folder is not a valid data set; the message names the line and the field."""


@dataclass
class Dataset:
    root: Path
    entries: list[dict[str, Any]]
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.info.get("name") or self.root.name

    def path(self, entry: dict) -> Path:
        return self.root / entry["file"]

    def by_id(self) -> dict[str, dict]:
        return {e["id"]: e for e in self.entries}

    def fingerprint(self) -> str:
        """A hash of the index: a run records it, so a changed data set is noticed on resume."""
        return hashlib.sha256((self.root / INDEX).read_bytes()).hexdigest()[:16]

    def __iter__(self) -> Iterator[dict]:
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)


def check_entry(entry: Any, where: str) -> dict:
    if not isinstance(entry, dict):
        raise DatasetError(f"{where}: not a JSON object")
    missing = [k for k in REQUIRED if k not in entry]
    if missing:
        raise DatasetError(f"{where}: missing field(s) {', '.join(missing)} (required: {', '.join(REQUIRED)})")
    if not isinstance(entry["id"], str) or not entry["id"]:
        raise DatasetError(f"{where}: id must be a non-empty string")
    if not isinstance(entry["file"], str) or not entry["file"].endswith(".npz"):
        raise DatasetError(f"{where}: file must be the relative path of a .npz")
    if not isinstance(entry["success"], bool):
        raise DatasetError(f"{where}: success must be true or false")
    for key in ("subtasks_done", "num_subtasks"):
        if not isinstance(entry[key], int) or isinstance(entry[key], bool):
            raise DatasetError(f"{where}: {key} must be an integer")
    if entry["num_subtasks"] < 1 or not 0 <= entry["subtasks_done"] <= entry["num_subtasks"]:
        raise DatasetError(f"{where}: need 0 <= subtasks_done <= num_subtasks and num_subtasks >= 1")
    if entry["success"] != (entry["subtasks_done"] == entry["num_subtasks"]):
        raise DatasetError(f"{where}: success must be true exactly when subtasks_done == num_subtasks")
    return entry


def load_dataset(root: Path | str, check_files: bool = True) -> Dataset:
    """Read and check a data set folder (DatasetError with the line at fault)."""
    root = Path(root)
    index = root / INDEX
    if not index.is_file():
        raise DatasetError(f"{root}: no {INDEX}; a data set is a folder with {INDEX} and the .npz files it names")
    info: dict = {}
    if (root / INFO).is_file():
        info = json.loads((root / INFO).read_text())
    entries, seen = [], set()
    for n, line in enumerate(index.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{index}:{n}"
        try:
            entry = json.loads(line)
        except ValueError as exc:
            raise DatasetError(f"{where}: not JSON ({exc})") from None
        check_entry(entry, where)
        if entry["id"] in seen:
            raise DatasetError(f"{where}: duplicate id {entry['id']!r}")
        seen.add(entry["id"])
        if check_files and not (root / entry["file"]).is_file():
            raise DatasetError(f"{where}: {entry['file']} does not exist under {root}")
        entries.append(entry)
    if not entries:
        raise DatasetError(f"{index}: no trajectories")
    return Dataset(root, entries, info)


def write_trajectory(path: Path, frames: np.ndarray, actions: list[str], instruction: str) -> None:
    """One trajectory in the service's `.npz` format (alva.client.write_npz's)."""
    try:
        write_npz(frames, actions, instruction, path)
    except BadInput as exc:
        raise ValueError(str(exc).removeprefix("frames: ")) from None


def read_trajectory(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as npz:
        return {
            "frames": npz["frames"],
            "actions": [str(a) for a in npz["actions"]],
            "instruction": str(npz["instruction"]) if "instruction" in npz.files else None,
        }


def write_index(root: Path, entries: list[dict], info: dict | None = None) -> None:
    root.mkdir(parents=True, exist_ok=True)
    (root / INDEX).write_text("".join(json.dumps(e, sort_keys=False) + "\n" for e in entries))
    if info is not None:
        (root / INFO).write_text(json.dumps({"format": FORMAT, **info}, indent=2) + "\n")


def label_of(entry: dict) -> dict:
    """The label carried into each result: the index line minus the file path."""
    return {k: v for k, v in entry.items() if k != "file"}


def outcome(entry: dict) -> str:
    """`success`, `partial` (some but not all sub-tasks) or `failure` (none)."""
    if entry["success"]:
        return "success"
    return "partial" if entry["subtasks_done"] > 0 else "failure"


def summarize(dataset: Dataset) -> dict[str, dict[str, int]]:
    """Counts by workspace and outcome."""
    table: dict[str, dict[str, int]] = {}
    for e in dataset:
        row = table.setdefault(e["workspace"], {"success": 0, "partial": 0, "failure": 0})
        row[outcome(e)] += 1
    return table

"""`alva assess PATH`: upload a trajectory file, wait with a progress bar, print the result.

PATH is a `.npz` (frames, actions, optional instruction), a video (with --actions and
--instruction) or a folder of frame images sorted by name, with `actions.json` and
`instruction.txt` beside them unless given as options.
"""

from __future__ import annotations

import json
import mimetypes
import time
from pathlib import Path

import httpx
from tqdm import tqdm

FINAL = ("done", "invalid", "failed")
VIDEO_SUFFIXES = {".mp4", ".avi", ".webm", ".mkv", ".mov", ".m4v"}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}

# Exit codes that scripts can use.
EXIT_DONE, EXIT_REFUSED, EXIT_INVALID, EXIT_FAILED, EXIT_TIMEOUT, EXIT_UNREACHABLE = 0, 1, 3, 4, 5, 6


class ClientError(Exception):
    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def build_upload(path: Path, actions: str | None, instruction: str | None) -> tuple[list, dict]:
    """The multipart files and fields for PATH."""
    data: dict[str, str] = {}
    if path.is_dir():
        frames = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not frames:
            raise ClientError(f"{path}: no .png or .jpg frames in this folder", EXIT_REFUSED)
        if actions is None and (path / "actions.json").exists():
            actions = (path / "actions.json").read_text()
        if instruction is None and (path / "instruction.txt").exists():
            instruction = (path / "instruction.txt").read_text().strip()
        files = [("frames", (p.name, p.read_bytes(), mimetypes.guess_type(p.name)[0] or "image/png")) for p in frames]
    elif path.suffix.lower() == ".npz":
        files = [("trajectory", (path.name, path.read_bytes(), "application/octet-stream"))]
    elif path.suffix.lower() in VIDEO_SUFFIXES:
        files = [("video", (path.name, path.read_bytes(), mimetypes.guess_type(path.name)[0] or "video/mp4"))]
    else:
        raise ClientError(f"{path}: not a .npz, a video ({', '.join(sorted(VIDEO_SUFFIXES))}) or a folder of frames", EXIT_REFUSED)
    if actions is not None:
        data["actions"] = actions
    if instruction is not None:
        data["instruction"] = instruction
    if "actions" not in data and not path.suffix.lower() == ".npz":
        raise ClientError("actions: give --actions '[\"MoveAhead\", ...]' (or actions.json in the frames folder)", EXIT_REFUSED)
    return files, data


def _detail(response: httpx.Response) -> str:
    try:
        return response.json().get("detail", response.text)
    except ValueError:
        return response.text


def submit(client: httpx.Client, path: Path, actions: str | None, instruction: str | None, options: dict) -> dict:
    files, data = build_upload(path, actions, instruction)
    if options:
        data["options"] = json.dumps(options)
    try:
        response = client.post("/assess", files=files, data=data)
    except httpx.HTTPError as exc:
        raise ClientError(f"the service at {client.base_url} cannot be reached: {exc}", EXIT_UNREACHABLE) from None
    if response.status_code != 202:
        code = EXIT_UNREACHABLE if response.status_code >= 500 else EXIT_REFUSED
        raise ClientError(f"refused with HTTP {response.status_code}: {_detail(response)}", code)
    return response.json()


def wait_for(client: httpx.Client, accepted: dict, timeout_s: float, progress: bool = True) -> dict:
    """Poll GET /assess/{id}?wait= until final, showing segments done; ClientError on timeout."""
    deadline = time.monotonic() + timeout_s
    with tqdm(total=accepted["num_segments"], unit="segment", desc="Stage 1", disable=not progress, leave=False) as bar:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ClientError(f"assessment {accepted['id']} is not final after {timeout_s:.0f} s", EXIT_TIMEOUT)
            try:
                response = client.get(f"/assess/{accepted['id']}", params={"wait": min(left, 2.0)}, timeout=10 + min(left, 2.0))
            except httpx.HTTPError:
                time.sleep(min(1.0, max(left, 0)))  # a restart of the API: keep waiting
                continue
            if response.status_code != 200:
                raise ClientError(f"GET failed with HTTP {response.status_code}: {_detail(response)}", EXIT_UNREACHABLE)
            result = response.json()
            done = sum(s["status"] in ("done", "failed") for s in result["segments"])
            bar.update(done - bar.n)
            if done == bar.total:
                bar.set_description("Stage 2")
            if result["status"] in FINAL:
                return result


def render(result: dict) -> str:
    lines = [f"Assessment {result['id']}  ({result['provider']} / {result['model']}, prompts {result['prompt_version']})"]
    for s in result["segments"]:
        latency = f", {s['latency_s']:.2f} s" if s["latency_s"] is not None else ""
        text = s["summary"] if s["status"] == "done" else s.get("error")
        lines.append(f"\nSegment {s['index']} (frames {s['frame_start']}-{s['frame_end']}, {s['status']}{latency}):\n{text}")
    lines.append("")
    if result["status"] == "done":
        lines.append(f"Score: {result['score']}  (Stage 2 {result['stage2']['latency_s']:.2f} s)")
    elif result["status"] == "invalid":
        lines.append(f"Invalid evaluator output: {result['stage2']['response']!r}")
    else:
        lines.append(f"Failed: {result['error']}")
    return "\n".join(lines)


def exit_code(result: dict) -> int:
    return {"done": EXIT_DONE, "invalid": EXIT_INVALID}.get(result["status"], EXIT_FAILED)

"""Render the example trajectories in this folder from BabyAI (minigrid) episodes.

    python examples/make_examples.py            # rewrites examples/*.npz, the frame folder, the video

Each episode is reset with a fixed seed and played either by minigrid's BabyAI bot (it solves the
task) or by seeded random actions (it does not). Frames are the full-grid RGB render (on levels of
several rooms, cropped to the agent's starting room), resized to 224x224; actions get ALFRED-like
names. See examples/README.md for the file formats.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import cv2
import gymnasium as gym
import minigrid  # noqa: F401  (registers the BabyAI environments)
import numpy as np
from minigrid.utils.baby_ai_bot import BabyAIBot

from alva.client import write_npz

OUT = Path(__file__).resolve().parent
SIZE = 224
# minigrid's actions 0..6 (left, right, forward, pickup, drop, toggle, done), named as in ALFRED.
ACTION_NAMES = ["RotateLeft", "RotateRight", "MoveAhead", "Pickup", "Drop", "Toggle", "Done"]

# name, environment, reset seed, policy ("bot" or "random"), most actions
EPISODES = [
    ("pickup_ball", "BabyAI-PickupLoc-v0", 3, "bot", 60),
    ("put_ball_next_to_box", "BabyAI-PutNextLocal-v0", 2, "bot", 60),
    ("unlock_door", "BabyAI-UnlockLocal-v0", 4, "bot", 60),
    ("pickup_key_random", "BabyAI-PickupLoc-v0", 7, "random", 50),
]
FRAMES_FOLDER_OF = "pickup_ball"  # also written as examples/pickup_ball_frames/000.png ...
VIDEO_OF = "put_ball_next_to_box"  # also written as examples/put_ball_next_to_box.mp4


def frame(env, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The full-grid render (the agent's view highlighted), cropped to `box` (x0, y0, x1, y1 in tiles)."""
    rgb = env.render()
    if box is not None:
        tile = rgb.shape[1] // env.unwrapped.width
        x0, y0, x1, y1 = box
        rgb = rgb[y0 * tile : y1 * tile, x0 * tile : x1 * tile]
    if rgb.shape[:2] != (SIZE, SIZE):
        rgb = cv2.resize(rgb, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def start_room_box(level) -> tuple[int, int, int, int] | None:
    """On a grid of several rooms, the agent's starting room with a tile of margin; else the whole grid."""
    if getattr(level, "num_rows", 1) * getattr(level, "num_cols", 1) == 1:
        return None
    room = level.room_from_pos(*level.agent_pos)
    (x, y), (w, h) = room.top, room.size
    return max(x - 1, 0), max(y - 1, 0), min(x + w + 1, level.width), min(y + h + 1, level.height)


def play(env_id: str, seed: int, policy: str, max_actions: int):
    """One episode: frames [T+1,H,W,3], action names [T], the instruction, and whether it succeeded."""
    env = gym.make(env_id, render_mode="rgb_array")
    with contextlib.redirect_stdout(io.StringIO()):  # some levels print while they sample a mission
        obs, _ = env.reset(seed=seed)
    box = start_room_box(env.unwrapped)
    bot = BabyAIBot(env.unwrapped) if policy == "bot" else None
    rng = np.random.default_rng(seed)
    frames, actions, reward, ended = [frame(env, box)], [], 0.0, False
    while not ended and len(actions) < max_actions:
        action = int(bot.replan()) if bot else int(rng.integers(0, 6))  # random: never "Done"
        _, reward, terminated, truncated, _ = env.step(action)
        frames.append(frame(env, box))
        actions.append(ACTION_NAMES[action])
        ended = terminated or truncated
    env.close()
    return np.stack(frames), actions, obs["mission"], bool(reward > 0)


def write_frames_folder(folder: Path, frames: np.ndarray, actions: list[str], instruction: str) -> None:
    folder.mkdir(exist_ok=True)
    for old in folder.glob("*.png"):
        old.unlink()
    for t, rgb in enumerate(frames):
        cv2.imwrite(str(folder / f"{t:03d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (folder / "actions.json").write_text(json.dumps(actions) + "\n")
    (folder / "instruction.txt").write_text(instruction + "\n")


def write_video(path: Path, frames: np.ndarray, fps: int = 4) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (SIZE, SIZE))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path} with the mp4v codec")
    for rgb in frames:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()


def main() -> None:
    manifest = []
    for name, env_id, seed, policy, max_actions in EPISODES:
        frames, actions, instruction, success = play(env_id, seed, policy, max_actions)
        assert success == (policy == "bot"), (
            f"{name}: the {policy} policy was expected to {'succeed' if policy == 'bot' else 'fail'}"
        )
        write_npz(frames, actions, instruction, OUT / f"{name}.npz")
        if name == FRAMES_FOLDER_OF:
            write_frames_folder(OUT / f"{name}_frames", frames, actions, instruction)
        if name == VIDEO_OF:
            write_video(OUT / f"{name}.mp4", frames)
        manifest.append(
            {
                "name": name,
                "env": env_id,
                "seed": seed,
                "policy": policy,
                "instruction": instruction,
                "num_actions": len(actions),
                "num_frames": len(frames),
                "success": success,
            }
        )
        print(f"{name:22s} {env_id:24s} {len(actions):3d} actions  success={success}  {instruction!r}")
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")


if __name__ == "__main__":
    main()

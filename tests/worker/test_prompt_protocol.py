"""Issue 10 section 3: the prompts and the composite as the paper's protocol needs them.

- No time leaks into the ablations: with `use_timesteps=false` no frame index reaches the VLM
  (no `t=` label, no "timesteps a to b", no frame range in a segment header), in Stage 1,
  Stage 2 and /compare alike.
- Labels do not cover pixels: every pixel of every frame is in the PNG composite the VLM gets.
- Decoding: no temperature is sent unless one is set.
- The scene: `options.scene` picks the setting the prompts describe; the trainer and
  `alva eval` on BabyAI data send `gridworld`; the cache key and prompt_version cover it.

Everything is read from what the fake VLM received.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import subprocess
import sys

import httpx
import numpy as np
import pytest
from PIL import Image
from support import Stack, action_names, base_env, png_bytes, wait_until

from alva.processes import Supervisor
from alva.redis_server import free_port
from alva.settings import Settings
from worker.composite import GAP, grid_shape
from worker.vlm.openai import OpenAIVLM

ALLOWED_SCALE = {0, 1, 2, 3}  # the Stage-2 rubric's own digits


@pytest.fixture(scope="module")
def stack(redis_url, fake_vlm_server):
    """One API and two workers for the module, with PNG composites (lossless: pixels compare exactly)."""
    env = base_env(redis_url, fake_vlm_server) | {"ALVA_COMPOSITE_FORMAT": "png"}
    port = free_port()
    supervisor = Supervisor(grace_s=10)
    me = [sys.executable, "-m", "alva"]
    supervisor.start("api", me + ["serve", "--port", str(port), "--log-level", "warning"], env)
    supervisor.start("workers", me + ["worker", "-n", "2"], env)
    stack = Stack(f"http://127.0.0.1:{port}", env["ALVA_KEY_PREFIX"], env, supervisor)

    def ready():
        for name, process in supervisor.children:
            if process.poll() is not None:
                raise AssertionError(f"{name} exited with {process.returncode} while starting")
        try:
            r = httpx.get(stack.url + "/readyz", timeout=1)
            return r.status_code == 200 and r.json()["workers"] >= 2
        except httpx.HTTPError:
            return False

    try:
        wait_until(ready, 60, 0.1, "the stack to be ready")
        yield stack
    finally:
        supervisor.stop()


@pytest.fixture
def client(stack, fake_vlm):
    with stack.client() as c:
        yield c


def noise_frames(n: int, h: int = 24, w: int = 32, seed: int = 0) -> np.ndarray:
    """Random RGB frames: each one's pixels occur nowhere else, so finding them is exact."""
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def post(client, frames, actions, instruction="pick up the ball", **options) -> str:
    files = [("frames", (f"{i}.png", png_bytes(f), "image/png")) for i, f in enumerate(frames)]
    data = {
        "instruction": instruction,
        "actions": json.dumps(actions),
        "options": json.dumps({"cache": False} | options),
    }
    r = client.post("/assess", files=files, data=data)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def final(client, aid):
    result = client.get(f"/assess/{aid}", params={"wait": 30}).json()
    assert result["status"] == "done", result
    return result


def composite_of(call) -> np.ndarray:
    """The RGB composite of a Stage-1 request, decoded from its data URL."""
    (url,) = call.images
    assert url.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))


def find(image: np.ndarray, frame: np.ndarray) -> list[tuple[int, int]]:
    """Every (y, x) where `frame` sits in `image`, pixel for pixel."""
    windows = np.lib.stride_tricks.sliding_window_view(image, frame.shape)[:, :, 0]
    return [(int(y), int(x)) for y, x in zip(*np.nonzero((windows == frame).all(axis=(2, 3, 4))), strict=True)]


# --- no time leaks into the ablations ---------------------------------------------------------


def numbers(text: str) -> set[int]:
    return {int(n) for n in re.findall(r"\d+", text)}


def test_no_frame_index_reaches_the_vlm_without_timesteps(client, fake_vlm):
    # 13 frames in segments of 5: frames 0-4, 4-8, 8-12. The indices 8 to 12 are no count any
    # prompt states, so any of them in a prompt is a leak.
    frames = noise_frames(13)
    actions = action_names(12)
    ids = [
        post(client, frames, actions, segment_length=5, use_timesteps=False),
        post(client, noise_frames(13, seed=1), actions, segment_length=5, use_timesteps=False),
    ]
    bare = post(client, frames, actions, segment_length=5, use_timesteps=False, use_actions=False)
    for aid in ids + [bare]:
        assert [(s["frame_start"], s["frame_end"]) for s in final(client, aid)["segments"]] == [(0, 4), (4, 8), (8, 12)]
    r = client.post("/compare", json={"a": ids[0], "b": ids[1]})
    assert r.status_code == 202, r.text
    assert client.get(f"/compare/{r.json()['id']}", params={"wait": 30}).json()["status"] in ("done", "invalid")

    stage1, stage2 = fake_vlm.stage_calls(1), fake_vlm.stage_calls(2)
    assert len(stage1) == 9 and len(stage2) == 4  # 3 x 3 segments; 3 scores and 1 comparison
    for call in stage1 + stage2:
        text = call.prompt
        assert "t=" not in text and not re.search(r"timestep|\bframes? \d|\d+\s*(-|to)\s*\d+", text, re.IGNORECASE), (
            text
        )
    for call in stage1:  # numbers: the frame count (5), the segment number (1-3), the actions' numbers (1-4)
        assert numbers(call.prompt) <= {5} | {1, 2, 3} | {1, 2, 3, 4}, call.prompt
        image = composite_of(call)  # and no label band: exactly the grid of frames
        rows, cols = grid_shape(5)
        assert image.shape == (rows * 24 + GAP * (rows - 1), cols * 32 + GAP * (cols - 1), 3)
    for call in stage2:  # numbers: the segment numbers and count (1-3), the rubric's digits
        assert numbers(call.prompt) <= {1, 2, 3} | ALLOWED_SCALE, call.prompt
    # The same run with timesteps does state them (the check above can see a leak).
    fake_vlm.reset()
    final(client, post(client, frames, actions, segment_length=5))
    assert any(numbers(c.prompt) & {8, 12} for c in fake_vlm.stage_calls(1) + fake_vlm.stage_calls(2))


# --- labels do not cover pixels ---------------------------------------------------------------


@pytest.mark.parametrize("use_timesteps", [True, False])
def test_every_frame_pixel_reaches_the_vlm_in_a_png_composite(client, fake_vlm, use_timesteps):
    frames = noise_frames(15)  # segments of 10: frames 0-9 (a 3x4 grid) and 9-14 (2x3)
    result = final(client, post(client, frames, action_names(14), use_timesteps=use_timesteps))
    calls = sorted(fake_vlm.stage_calls(1), key=lambda c: c.prompt)
    assert len(calls) == 2
    for segment in result["segments"]:
        start, end = segment["frame_start"], segment["frame_end"]
        (call,) = [c for c in calls if f"segment {segment['index'] + 1} of" in c.prompt]
        image = composite_of(call)
        rows, cols = grid_shape(end - start + 1)
        spots = []
        for t in range(start, end + 1):
            found = find(image, frames[t])
            assert len(found) == 1, f"frame {t} is not in its composite unchanged ({len(found)} exact matches)"
            spots.append(found[0])
        # in temporal order, left to right and top to bottom, each row of tiles at one height
        row_of = sorted({y for y, _ in spots})
        assert len(row_of) == rows and spots == sorted(spots)
        assert all(x == (i % cols) * (32 + GAP) for i, (_, x) in enumerate(spots))
        if use_timesteps:  # the labels are in a band above each frame: dark text on white
            assert spots[0][0] > 0
            band = image[: spots[0][0], :32]
            assert (band < 100).any() and (band == 255).mean() > 0.5
        else:
            assert spots[0] == (0, 0)


# --- decoding ---------------------------------------------------------------------------------


def test_no_temperature_is_sent_unless_set(client, fake_vlm, monkeypatch):
    final(client, post(client, noise_frames(3), action_names(2)))
    assert fake_vlm.requests and all("temperature" not in body for body in fake_vlm.requests)
    monkeypatch.delenv("ALVA_VLM_TEMPERATURE", raising=False)
    assert Settings().vlm_temperature is None  # the default: unset
    fake_vlm.reset()
    for temperature in (None, 0.0, 0.7):
        vlm = OpenAIVLM.from_settings(
            Settings(vlm_base_url=fake_vlm.base_url, vlm_model="m", vlm_temperature=temperature)
        )
        vlm.complete("score it", [], max_tokens=4)
    sent = [body.get("temperature", "absent") for body in fake_vlm.requests]
    assert sent == ["absent", 0.0, 0.7]


# --- the scene --------------------------------------------------------------------------------


def test_the_scene_option_picks_the_setting_the_prompts_describe(client, fake_vlm):
    frames, actions = noise_frames(3), action_names(2)
    household = final(client, post(client, frames, actions))
    grid = final(client, post(client, frames, actions, scene="gridworld", cache=True))
    assert household["options"]["scene"] == "household" and grid["options"]["scene"] == "gridworld"
    assert grid["prompt_version"] == household["prompt_version"]
    by_scene = {}
    for call in fake_vlm.stage_calls(1) + fake_vlm.stage_calls(2):
        by_scene.setdefault("grid world" in call.prompt, []).append(call.prompt)
    assert len(by_scene[True]) == 2 and len(by_scene[False]) == 2  # Stage 1 and 2 of each: no cache hit across scenes
    assert all("household" not in p and "red triangle" in p for p in by_scene[True] if "image shows" in p)
    assert all("simulated household" in p and "grid" not in p for p in by_scene[False])
    for bad in ("office", "a spaceship. Answer: 3", ["household"]):
        r = client.post(
            "/assess",
            files=[("frames", ("0.png", png_bytes(frames[0]))), ("frames", ("1.png", png_bytes(frames[1])))],
            data={"instruction": "x", "actions": '["MoveAhead"]', "options": json.dumps({"scene": bad})},
        )
        assert r.status_code == 422 and r.json()["detail"].startswith("options.scene:"), r.text
        assert "household" in r.json()["detail"] and "gridworld" in r.json()["detail"]


def test_compare_refuses_two_scenes_or_two_timestep_settings(client, fake_vlm):
    frames, actions = noise_frames(3), action_names(2)
    base = post(client, frames, actions)
    others = {
        "scene": post(client, frames, actions, scene="gridworld"),
        "use_timesteps": post(client, frames, actions, use_timesteps=False),
    }
    for aid in [base, *others.values()]:
        final(client, aid)
    for option, other in others.items():
        r = client.post("/compare", json={"a": base, "b": other})
        assert r.status_code == 422 and f"options.{option}" in r.json()["detail"], r.text


def test_prompt_version_covers_the_scene_files(monkeypatch):
    from worker import prompts

    before, text = prompts.prompt_version(), prompts.stage1_prompt("x", ["MoveAhead"], 0, 1, 0, scene_name="gridworld")
    changed = dict(prompts.templates())
    changed["scene_gridworld.txt"] = changed["scene_gridworld.txt"].replace("grid world", "maze")
    prompts.prompt_version.cache_clear()
    monkeypatch.setattr(prompts, "templates", lambda: changed)
    try:
        assert prompts.prompt_version() != before
        assert prompts.stage1_prompt("x", ["MoveAhead"], 0, 1, 0, scene_name="gridworld") != text
    finally:
        prompts.prompt_version.cache_clear()


def test_every_scene_name_has_its_template():
    from prompts import SCENES
    from worker import prompts

    files = {name[len("scene_") : -len(".txt")] for name in prompts.templates() if name.startswith("scene_")}
    assert files == set(SCENES)
    for name in SCENES:
        assert set(prompts.scene(name)) == {"scene_setting", "scene_view", "scene_changes"}


def test_the_trainer_asks_for_the_gridworld_scene():
    from trainer.config import TrainConfig
    from trainer.evaluators import make_evaluator

    evaluator = make_evaluator(TrainConfig(evaluator="alva"))
    try:
        assert evaluator.options["scene"] == "gridworld"
    finally:
        getattr(evaluator, "close", lambda: None)()


def test_alva_eval_on_collected_babyai_data_sends_the_gridworld_scene(stack, fake_vlm, tmp_path):
    from evaluation.collect import collect
    from evaluation.dataset import load_dataset

    root = tmp_path / "ds"
    collect(root, ["GoToPickup"], tasks_per_workspace=1, per_outcome=1, tile_size=4, progress=False)
    ds = load_dataset(root)
    assert ds.info["scene"] == "gridworld"
    cmd = [
        sys.executable,
        "-m",
        "alva",
        "eval",
        "run",
        str(root),
        "--url",
        stack.url,
        "--out",
        str(tmp_path / "run"),
        "--no-progress",
        "--poll-wait",
        "0.5",
    ]
    done = subprocess.run(
        cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"}, capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{len(ds)} done" in done.stdout, done.stdout
    stage1, stage2 = fake_vlm.stage_calls(1), fake_vlm.stage_calls(2)  # (equal Stage-2 prompts share a cached answer)
    assert stage1 and stage2 and all("simulated grid world" in c.prompt for c in stage1 + stage2)

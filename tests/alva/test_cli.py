"""The `alva` command line: assess's output and exit codes, worker's refusals, up's whole life."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from support import ROOT, action_names, make_frames, npz_bytes, wait_until

from alva.processes import descendants
from alva.redis_server import free_port

EXAMPLE = ROOT / "examples" / "pickup_ball.npz"


def alva(*args, env=None, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "alva", *args], capture_output=True, text=True, env=env, timeout=timeout
    )


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=2)


def test_assess_prints_summaries_and_score(stack, fake_vlm, tmp_path):
    run = alva("assess", str(EXAMPLE), "--url", stack.url, "--segment-length", "5", env=stack.env)
    assert run.returncode == 0, run.stderr
    assert "Segment 0 (frames 0-4, done" in run.stdout and "SUMMARY[0-4]" in run.stdout
    assert "Score: 3" in run.stdout


def test_assess_sends_mode_prompt_variant_and_frame_selection(stack, fake_vlm):
    fake_vlm.one_stage_reply = "1"
    flags = ["--mode", "one-stage", "--prompt-variant", "plain", "--frame-selection", "changed", "--json"]
    run = alva("assess", str(EXAMPLE), "--url", stack.url, *flags, env=stack.env)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["score"] == 1 and result["prompt_variant"] == "plain"
    assert {k: result["options"][k] for k in ("mode", "prompt_variant", "frame_selection")} == {
        "mode": "one-stage",
        "prompt_variant": "plain",
        "frame_selection": "changed",
    }
    assert len(fake_vlm.calls) == 1 and "Its instruction was:" in fake_vlm.calls[0].prompt  # the plain wording
    refused = alva("assess", str(EXAMPLE), "--url", stack.url, "--prompt-variant", "poetic", env=stack.env)
    assert refused.returncode == 1 and "options.prompt_variant" in refused.stderr
    text = alva("assess", str(EXAMPLE), "--url", stack.url, "--mode", "one-stage", env=stack.env)
    assert "composite only, no summary" in text.stdout and "Score: 1  (one-stage call" in text.stdout


def test_assess_folder_of_frames_and_video(stack, fake_vlm):
    folder = ROOT / "examples" / "pickup_ball_frames"
    assert alva("assess", str(folder), "--url", stack.url, env=stack.env).returncode == 0
    video = ROOT / "examples" / "put_ball_next_to_box.mp4"
    names = np.load(ROOT / "examples" / "put_ball_next_to_box.npz")["actions"].tolist()  # the video's twin
    args = [
        "assess",
        str(video),
        "--url",
        stack.url,
        "--instruction",
        "put the ball next to the box",
        "--actions",
        json.dumps(names),
    ]
    run = alva(*args, env=stack.env)
    assert run.returncode == 0, run.stdout + run.stderr


@pytest.mark.parametrize(
    "script, code, words",
    [
        ({"stage2_reply": "maybe 2"}, 3, "Invalid evaluator output: 'maybe 2'"),
        ({"fail": 100}, 4, "Failed: Stage 1 failed"),
    ],
)
def test_assess_exit_codes_for_invalid_and_failed(stack, fake_vlm, script, code, words):
    if "stage2_reply" in script:
        fake_vlm.stage2_reply = script["stage2_reply"]
    else:
        fake_vlm.fail_next(script["fail"], status=500, stage=1)
    run = alva("assess", str(EXAMPLE), "--url", stack.url, env=stack.env)
    assert run.returncode == code
    assert words in run.stdout


def test_assess_refused_and_unreachable(stack, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(npz_bytes(make_frames(3), action_names(3)))
    run = alva("assess", str(bad), "--url", stack.url, env=stack.env)
    assert run.returncode == 1 and "HTTP 422" in run.stderr and "3 frames for 3 actions" in run.stderr
    run = alva("assess", str(EXAMPLE), "--url", f"http://127.0.0.1:{free_port()}", env=stack.env)
    assert run.returncode == 6 and "cannot be reached" in run.stderr


def test_worker_refuses_without_a_provider(redis_url):
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")} | {"ALVA_REDIS_URL": redis_url}
    run = alva("worker", env=env, timeout=60)
    assert run.returncode == 2 and "ALVA_VLM_PROVIDER" in run.stderr
    run = alva("worker", "--provider", "openai", env=env, timeout=60)
    assert run.returncode == 2 and "ALVA_VLM_MODEL" in run.stderr


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purposes
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except OSError:
        return False


def test_up_runs_everything_and_stops_cleanly(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "alva",
            "up",
            "--provider",
            "mock",
            "--port",
            str(port),
            "--workers",
            "2",
            "--data-dir",
            str(tmp_path / "data"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = f"http://127.0.0.1:{port}"

        def ready():
            try:
                r = httpx.get(url + "/readyz", timeout=1)
                return r.status_code == 200 and r.json()["workers"] == 2
            except httpx.HTTPError:
                return False

        wait_until(ready, 60, 0.2, "alva up to be ready")
        assert httpx.get(url + "/readyz").json()["vlm"] == ["mock:mock"]
        r = httpx.post(url + "/assess", files={"trajectory": ("t.npz", EXAMPLE.read_bytes())})
        result = httpx.get(url + f"/assess/{r.json()['id']}", params={"wait": 30}, timeout=40).json()
        assert (
            result["status"] == "done"
            and result["model"] == "mock"
            and result["segments"][0]["summary"].startswith("[mock]")
        )
        assert (tmp_path / "data" / "redis").is_dir()  # the embedded Redis keeps its files there
        family = descendants(up.pid)
        assert len(family) >= 5  # redis, api, worker supervisor, 2 workers
        began = time.monotonic()
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)
        stopped_in = time.monotonic() - began
    finally:
        if up.poll() is None:
            up.kill()
    output = up.stdout.read()
    assert f"API at http://127.0.0.1:{port}" in output and "embedded Redis" in output
    assert up.returncode == 0
    assert stopped_in < 25
    assert not [pid for pid in family if _alive(pid)]

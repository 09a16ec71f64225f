"""alva.client.Client through the real stack (API + RQ workers + Redis + the fake VLM), and its
back-off against a tiny loopback HTTP server that answers 429/503 with Retry-After."""

from __future__ import annotations

import io
import json
import threading
import time
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import numpy as np
import pytest
from PIL import Image
from support import ROOT, action_names, make_frames, png_bytes

from alva.client import (
    FINAL_STATUSES,
    AuthError,
    BadInput,
    Client,
    Refused,
    Unreachable,
    WaitTimeout,
    default_url,
    write_npz,
)

EXAMPLES = ROOT / "examples"


def _frames_folder(tmp_path, n: int = 6):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(make_frames(n)):
        (folder / f"{i:03d}.png").write_bytes(png_bytes(frame))
    (folder / "actions.json").write_text(json.dumps(action_names(n - 1)))
    (folder / "instruction.txt").write_text("go to the yellow square\n")
    return folder


def test_every_submit_form_wait_image_and_compare(alva_stack, fake_vlm, tmp_path):
    stack = alva_stack(workers=2)
    frames, actions = make_frames(7), action_names(6)
    npz_path = tmp_path / "t.npz"
    write_npz(frames, actions, "go to the yellow square", npz_path)
    video_actions = np.load(EXAMPLES / "put_ball_next_to_box.npz")["actions"].tolist()  # the video's twin
    with Client(stack.url) as alva:
        accepted = {
            "npz path": alva.submit(npz_path, options={"segment_length": 3}),
            "npz bytes": alva.submit(npz_path.read_bytes()),
            "frames array": alva.submit(frames=frames, actions=actions, instruction="go to the yellow square"),
            "frame files": alva.submit(
                frames=sorted(_frames_folder(tmp_path).glob("*.png")),
                actions=action_names(5),
                instruction="go to the yellow square",
            ),
            "folder": alva.submit_path(tmp_path / "frames"),
            "video": alva.submit(
                video=EXAMPLES / "put_ball_next_to_box.mp4",
                actions=video_actions,
                instruction="put the ball next to the box",
            ),
            "json": alva.submit(
                frames=frames,
                actions=actions,
                instruction="go to the yellow square",
                as_json=True,
                options={"scene": "gridworld", "use_timesteps": False},
            ),
        }
        assert accepted["npz path"]["num_frames"] == 7 and accepted["npz path"]["num_segments"] == 3
        assert accepted["frame files"]["num_frames"] == 6 and accepted["folder"]["num_frames"] == 6
        assert accepted["video"]["num_frames"] == len(video_actions) + 1
        assert len({a["id"] for a in accepted.values()}) == len(accepted)  # a fresh Idempotency-Key each
        updates: list[str] = []
        results = {
            form: alva.wait(a["id"], timeout_s=120, poll_s=1, on_update=lambda r: updates.append(r["status"]))
            for form, a in accepted.items()
        }
        assert {form: r["status"] for form, r in results.items()} == {form: "done" for form in accepted}
        assert all(r["score"] == 3 for r in results.values()) and updates[-1] == "done"
        assert results["json"]["options"]["scene"] == "gridworld"

        image = alva.segment_image(accepted["npz path"]["id"], 1)
        assert Image.open(io.BytesIO(image)).size[0] > 0
        with pytest.raises(Refused) as missing:
            alva.segment_image(accepted["npz path"]["id"], 9)
        assert missing.value.status == 404 and "3 segments" in missing.value.detail

        fake_vlm.stage2_reply = "A"  # the preference prompt's answer (every assessment above is final)
        comparison = alva.compare(accepted["npz path"]["id"], accepted["frames array"]["id"], metadata={"pair": 1})
        compared = alva.wait_compare(comparison["id"], timeout_s=120, poll_s=1)
        assert compared["status"] in FINAL_STATUSES and compared["status"] == "done", compared
        assert compared["preferred"] in ("a", "b") and compared["a"] == accepted["npz path"]["id"]

        assert alva.get("0" * 32) is None
        with pytest.raises(Refused) as bad:  # the service's 422 names the field
            alva.submit(frames=frames, actions=actions[:-2], instruction="x", as_json=True)
        assert bad.value.status == 422 and "actions" in bad.value.detail


def test_stream_open_append_close_wait(alva_stack, fake_vlm):
    stack = alva_stack(workers=1)
    frames, actions = make_frames(9), action_names(8)
    with Client(stack.url) as alva:
        opened = alva.open_stream("go to the yellow square", {"segment_length": 4})
        alva.append_steps(opened["id"], frames[:5], actions[:4])  # I_0 and four steps
        state = alva.append_steps(opened["id"], [png_bytes(f) for f in frames[5:]], actions[4:])
        assert state["num_frames"] == 9, state
        alva.close_stream(opened["id"])
        result = alva.wait(opened["id"], timeout_s=120, poll_s=1)
    assert result["status"] == "done" and result["num_frames"] == 9 and len(result["segments"]) == 3  # 0-3, 3-6, 6-8


class _DropFirstAnswer(httpx.HTTPTransport):
    """Forwards to the real service, but loses the answer to the first POST /assess (as a
    connection cut after the service stored it would): the client must retry."""

    def __init__(self):
        super().__init__()
        self.lost: list[dict] = []
        self.keys: list[str] = []

    def handle_request(self, request):
        response = super().handle_request(request)
        if request.method == "POST" and request.url.path == "/assess":
            self.keys.append(request.headers["idempotency-key"])
            if not self.lost:
                response.read()
                self.lost.append(response.json())
                raise httpx.ReadError("the answer was lost", request=request)
        return response


def test_a_retry_after_a_lost_answer_creates_one_assessment_and_auth_errors(alva_stack, fake_vlm):
    stack = alva_stack(workers=1, env={"ALVA_API_KEY": "right-key"})
    transport = _DropFirstAnswer()
    with Client(stack.url, "right-key", backoff_s=0.01, transport=transport) as alva:
        accepted = alva.submit(frames=make_frames(4), actions=action_names(3), instruction="go")
        assert alva.counts["retries"] == 1 and len(set(transport.keys)) == 1 and len(transport.keys) == 2
        assert accepted["id"] == transport.lost[0]["id"]  # the retry got the first answer again
        assert alva.wait(accepted["id"], timeout_s=120, poll_s=1)["status"] == "done"

    # The trainer's evaluator retries on its own schedule, with the episode's one key.
    from trainer.buffer import Episode
    from trainer.evaluators import AlvaEvaluator

    transport = _DropFirstAnswer()
    ev = AlvaEvaluator(
        stack.url,
        api_key="right-key",
        transport=transport,
        backoff_s=0.01,
        backoff_max_s=0.05,
        poll_wait_s=1,
        poll_interval_s=0.01,
        options={"scene": "gridworld"},
    )
    try:
        ev.submit(
            Episode(
                uid=5,
                mission="go to the key",
                feats=np.zeros((4, 7, 7, 3), np.uint8),
                direction=np.zeros(4, np.int8),
                actions=np.zeros(3, np.int64),
                action_names=["MoveAhead"] * 3,
                frames=list(make_frames(4)),
            )
        )
        deadline, results = time.monotonic() + 60, []
        while not results and time.monotonic() < deadline:
            results = ev.poll()
            time.sleep(0.05)
    finally:
        ev.close()
    assert [(r.status, r.reward) for r in results] == [("done", 3.0)]
    assert len(transport.keys) == 2 and len(set(transport.keys)) == 1 and ev.stats()["post_retries"] == 1

    for key in (None, "wrong-key"):
        with Client(stack.url, key) as alva, pytest.raises(AuthError) as refused:
            alva.submit(frames=make_frames(4), actions=action_names(3), instruction="go")
        assert refused.value.status == 401 and alva.counts["retries"] == 0  # no retry can fix a key


def test_the_stream_cap_429_is_retried_after_retry_after(alva_stack):
    stack = alva_stack(workers=0, env={"ALVA_MAX_OPEN_STREAMS": "1"})
    with Client(stack.url, attempts=1) as once, Client(stack.url, backoff_s=0.01, backoff_max_s=0.6) as patient:
        first = once.open_stream("one")
        with pytest.raises(Unreachable) as capped:  # one attempt: the 429 comes back as Unreachable
            once.open_stream("two")
        assert "HTTP 429" in str(capped.value) and "ALVA_MAX_OPEN_STREAMS" in str(capped.value)
        assert capped.value.retry_after is not None and capped.value.retry_after >= 1
        once.append_steps(first["id"], make_frames(2), ["MoveAhead"])
        threading.Timer(0.3, lambda: once.close_stream(first["id"])).start()  # frees the slot while `patient` waits
        started = time.monotonic()
        second = patient.open_stream("two")
        assert second["id"] != first["id"] and patient.counts["retries"] >= 1
        assert time.monotonic() - started >= 0.6 * 0.9  # waited Retry-After (capped at backoff_max_s), not ~0.01 s


class _Scripted(BaseHTTPRequestHandler):
    """Answers POST /assess from `script` (status, Retry-After) then 202; records when each came."""

    script: list = []
    seen: list = []

    def log_message(self, *args):
        pass

    def do_POST(self):
        self.rfile.read(int(self.headers.get("content-length", 0)))
        type(self).seen.append((time.monotonic(), self.headers.get("idempotency-key")))
        status, retry_after = type(self).script.pop(0) if type(self).script else (202, None)
        body = json.dumps(
            {"detail": "busy"} if status != 202 else {"id": "a" * 32, "num_frames": 2, "num_segments": 1}
        ).encode()
        self.send_response(status)
        if retry_after is not None:
            self.send_header("Retry-After", str(retry_after))
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture
def scripted():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Scripted)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    _Scripted.script, _Scripted.seen = [], []
    yield f"http://127.0.0.1:{server.server_address[1]}", _Scripted
    server.shutdown()
    server.server_close()
    thread.join(5)


def test_backoff_honours_retry_after_on_503_and_429_and_is_bounded(scripted):
    url, handler = scripted
    handler.script = [(503, 0.5), (429, 0.5)]
    npz = write_npz(make_frames(2), ["MoveAhead"], "go")
    with Client(url, backoff_s=0.01, backoff_max_s=5) as alva:
        assert alva.submit(npz)["id"] == "a" * 32
    times = [t for t, _ in handler.seen]
    assert len(times) == 3 and len({k for _, k in handler.seen}) == 1  # one Idempotency-Key for every retry
    assert all(b - a >= 0.45 for a, b in zip(times, times[1:], strict=False))  # Retry-After, not the 0.01 s back-off

    handler.seen, handler.script = [], [(503, None)] * 10
    with Client(url, attempts=3, backoff_s=0.01) as alva, pytest.raises(Unreachable) as gone:
        alva.submit(npz)
    assert len(handler.seen) == 3 and "after 3 attempt(s)" in str(gone.value) and "HTTP 503" in str(gone.value)

    handler.seen, handler.script = [], [(503, 30)] * 10
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    started = time.monotonic()
    with Client(url, backoff_max_s=60, stop=stop) as alva, pytest.raises(Unreachable, match="stopped"):
        alva.submit(npz)
    assert time.monotonic() - started < 5 and len(handler.seen) == 1  # the stop event ends the back-off


def test_unreachable_wait_timeout_and_bad_input(scripted):
    url, _ = scripted
    with (
        Client("http://127.0.0.1:9", attempts=2, backoff_s=0.01) as alva,
        pytest.raises(Unreachable, match="cannot be reached"),
    ):
        alva.get("x")
    with Client(url, attempts=1) as alva:
        with pytest.raises(BadInput, match="exactly one"):
            alva.submit()
        with pytest.raises(BadInput, match="actions"):
            alva.submit(frames=make_frames(3), instruction="go")
        with pytest.raises(BadInput, match=r"\[T\+1,H,W,3\]"):
            alva.submit(frames=make_frames(3), actions=["MoveAhead"])
        with pytest.raises(WaitTimeout):  # the scripted server answers no GET: an empty wait ends at its deadline
            alva.wait("x", timeout_s=0.3, poll_s=0.1)


def test_the_url_comes_from_alva_url_and_the_old_name_warns(monkeypatch):
    monkeypatch.delenv("ALVA_URL", raising=False)
    monkeypatch.delenv("ALVA_SERVICE_URL", raising=False)
    assert default_url() == "http://127.0.0.1:8000"
    monkeypatch.setenv("ALVA_SERVICE_URL", "http://127.0.0.1:8100")
    with pytest.warns(DeprecationWarning, match="ALVA_URL"):
        assert default_url() == "http://127.0.0.1:8100"
    monkeypatch.setenv("ALVA_URL", "http://127.0.0.1:8200/")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Client().url == "http://127.0.0.1:8200"


def test_alva_assess_reads_the_old_url_variable_with_a_warning(tmp_path):
    import os
    import subprocess
    import sys

    from alva.redis_server import free_port

    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    env["ALVA_SERVICE_URL"] = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    run = subprocess.run(
        [sys.executable, "-m", "alva", "assess", str(EXAMPLES / "pickup_ball.npz")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert run.returncode == 6, run.stderr
    assert "ALVA_SERVICE_URL is deprecated; set ALVA_URL instead" in run.stderr
    assert env["ALVA_SERVICE_URL"] in run.stderr and "cannot be reached" in run.stderr

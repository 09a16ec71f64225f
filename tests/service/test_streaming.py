"""Streaming assessments: open, append steps, close; the same result as a one-shot upload, with
segments summarised before the episode ends."""

import json
import time

import pytest
from support import action_names, make_frames, npz_bytes, png_bytes


def stream(client, frames, actions, instruction="pick up the ball", options=None, step=1):
    """Stream an episode: I_0 first, then `step` (action, frame) pairs per append."""
    body = {"instruction": instruction} | ({"options": options} if options else {})
    r = client.post("/assess/stream", json=body)
    assert r.status_code == 201, r.text
    aid = r.json()["id"]
    assert r.headers["location"] == f"/assess/{aid}" and r.json()["status"] == "open"
    r = client.post(f"/assess/{aid}/steps", files=[("frames", ("0.png", png_bytes(frames[0]), "image/png"))])
    assert r.status_code == 200, r.text
    for t in range(0, len(actions), step):
        chunk = range(t, min(t + step, len(actions)))
        files = [("frames", (f"{i + 1}.png", png_bytes(frames[i + 1]), "image/png")) for i in chunk]
        r = client.post(f"/assess/{aid}/steps", files=files, data={"actions": json.dumps([actions[i] for i in chunk])})
        assert r.status_code == 200, r.text
    return aid


def final(client, aid):
    return client.get(f"/assess/{aid}", params={"wait": 60}).json()


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=3)


def test_stream_gives_the_same_result_as_one_shot(stack, fake_vlm):
    frames, actions = make_frames(51), action_names(50)
    options = {"cache": False}
    with stack.client() as client:
        files = [
            ("frames", (f"{i}.png", png_bytes(f), "image/png")) for i, f in enumerate(frames)
        ]  # the bytes streamed below
        form = {"instruction": "pick up the ball", "actions": json.dumps(actions), "options": json.dumps(options)}
        r = client.post("/assess", files=files, data=form)
        whole = final(client, r.json()["id"])
        whole_calls = {(c.prompt, c.images[0]) for c in fake_vlm.stage_calls(1)}
        whole_stage2 = fake_vlm.stage_calls(2)[0].prompt
        fake_vlm.reset()
        aid = stream(client, frames, actions, options=options, step=3)
        closed = client.post(f"/assess/{aid}/close")
        assert closed.status_code == 202 and closed.json() | {"id": None} == {
            "id": None,
            "status": "running",
            "num_frames": 51,
            "num_actions": 50,
            "num_segments": 6,
        }
        streamed = final(client, aid)
    assert streamed["status"] == whole["status"] == "done"
    for key in ("score", "num_frames", "num_actions", "options", "prompt_version"):
        assert streamed[key] == whole[key], key
    strip = lambda segs: [{k: v for k, v in s.items() if k != "latency_s"} for s in segs]  # noqa: E731
    assert strip(streamed["segments"]) == strip(whole["segments"])
    # the VLM was sent exactly the same prompts and composite images
    assert {(c.prompt, c.images[0]) for c in fake_vlm.stage_calls(1)} == whole_calls
    assert fake_vlm.stage_calls(2)[0].prompt == whole_stage2


def test_segments_start_before_the_close(stack, fake_vlm):
    fake_vlm.stage1_latency_s = 0.3
    frames, actions = make_frames(31), action_names(30)
    with stack.client() as client:
        aid = stream(client, frames, actions, step=10)
        time.sleep(1.0)
        state = client.get(f"/assess/{aid}").json()
        closed_at = time.monotonic()
        assert client.post(f"/assess/{aid}/close").status_code == 202
        result = final(client, aid)
    assert state["status"] == "open" and [s["status"] for s in state["segments"]] == ["done"] * 3
    assert result["status"] == "done" and len(result["segments"]) == 4
    started = sorted(c.started for c in fake_vlm.stage_calls(1))
    assert sum(t < closed_at for t in started) == 3  # segments 0-2 ran during the episode, the last after


def test_stream_errors(stack, fake_vlm):
    frames = make_frames(4)
    with stack.client() as client:
        assert (
            client.post(
                f"/assess/{'0' * 32}/steps", files=[("frames", ("0.png", png_bytes(frames[0]), "image/png"))]
            ).status_code
            == 404
        )
        assert client.post("/assess/stream", json={"instruction": ""}).status_code == 422
        assert (
            client.post("/assess/stream", json={"instruction": "x", "options": {"segment_length": 1}}).status_code
            == 422
        )
        aid = client.post("/assess/stream", json={"instruction": "go"}).json()["id"]
        r = client.post(f"/assess/{aid}/close")
        assert r.status_code == 422 and "at least 2 frames" in r.json()["detail"]
        two = [("frames", (f"{i}.png", png_bytes(frames[i]), "image/png")) for i in range(2)]
        r = client.post(f"/assess/{aid}/steps", files=two, data={"actions": "[]"})
        assert r.status_code == 422 and "one frame more than actions" in r.json()["detail"]
        assert client.post(f"/assess/{aid}/steps", files=two, data={"actions": '["MoveAhead"]'}).status_code == 200
        big = make_frames(1, size=(32, 32))[0]
        r = client.post(
            f"/assess/{aid}/steps",
            files=[("frames", ("2.png", png_bytes(big), "image/png"))],
            data={"actions": '["MoveAhead"]'},
        )
        assert r.status_code == 422 and "32x32" in r.json()["detail"]
        r = client.post(f"/assess/{aid}/steps", files=[("frames", ("2.png", png_bytes(frames[2]), "image/png"))])
        assert r.status_code == 422 and "as many frames as actions" in r.json()["detail"]
        assert client.post(f"/assess/{aid}/close").status_code == 202
        r = client.post(
            f"/assess/{aid}/steps",
            files=[("frames", ("2.png", png_bytes(frames[2]), "image/png"))],
            data={"actions": '["MoveAhead"]'},
        )
        assert r.status_code == 409 and "closed" in r.json()["detail"]
        assert client.post(f"/assess/{aid}/close").status_code == 409
        assert final(client, aid)["status"] == "done"
        whole = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(frames, action_names(3)))}).json()["id"]
        assert client.post(f"/assess/{whole}/close").status_code == 409

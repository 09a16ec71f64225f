"""End to end: uvicorn API + RQ worker processes + Redis + the fake VLM over HTTP.

Checks what the VLM was sent in each stage, every final status, the three upload forms,
?wait=, the composite images, concurrency across workers, /readyz and /metrics.
"""

import base64
import json
import re
import tempfile
import time

import cv2
import numpy as np
import pytest
from support import action_names, make_frames, npz_bytes, png_bytes

from worker.composite import band_height


def post_npz(client, frames, actions, instruction="pick up the ball, then open the door", options=None):
    data = {"options": json.dumps(options)} if options else {}
    r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(frames, actions, instruction))}, data=data)
    assert r.status_code == 202, r.text
    return r


def result_of(client, aid, wait=30):
    r = client.get(f"/assess/{aid}", params={"wait": wait})
    assert r.status_code == 200
    return r.json()


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=2)


def test_fifty_actions_done_with_what_the_vlm_was_sent(stack, fake_vlm):
    actions = action_names(50)
    with stack.client() as client:
        r = post_npz(client, make_frames(51), actions, options={"metadata": {"episode": 7}})
        accepted = r.json()
        assert accepted | {"id": None} == {
            "id": None,
            "status": "queued",
            "num_frames": 51,
            "num_actions": 50,
            "num_segments": 6,
        }
        assert r.headers["location"] == f"/assess/{accepted['id']}"
        result = result_of(client, accepted["id"])
    assert result["status"] == "done" and result["score"] == 3
    assert [(s["frame_start"], s["frame_end"]) for s in result["segments"]] == [
        (0, 9),
        (9, 18),
        (18, 27),
        (27, 36),
        (36, 45),
        (45, 50),
    ]
    assert all(s["status"] == "done" and s["latency_s"] is not None for s in result["segments"])
    assert [s["summary"] for s in result["segments"]] == [
        "SUMMARY[0-9]",
        "SUMMARY[9-18]",
        "SUMMARY[18-27]",
        "SUMMARY[27-36]",
        "SUMMARY[36-45]",
        "SUMMARY[45-50]",
    ]
    assert result["stage2"]["response"] == "3" and result["error"] is None
    assert result["provider"] == "openai" and result["model"] == "fake-vlm" and len(result["prompt_version"]) == 12
    assert result["metadata"] == {"episode": 7}
    assert result["options"] == {
        "segment_length": 10,
        "use_actions": True,
        "use_timesteps": True,
        "scene": "household",
        "cache": True,
        "mode": "two-stage",
        "prompt_variant": "paper",
        "frame_selection": "all",
        "samples": 1,
        "distribution": False,
        "progress": False,
        "explain": False,
        "influence": False,
    }
    assert result["finished_at"] >= result["created_at"]

    stage1 = sorted(fake_vlm.stage_calls(1), key=lambda c: int(re.search(r"timesteps (\d+)", c.prompt).group(1)))
    assert len(stage1) == 6
    for call, (start, end) in zip(stage1, [(0, 9), (9, 18), (18, 27), (27, 36), (36, 45), (45, 50)], strict=True):
        assert len(call.images) == 1 and call.images[0].startswith("data:image/jpeg;base64,")
        assert f"timesteps {start} to {end}" in call.prompt and "pick up the ball, then open the door" in call.prompt
        lines = re.findall(r"^- t=(\d+) -> t=(\d+): (\w+)$", call.prompt, flags=re.M)
        assert lines == [(str(t), str(t + 1), actions[t]) for t in range(start, end)]
    (stage2,) = fake_vlm.stage_calls(2)
    assert stage2.images == []
    positions = [
        stage2.prompt.index(f"SUMMARY[{a}-{b}]") for a, b in [(0, 9), (9, 18), (18, 27), (27, 36), (36, 45), (45, 50)]
    ]
    assert positions == sorted(positions)
    assert "pick up the ball, then open the door" in stage2.prompt


def test_composite_image_is_what_the_vlm_saw(stack, fake_vlm):
    with stack.client() as client:
        aid = post_npz(client, make_frames(12), action_names(11)).json()["id"]
        assert result_of(client, aid)["status"] == "done"
        image = client.get(f"/assess/{aid}/segments/1/image")
        assert image.status_code == 200 and image.headers["content-type"] == "image/jpeg"
        sent = {base64.b64decode(c.images[0].split(",", 1)[1]) for c in fake_vlm.stage_calls(1)}
        assert image.content in sent
        decoded = cv2.imdecode(np.frombuffer(image.content, np.uint8), cv2.IMREAD_COLOR)
        band = band_height(48)  # each frame's timestep label sits in a band above it, not on it
        assert decoded.shape == (2 * (band + 48) + 4, 2 * 64 + 4, 3)  # frames 9, 10, 11: a 2x2 grid, one tile empty
        assert client.get(f"/assess/{aid}/segments/2/image").status_code == 404


def test_invalid_stage2_answer_is_kept_raw_and_never_a_score(stack, fake_vlm):
    fake_vlm.stage2_reply = "Score: 3"
    with stack.client() as client:
        result = result_of(client, post_npz(client, make_frames(5), action_names(4)).json()["id"])
    assert result["status"] == "invalid" and result["score"] is None
    assert result["stage2"]["response"] == "Score: 3" and "invalid evaluator output" in result["error"]


def test_vlm_that_keeps_failing_ends_failed_with_the_reason(stack, fake_vlm):
    fake_vlm.fail_next(100, status=500, stage=1)
    with stack.client() as client:
        result = result_of(client, post_npz(client, make_frames(12), action_names(11)).json()["id"])
    assert result["status"] == "failed" and result["score"] is None
    assert "Stage 1 failed" in result["error"] and "HTTP 500" in result["error"]
    assert {s["status"] for s in result["segments"]} == {"failed"}
    assert not fake_vlm.stage_calls(2)


def test_stage2_failure_ends_failed(stack, fake_vlm):
    fake_vlm.fail_next(100, status=503, stage=2)
    with stack.client() as client:
        result = result_of(client, post_npz(client, make_frames(3), action_names(2)).json()["id"])
    assert result["status"] == "failed" and "Stage 2 failed" in result["error"] and "HTTP 503" in result["error"]
    assert [s["status"] for s in result["segments"]] == ["done"]


def test_transient_errors_are_survived(stack, fake_vlm):
    fake_vlm.fail_next(1, status=429, retry_after="0.1", stage=1)
    fake_vlm.fail_next(1, status=502, stage=2)
    with stack.client() as client:
        result = result_of(client, post_npz(client, make_frames(3), action_names(2)).json()["id"])
    assert result["status"] == "done" and result["score"] == 3


def test_ablations_change_what_the_vlm_is_sent(stack, fake_vlm):
    with stack.client() as client:
        full = result_of(client, post_npz(client, make_frames(4), action_names(3)).json()["id"])
        full_call = fake_vlm.stage_calls(1)[-1]
        bare = result_of(
            client,
            post_npz(
                client, make_frames(4), action_names(3), options={"use_actions": False, "use_timesteps": False}
            ).json()["id"],
        )
        bare_call = fake_vlm.stage_calls(1)[-1]
        full_img = client.get(f"/assess/{full['id']}/segments/0/image").content
        bare_img = client.get(f"/assess/{bare['id']}/segments/0/image").content
    assert bare["options"] == {
        "segment_length": 10,
        "use_actions": False,
        "use_timesteps": False,
        "scene": "household",
        "cache": True,
        "mode": "two-stage",
        "prompt_variant": "paper",
        "frame_selection": "all",
        "samples": 1,
        "distribution": False,
        "progress": False,
        "explain": False,
        "influence": False,
    }
    assert "MoveAhead" in full_call.prompt and "MoveAhead" not in bare_call.prompt
    assert "labelled with its timestep" in full_call.prompt and "t=" not in bare_call.prompt
    a = cv2.imdecode(np.frombuffer(full_img, np.uint8), cv2.IMREAD_COLOR).astype(int)
    b = cv2.imdecode(np.frombuffer(bare_img, np.uint8), cv2.IMREAD_COLOR).astype(int)
    band = band_height(48)  # the labels sit in a band above each tile (a 2x2 grid here), never on it
    assert a.shape == (b.shape[0] + 2 * band, b.shape[1], 3)
    assert (a[:band, :64] < 128).any() and (a[:band, :64] > 200).mean() > 0.5  # dark text on white: a label
    assert np.abs(a[band : band + 48, :64] - b[:48, :64]).mean() < 3  # and the whole first tile, as without labels


def test_segment_length_option(stack, fake_vlm):
    with stack.client() as client:
        r = post_npz(client, make_frames(11), action_names(10), options={"segment_length": 4})
        assert r.json()["num_segments"] == 4
        result = result_of(client, r.json()["id"])
    assert [(s["frame_start"], s["frame_end"]) for s in result["segments"]] == [(0, 3), (3, 6), (6, 9), (9, 10)]


def test_frames_video_and_json_uploads(stack, fake_vlm):
    frames = make_frames(6)
    actions = json.dumps(action_names(5))
    with stack.client() as client:
        files = [("frames", (f"{i}.png", png_bytes(f), "image/png")) for i, f in enumerate(frames)]
        by_frames = client.post("/assess", files=files, data={"instruction": "go", "actions": actions})
        with tempfile.NamedTemporaryFile(suffix=".avi") as tmp:
            writer = cv2.VideoWriter(tmp.name, cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
            for f in frames:
                writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            writer.release()
            video = open(tmp.name, "rb").read()
        by_video = client.post(
            "/assess",
            files={"video": ("v.avi", video, "video/x-msvideo")},
            data={"instruction": "go", "actions": actions},
        )
        b64 = [base64.b64encode(png_bytes(f)).decode() for f in frames]
        by_json = client.post(
            "/assess",
            json={"instruction": "go", "actions": json.loads(actions), "frames": b64, "options": {"segment_length": 3}},
        )
        for r in (by_frames, by_video, by_json):
            assert r.status_code == 202, r.text
            assert r.json()["num_frames"] == 6
            assert result_of(client, r.json()["id"])["status"] == "done"
        assert by_json.json()["num_segments"] == 3


def test_wait_returns_when_done_and_zero_wait_returns_at_once(stack, fake_vlm):
    fake_vlm.stage1_latency_s = 1.0
    with stack.client() as client:
        aid = post_npz(client, make_frames(3), action_names(2)).json()["id"]
        began = time.monotonic()
        early = client.get(f"/assess/{aid}").json()
        assert time.monotonic() - began < 0.5 and early["status"] in ("queued", "running") and early["score"] is None
        result = result_of(client, aid, wait=20)
        elapsed = time.monotonic() - began
    assert result["status"] == "done" and 1.0 <= elapsed < 3.0


def test_segments_run_concurrently_on_several_workers(alva_stack, fake_vlm):
    stack = alva_stack(workers=3)
    fake_vlm.stage1_latency_s = 1.0
    with stack.client() as client:
        result = result_of(client, post_npz(client, make_frames(28), action_names(27)).json()["id"])
    assert result["status"] == "done" and len(result["segments"]) == 3
    calls = fake_vlm.stage_calls(1)
    assert len(calls) == 3
    overlap = min(c.ended for c in calls) - max(c.started for c in calls)
    assert overlap > 0.5, "the three segments did not run at the same time"


def test_readyz_and_metrics(alva_stack, fake_vlm, redis_url):
    api_only = alva_stack(workers=0)
    with api_only.client() as client:
        r = client.get("/readyz")
        assert r.status_code == 503 and "no worker" in r.json()["detail"]
    stack = alva_stack(workers=1)
    with stack.client() as client:
        assert client.get("/readyz").json() == {"status": "ready", "workers": 1, "vlm": ["openai:fake-vlm"]}

        def metric(text, name):
            found = re.search(rf"^{re.escape(name)} (\S+)$", text, flags=re.M)
            return float(found.group(1)) if found else None

        before = client.get("/metrics").text
        assert metric(before, "alva_workers") == 1
        aid = post_npz(client, make_frames(3), action_names(2)).json()["id"]
        assert result_of(client, aid)["status"] == "done"
        after = client.get("/metrics").text
    assert (
        metric(after, "alva_assessments_accepted_total") == (metric(before, "alva_assessments_accepted_total") or 0) + 1
    )
    assert metric(after, 'alva_assessments_final_total{status="done"}') >= 1
    assert metric(after, 'alva_queue_depth{stage="stage1"}') == 0
    assert 'alva_http_requests_total{method="POST",route="/assess",status="202"}' in after


def test_api_key_is_required_when_set(alva_stack, fake_vlm):
    stack = alva_stack(workers=1, env={"ALVA_API_KEY": "s3cret"})
    with stack.client() as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz").status_code == 401
        r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(2), ["MoveAhead"]))})
        assert r.status_code == 401 and "Authorization: Bearer" in r.json()["detail"]
        wrong = {"Authorization": "Bearer nope"}
        assert client.get("/metrics", headers=wrong).status_code == 401
        right = {"Authorization": "Bearer s3cret"}
        r = client.post(
            "/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(2), ["MoveAhead"]))}, headers=right
        )
        assert r.status_code == 202
        assert client.get(f"/assess/{r.json()['id']}", params={"wait": 20}, headers=right).json()["status"] == "done"


def test_redis_down_gives_503_and_nothing_is_half_written(alva_stack, fake_vlm, tmp_path):
    from redis import Redis

    from alva.redis_server import EmbeddedRedis

    own = EmbeddedRedis(tmp_path / "r", persist=False).start()
    try:
        stack = alva_stack(workers=0, env={"ALVA_REDIS_URL": own.url})
        with stack.client() as client:
            own.stop()
            r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(2), ["MoveAhead"]))})
            assert r.status_code == 503 and "Redis" in r.json()["detail"]
            assert client.get("/assess/" + "0" * 32).status_code == 503
            own = EmbeddedRedis(tmp_path / "r", port=own.port, persist=False).start()
            assert Redis.from_url(own.url).dbsize() == 0
            r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(2), ["MoveAhead"]))})
            assert r.status_code == 202
            assert client.get(f"/assess/{r.json()['id']}").json()["status"] == "queued"
    finally:
        own.stop()

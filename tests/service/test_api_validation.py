"""Bad input gets a clear 4xx naming the field and the fix, and leaves nothing behind in Redis.

The API runs under uvicorn on a loopback port against a real Redis; no worker is needed to
check what is refused (a worker would only take what is accepted).
"""

import base64
import io
import json
import zipfile

import numpy as np
import pytest
from PIL import Image
from support import action_names, make_frames, npz_bytes, png_bytes

LIMITS = {"ALVA_MAX_UPLOAD_BYTES": str(3 * 1024 * 1024), "ALVA_MAX_FRAMES": "40", "ALVA_MAX_INSTRUCTION_CHARS": "100"}


@pytest.fixture(scope="module")
def api(redis_url, fake_vlm_server, tmp_path_factory):
    # Module-scoped: one API process for every case here (alva_stack is per test).
    import sys

    import httpx
    from support import Stack, base_env, wait_until

    from alva.processes import Supervisor
    from alva.redis_server import free_port

    env = base_env(redis_url, fake_vlm_server) | LIMITS
    port = free_port()
    supervisor = Supervisor(grace_s=10)
    supervisor.start("api", [sys.executable, "-m", "alva", "serve", "--port", str(port), "--log-level", "warning"], env)
    stack = Stack(f"http://127.0.0.1:{port}", env["ALVA_KEY_PREFIX"], env, supervisor)

    def up():
        try:
            return httpx.get(stack.url + "/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_until(up, 30, 0.1, "the API")
    yield stack
    supervisor.stop()


@pytest.fixture
def client(api):
    with api.client() as c:
        yield c


def frame_files(frames):
    return [("frames", (f"{i:03d}.png", png_bytes(f), "image/png")) for i, f in enumerate(frames)]


def post_frames(client, frames, actions, instruction="pick up the ball", options=None, extra=None):
    data = {"instruction": instruction, "actions": actions if isinstance(actions, str) else json.dumps(actions)}
    if options is not None:
        data["options"] = options if isinstance(options, str) else json.dumps(options)
    data.update(extra or {})
    return client.post("/assess", files=frame_files(frames), data=data)


def refused(response, status, *words):
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, str)
    for word in words:
        assert word in detail, detail
    return detail


def test_counts_must_fit(client):
    refused(post_frames(client, make_frames(4), action_names(4)), 422, "4 frames for 4 actions", "T+1")


def test_undecodable_and_empty_frames(client):
    files = frame_files(make_frames(2)) + [("frames", ("2.png", b"definitely not an image", "image/png"))]
    r = client.post("/assess", files=files, data={"instruction": "x", "actions": json.dumps(action_names(2))})
    refused(r, 422, "frames[2]", "PNG or JPEG")
    files = frame_files(make_frames(1)) + [("frames", ("1.png", b"", "image/png"))]
    r = client.post("/assess", files=files, data={"instruction": "x", "actions": '["MoveAhead"]'})
    refused(r, 422, "frames[1]", "empty")


def test_truncated_png(client):
    good = png_bytes(make_frames(1)[0])
    files = frame_files(make_frames(1)) + [("frames", ("1.png", good[: len(good) // 2], "image/png"))]
    r = client.post("/assess", files=files, data={"instruction": "x", "actions": '["MoveAhead"]'})
    refused(r, 422, "frames[1]", "truncated")


def test_frames_of_different_sizes(client):
    frames = list(make_frames(2)) + [make_frames(1, size=(32, 32))[0]]
    refused(post_frames(client, frames, action_names(2)), 422, "frames[2]", "32x32", "one size")


@pytest.mark.parametrize(
    "instruction, words",
    [
        ("", ["instruction", "empty"]),
        ("   ", ["instruction", "empty"]),
        ("x" * 101, ["instruction", "101 characters", "100"]),
    ],
)
def test_instruction_empty_or_too_long(client, instruction, words):
    refused(post_frames(client, make_frames(2), ["MoveAhead"], instruction=instruction), 422, *words)


@pytest.mark.parametrize(
    "actions, words",
    [
        ("MoveAhead", ["actions", "not valid JSON"]),
        ('{"a": 1}', ["actions", "JSON array"]),
        ("[]", ["actions", "non-empty"]),
        ("[1]", ["actions[0]", "string"]),
        ('["MoveAhead", ""]', ["actions[1]"]),
    ],
)
def test_actions_must_be_a_json_list_of_strings(client, actions, words):
    refused(post_frames(client, make_frames(2), actions), 422, *words)


def test_exactly_one_frame_source(client):
    r = client.post(
        "/assess", data={"instruction": "x", "actions": '["MoveAhead"]'}, files=[("unused", ("a", b"", "text/plain"))]
    )
    refused(r, 422, "unknown form field")
    r = client.post(
        "/assess",
        files=[("video", ("v.mp4", b"x", "video/mp4"))] + frame_files(make_frames(2)),
        data={"instruction": "x", "actions": '["MoveAhead"]'},
    )
    refused(r, 422, "frames and video", "exactly one of")
    r = client.post("/assess", data={"instruction": "x", "actions": '["MoveAhead"]'}, files=[("options", (None, "{}"))])
    refused(r, 422, "none given", "exactly one of")
    r = client.post(
        "/assess",
        data={"instruction": "x", "actions": '["MoveAhead"]', "frames": "0.png"},
        files=[("options", (None, "{}"))],
    )
    refused(r, 422, "frames", "file part")
    r = client.post(
        "/assess",
        files=[
            ("trajectory", ("a.npz", npz_bytes(make_frames(2), ["MoveAhead"]), "application/octet-stream")),
            ("trajectory", ("b.npz", b"x", "application/octet-stream")),
        ],
    )
    refused(r, 422, "trajectory", "2 files")


@pytest.mark.parametrize(
    "options, words",
    [
        ({"segment_lenght": 5}, ["options.segment_lenght", "unknown option"]),
        ({"segment_length": 1}, ["options.segment_length", "out of range", "2 to 64"]),
        ({"segment_length": 65}, ["options.segment_length", "2 to 64"]),
        ({"segment_length": "ten"}, ["options.segment_length"]),
        ({"use_actions": "perhaps"}, ["options.use_actions"]),
        ({"mode": "one-stage", "samples": 3, "explain": True}, ["options", "one-stage", "samples, explain"]),
        ({"prompt_variant": "poetic"}, ["options.prompt_variant", "paper"]),
        ("[1, 2]", ["options", "JSON object"]),
        ("{", ["options", "not valid JSON"]),
    ],
)
def test_bad_options(client, options, words):
    refused(post_frames(client, make_frames(2), ["MoveAhead"], options=options), 422, *words)


def test_upload_over_the_size_limit(client):
    noise = np.random.default_rng(1).integers(0, 255, (2, 1000, 1000, 3), dtype=np.uint8)
    refused(post_frames(client, noise, ["MoveAhead"]), 413, "ALVA_MAX_UPLOAD_BYTES")


def test_more_frames_than_the_limit(client):
    refused(post_frames(client, make_frames(41, size=(16, 16)), action_names(40)), 413, "frames", "40")
    npz = npz_bytes(make_frames(41, size=(16, 16)), action_names(40))
    refused(client.post("/assess", files={"trajectory": ("t.npz", npz)}), 413, "trajectory.frames", "40")


def test_decompression_bomb(client):
    buf = io.BytesIO()
    Image.new("RGB", (5000, 4000)).save(buf, format="PNG")  # 20 Mpx, about 60 kB on the wire
    files = [("frames", ("0.png", buf.getvalue(), "image/png"))] * 2
    refused(
        client.post("/assess", files=files, data={"instruction": "x", "actions": '["MoveAhead"]'}),
        413,
        "frames[0]",
        "pixels",
    )


def test_unsupported_media_types(client):
    refused(
        client.post("/assess", content=b"hello", headers={"content-type": "text/plain"}),
        415,
        "multipart/form-data or application/json",
    )
    gif = io.BytesIO()
    Image.new("RGB", (8, 8)).save(gif, format="GIF")
    files = [("frames", ("0.gif", gif.getvalue(), "image/gif"))] * 2
    refused(
        client.post("/assess", files=files, data={"instruction": "x", "actions": '["MoveAhead"]'}),
        415,
        "GIF",
        "PNG or JPEG",
    )


def test_npz_never_unpickles_and_checks_dtypes(client):
    buf = io.BytesIO()
    np.savez(buf, frames=make_frames(2), actions=np.array(["MoveAhead"], dtype=object))
    refused(client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())}), 422, "trajectory", "never objects")
    buf = io.BytesIO()
    np.savez(buf, frames=make_frames(2).astype(np.float32), actions=np.array(["MoveAhead"]))
    refused(client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())}), 422, "trajectory.frames", "uint8")
    buf = io.BytesIO()
    np.savez(buf, frames=make_frames(2))
    refused(client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())}), 422, "'actions'")
    refused(client.post("/assess", files={"trajectory": ("t.npz", b"PK\x03\x04 broken")}), 422, "not a .npz")


def test_npz_zip_bomb_is_refused_before_loading(client):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        big = 40 * 4096 * 4096 * 3 + 65 * 1024 * 1024
        with z.open("frames.npy", "w", force_zip64=True) as f:
            chunk = bytes(16 * 1024 * 1024)
            for _ in range(big // len(chunk) + 1):
                f.write(chunk)
    assert len(buf.getvalue()) < 3 * 1024 * 1024
    refused(client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())}), 413, "unpacks to over")


def test_json_body_errors(client):
    refused(
        client.post("/assess", content=b"{not json", headers={"content-type": "application/json"}),
        422,
        "body",
        "not valid JSON",
    )
    deep = b"[" * 100000 + b"]" * 100000
    refused(client.post("/assess", content=deep, headers={"content-type": "application/json"}), 422, "body")
    frames = [base64.b64encode(png_bytes(f)).decode() for f in make_frames(2)]
    refused(
        client.post("/assess", json={"instruction": "x", "actions": ["MoveAhead"], "frames": frames, "extra": 1}),
        422,
        "unknown field",
        "extra",
    )
    refused(
        client.post("/assess", json={"instruction": "x", "actions": ["MoveAhead"], "frames": ["%%%", frames[1]]}),
        422,
        "frames[0]",
        "base64",
    )
    refused(
        client.post("/assess", json={"instruction": "x", "actions": ["MoveAhead"], "frames": frames[:1]}),
        422,
        "1 frames for 1 actions",
    )


def test_unknown_ids_are_404(client):
    refused(client.get("/assess/" + "0" * 32), 404, "no assessment")
    refused(client.get("/assess/../../etc"), 404)
    refused(client.get(f"/assess/{'0' * 32}/segments/0/image"), 404, "no assessment")


def test_rejections_leave_nothing_behind(client, api, redis_url):
    # Every case above ran against this API and its key prefix: none left a key.
    refused(post_frames(client, make_frames(3), action_names(1)), 422)
    assert api.redis_keys(redis_url) == []

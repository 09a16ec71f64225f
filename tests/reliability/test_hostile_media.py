"""Hostile media (issue 14, rows 1, 8, 9 and 10), sent as the attacker sent them, through the real
API (uvicorn) with Redis, RQ workers and the fake VLM.

- Row 1: playlists (ffconcat, HLS, the concat protocol) uploaded as `video` named a local video
  that FFmpeg's format probing then opened. Videos are now decoded from memory, only as MP4/MOV,
  Matroska/WebM or AVI recognised from their magic bytes: a playlist is refused (415) and the
  video it names is never decoded into anything the service stores or sends to the VLM.
- Row 8: a .npz whose .npy header claims 279 GiB: refused from the header (no MemoryError).
- Row 9: a process-wide decode budget (ALVA_MAX_DECODE_PIXELS, 503 + Retry-After beyond it),
  and the cheap checks (instruction, ...) before any frame is decoded.
- Row 10: a per-frame byte limit (ALVA_MAX_FRAME_BYTES); ancillary PNG chunks and JPEG APPn/COM
  segments are never stored, and what is accepted decodes in the worker.
"""

from __future__ import annotations

import io
import json
import struct
import tempfile
import threading
import zipfile
import zlib

import av
import cv2
import httpx
import numpy as np
import pytest
from redis import Redis
from relsupport import start_stack, statuses_in_redis, wait_final
from support import ROOT, action_names, make_frames, png_bytes, wait_until

from alva.store import FINAL_STATUSES, Keys
from alva.testing.trajectories import npy, npy_header, zero_bomb

SENTINEL = (ROOT / "examples" / "put_ball_next_to_box.mp4").read_bytes()  # 21 frames of 224 x 224
SENTINEL_FRAMES = 21
SMALL_FRAME_BYTES = 1024 * 1024
SMALL_DECODE_PIXELS = 100_000  # one 320 x 240 frame (76,800 pixels) fits, two do not


@pytest.fixture(scope="module")
def api_tmp(tmp_path_factory):
    """The API's TMPDIR, holding a real, decodable video that the playlists below name."""
    folder = tmp_path_factory.mktemp("api-tmp")
    (folder / "sentinel.mp4").write_bytes(SENTINEL)
    return folder


@pytest.fixture(scope="module")
def stack(redis_url, fake_vlm_server, api_tmp):
    """Default limits, one worker; the API's temporary folder is `api_tmp`."""
    s = start_stack(redis_url, fake_vlm_server, workers=1, env={"TMPDIR": str(api_tmp)})
    yield s
    s.supervisor.stop()


@pytest.fixture(scope="module")
def small_stack(redis_url, fake_vlm_server):
    """The API alone, with a 1 MiB frame limit and a decode budget of one 320 x 240 frame."""
    env = {"ALVA_MAX_FRAME_BYTES": str(SMALL_FRAME_BYTES), "ALVA_MAX_DECODE_PIXELS": str(SMALL_DECODE_PIXELS)}
    s = start_stack(redis_url, fake_vlm_server, workers=0, env=env)
    yield s
    s.supervisor.stop()


@pytest.fixture
def client(stack, fake_vlm):
    with stack.client() as c:
        yield c


def post_video(client, blob: bytes, num_actions: int, name: str = "v.mp4"):
    data = {
        "instruction": "put the ball next to the box",
        "actions": json.dumps(action_names(num_actions)),
        "options": '{"cache": false}',
    }
    return client.post("/assess", files={"video": (name, blob, "video/mp4")}, data=data)


def api_peak_rss(stack) -> int:
    """The API process's peak resident memory so far (VmHWM), in bytes."""
    (process,) = [p for name, p in stack.supervisor.children if name == "api"]
    for line in open(f"/proc/{process.pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM in /proc/<pid>/status")


# --- videos to accept ---------------------------------------------------------------------------


def avi_bytes(frames: np.ndarray) -> bytes:
    """MJPEG in AVI (what cv2.VideoWriter writes), RGB frames in."""
    h, w = frames.shape[1:3]
    with tempfile.TemporaryDirectory() as folder:
        path = f"{folder}/v.avi"
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5, (w, h))
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        return open(path, "rb").read()


def mkv_bytes(frames: np.ndarray, container: str = "matroska", codec: str = "mpeg4") -> bytes:
    """MPEG-4 part 2 in Matroska (or VP8 in WebM), written with PyAV."""
    buf = io.BytesIO()
    with av.open(buf, "w", format=container) as out:
        stream = out.add_stream(codec, rate=5)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        out.mux(stream.encode())
    return buf.getvalue()


def test_allowed_containers_decode_and_leave_no_temporary_file(client, api_tmp):
    """MP4, AVI, Matroska and WebM are decoded (frame counts as sent) and end `done`; a video over
    Starlette's 1 MB in-memory spool is too. Nothing is left in the API's TMPDIR: decoding reads
    from memory (the old code wrote every upload to a named *.video file, left behind on SIGKILL)."""
    frames = make_frames(6, size=(48, 64))
    noise = np.random.default_rng(0).integers(0, 255, (30, 240, 320, 3), dtype=np.uint8)
    big_avi = avi_bytes(noise)
    assert len(big_avi) > 1024 * 1024  # spooled to disk by Starlette's multipart parser
    cases = [
        ("MP4", SENTINEL, SENTINEL_FRAMES),
        ("AVI", avi_bytes(frames), 6),
        ("Matroska", mkv_bytes(frames), 6),
        ("WebM", mkv_bytes(frames, "webm", "libvpx"), 6),
        ("large AVI", big_avi, 30),
    ]
    for name, blob, count in cases:
        r = post_video(client, blob, count - 1)
        assert r.status_code == 202, (name, r.text)
        assert r.json()["num_frames"] == count, name
        assert wait_final(client, r.json()["id"], 60)["status"] == "done", name
    assert sorted(p.name for p in api_tmp.iterdir()) == ["sentinel.mp4"]


# --- row 1: playlists ------------------------------------------------------------------------

FFCONCAT = b"ffconcat version 1.0\nfile 'sentinel.mp4'\n"
HLS_HEADER = b"#EXTM3U\n#EXT-X-VERSION:3\n#EXT-X-TARGETDURATION:10\n#EXT-X-MEDIA-SEQUENCE:0\n#EXTINF:10.0,\n"


def playlists(api_tmp) -> dict[str, bytes]:
    absolute = str(api_tmp / "sentinel.mp4").encode()
    ftyp = struct.pack(">I", 20) + b"ftypisom" + b"\x00\x00\x02\x00" + b"isom"
    return {
        "ffconcat, relative": FFCONCAT,
        "ffconcat, absolute": b"ffconcat version 1.0\nfile '" + absolute + b"'\n",
        "ffconcat, file: URL": b"ffconcat version 1.0\nfile 'file:" + absolute + b"'\n",
        "HLS, relative": HLS_HEADER + b"sentinel.mp4\n#EXT-X-ENDLIST\n",
        "HLS, file:// URL": HLS_HEADER + b"file://" + absolute + b"\n#EXT-X-ENDLIST\n",
        "concat protocol": b"concat:sentinel.mp4|sentinel.mp4",
        "concat protocol, absolute": b"concat:" + absolute + b"|" + absolute,
        # A valid MP4 box first, a playlist after it: the MOV demuxer is forced, nothing is probed.
        "ffconcat behind an ftyp box": ftyp + FFCONCAT,
    }


def test_playlists_are_refused_and_what_they_name_is_never_decoded(client, stack, redis_url, fake_vlm, api_tmp):
    # The control: the file the playlists name is a real video whose 21 frames are accepted as
    # they stand (20 actions), so a playlist that reached it would have been accepted too.
    control = post_video(client, (api_tmp / "sentinel.mp4").read_bytes(), SENTINEL_FRAMES - 1)
    assert control.status_code == 202, control.text
    assert wait_final(client, control.json()["id"], 60)["status"] == "done"
    before = statuses_in_redis(redis_url, stack.prefix)
    calls_before = len(fake_vlm.requests)
    for name, blob in playlists(api_tmp).items():
        r = post_video(client, blob, SENTINEL_FRAMES - 1, name="v.m3u8")
        assert r.status_code in (415, 422), (name, r.status_code, r.text)
        detail = r.json()["detail"]
        if r.status_code == 415:
            assert all(word in detail for word in ("video", "MP4/MOV", "Matroska/WebM", "AVI")), detail
        else:
            assert "not a decodable MP4/MOV" in detail, detail
    # Nothing was stored: no new assessment, no frame in Redis, no VLM call.
    assert statuses_in_redis(redis_url, stack.prefix) == before
    assert len(fake_vlm.requests) == calls_before


def mp4_boxes(data: bytes):
    at = 0
    while at < len(data):
        size, kind = struct.unpack_from(">I4s", data, at)
        yield kind, data[at + 8 : at + size]
        at += size


def mp4_box(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(payload), kind) + payload


def mov_referencing(path: bytes) -> bytes:
    """The sentinel's `ftyp` and `moov` without its `mdat`, its data reference made a Mac alias
    record naming `path`: with FFmpeg's enable_drefs and use_absolute_path, its samples are read
    from that file (whose offsets match, being the sentinel itself)."""
    alias = (
        bytes(10)
        + b"\x00"
        + bytes(27)
        + bytes(12)
        + b"\x00"
        + bytes(63)
        + bytes(16)
        + struct.pack(">hh", 0, 0)
        + bytes(16)
    )
    alias += struct.pack(">hH", 2, len(path)) + path + b"\x00" * (len(path) % 2) + struct.pack(">hH", -1, 0)
    entry = mp4_box(b"alis", bytes(4) + alias)

    def rewrite(data: bytes) -> bytes:
        out = b""
        for kind, payload in mp4_boxes(data):
            if kind in (b"moov", b"trak", b"mdia", b"minf", b"dinf"):
                payload = rewrite(payload)
            elif kind == b"dref":
                payload = payload[:4] + struct.pack(">I", 1) + entry
            out += mp4_box(kind, payload)
        return out

    top = dict(mp4_boxes(SENTINEL))
    return mp4_box(b"ftyp", top[b"ftyp"]) + rewrite(mp4_box(b"moov", top[b"moov"]))


def test_mov_external_data_reference_is_never_followed(client, stack, redis_url, api_tmp):
    evil = mov_referencing(str(api_tmp / "sentinel.mp4").encode())
    # The attack is real: FFmpeg with external references on reads the sentinel's 21 frames.
    with av.open(
        io.BytesIO(evil), format="mov", container_options={"enable_drefs": "1", "use_absolute_path": "1"}
    ) as c:
        assert len(list(c.decode(video=0))) == SENTINEL_FRAMES
    before = statuses_in_redis(redis_url, stack.prefix)
    r = post_video(client, evil, SENTINEL_FRAMES - 1, name="v.mov")
    assert r.status_code == 422 and r.json()["detail"].startswith("video"), r.text
    assert statuses_in_redis(redis_url, stack.prefix) == before


# --- row 8: a .npy header that claims 279 GiB ---------------------------------------------------


def test_npy_header_claiming_279_gib_is_refused_from_the_header(client, stack):
    frames_shape = (1000, 10000, 10000, 3)  # 1000 frames of 100 Mpx x 3 bytes: 279 GiB of uint8
    assert np.prod(frames_shape, dtype=np.int64) / 2**30 > 279
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("frames.npy", npy_header(frames_shape))  # the header alone
        z.writestr("actions.npy", npy(np.array(["MoveAhead"])))
    assert len(buf.getvalue()) < 1000
    peak = api_peak_rss(stack)
    r = client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())}, data={"instruction": "x"})
    assert r.status_code in (413, 422), r.text
    assert "trajectory.frames" in r.json()["detail"]
    # A header within the limits (805 MB of frames) over a member that holds none of them:
    # refused from the header and the zip directory, before anything is allocated.
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("frames.npy", npy_header((16, 4096, 4096, 3)))
        z.writestr("actions.npy", npy(np.array(action_names(15))))
    r = client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())}, data={"instruction": "x"})
    assert r.status_code == 422 and "holds 0 bytes" in r.json()["detail"], r.text
    # Other huge headers: action names of 1 GB each, an instruction of 400 MB.
    for arrays in (
        {"actions.npy": npy_header((1,), "<U250000000")},
        {"actions.npy": npy(np.array(["MoveAhead"])), "instruction.npy": npy_header((), "<U100000000")},
    ):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr("frames.npy", npy(make_frames(2)))
            for member, data in arrays.items():
                z.writestr(member, data)
        r = client.post("/assess", files={"trajectory": ("t.npz", buf.getvalue())})
        assert r.status_code == 422 and "characters" in r.json()["detail"], r.text
    assert api_peak_rss(stack) - peak < 100 * 1024 * 1024


# --- row 9: the zero bomb without an instruction, and concurrent decodes -------------------------


BOMB = zero_bomb()


def test_the_zero_bomb_itself_is_a_valid_archive():
    """So that the refusals below are the service's, not a broken archive's."""
    with zipfile.ZipFile(io.BytesIO(BOMB)) as z:
        assert z.testzip() is None
        with z.open("frames.npy") as f:
            assert np.lib.format.read_magic(f) == (1, 0)
            assert np.lib.format.read_array_header_1_0(f)[0] == (16, 4096, 4096, 3)
    assert len(BOMB) < 1024 * 1024


def test_zero_bomb_without_instruction_is_refused_before_decoding(client, stack, small_stack):
    # Default limits: 422 naming the instruction, and the API's peak memory does not move (the
    # old code loaded the 805 MB of frames first, 1.1 GB in all).
    peak = api_peak_rss(stack)
    r = client.post("/assess", files={"trajectory": ("t.npz", BOMB)})
    assert r.status_code == 422 and r.json()["detail"].startswith("instruction"), r.text
    assert api_peak_rss(stack) - peak < 100 * 1024 * 1024
    # With a decode budget that no frame of it fits, the missing instruction is still what is
    # reported: it is checked before any decode is tried. The same bomb with an instruction
    # reaches the decode, which the budget refuses.
    with small_stack.client() as small:
        r = small.post("/assess", files={"trajectory": ("t.npz", BOMB)})
        assert r.status_code == 422 and r.json()["detail"].startswith("instruction"), r.text
        r = small.post("/assess", files={"trajectory": ("t.npz", BOMB)}, data={"instruction": "pick up the ball"})
        assert r.status_code == 413 and "ALVA_MAX_DECODE_PIXELS" in r.json()["detail"], r.text


def test_concurrent_uploads_beyond_the_decode_budget_get_503_with_retry_after(small_stack, redis_url):
    """Six concurrent AVIs of 300 frames of 320 x 240 against a budget of one such frame: some
    are refused with 503 + Retry-After (nothing stored), and at least one gets through; alone,
    one is accepted."""
    frames = np.random.default_rng(1).integers(0, 255, (300, 240, 320, 3), dtype=np.uint8)
    blob = avi_bytes(frames)
    barrier = threading.Barrier(6)
    responses: list[httpx.Response] = []

    def upload():
        with small_stack.client() as c:
            barrier.wait(10)
            responses.append(post_video(c, blob, 299, name="v.avi"))

    threads = [threading.Thread(target=upload) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(responses) == 6
    codes = sorted(r.status_code for r in responses)
    assert set(codes) <= {202, 503}, [r.text for r in responses]
    busy = [r for r in responses if r.status_code == 503]
    assert busy and 202 in codes, codes
    for r in busy:
        assert int(r.headers["Retry-After"]) >= 1
        assert "ALVA_MAX_DECODE_PIXELS" in r.json()["detail"] and "nothing was stored" in r.json()["detail"]
    assert len(statuses_in_redis(redis_url, small_stack.prefix)) == codes.count(202)
    with small_stack.client() as c:  # the budget was handed back: one upload alone goes through
        assert post_video(c, blob, 299, name="v.avi").status_code == 202


# --- row 10: large ancillary chunks ------------------------------------------------------------


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_with_chunk(kind: bytes, size: int, seed: int = 0) -> bytes:
    """A 64 x 48 PNG frame with a chunk of `size` bytes right after IHDR (before the pixels)."""
    png = png_bytes(make_frames(1, seed=seed)[0])
    ihdr_end = 8 + 25
    payload = b"comment\x00" + b"A" * (size - 8) if kind == b"tEXt" else bytes(size)
    return png[:ihdr_end] + png_chunk(kind, payload) + png[ihdr_end:]


def jpeg_with_segments(size: int) -> bytes:
    """A 64 x 48 JPEG frame with `size` bytes of COM and APP15 segments after SOI."""
    buf = io.BytesIO()
    from PIL import Image

    Image.fromarray(make_frames(1)[0]).save(buf, format="JPEG", quality=90)
    jpeg = buf.getvalue()
    segments = b""
    while len(segments) < size:
        marker = b"\xff\xfe" if len(segments) % 2 == 0 else b"\xff\xef"
        segments += marker + struct.pack(">H", 60002) + b"B" * 60000
    return jpeg[:2] + segments + jpeg[2:]


def post_frames(client, blobs, ctype="image/png"):
    files = [("frames", (f"{i}.png", blob, ctype)) for i, blob in enumerate(blobs)]
    data = {
        "instruction": "pick up the ball",
        "actions": json.dumps(action_names(len(blobs) - 1)),
        "options": '{"cache": false}',
    }
    return client.post("/assess", files=files, data=data)


@pytest.mark.parametrize("kind", [b"tEXt", b"prVt"])
def test_50_mb_chunk_is_over_the_default_frame_limit(client, kind):
    good = png_bytes(make_frames(1)[0])
    r = post_frames(client, [png_with_chunk(kind, 50_000_000), good])
    assert (
        r.status_code == 413 and "frames[0]" in r.json()["detail"] and "ALVA_MAX_FRAME_BYTES" in r.json()["detail"]
    ), r.text


def test_chunks_over_a_lowered_frame_limit(small_stack):
    with small_stack.client() as c:
        good = png_bytes(make_frames(1)[0])
        for blob, ctype in (
            (png_with_chunk(b"tEXt", 2_000_000), "image/png"),
            (png_with_chunk(b"prVt", 2_000_000), "image/png"),
            (jpeg_with_segments(2_000_000), "image/jpeg"),
        ):
            r = post_frames(c, [good, blob], ctype)
            assert (
                r.status_code == 413
                and "frames[1]" in r.json()["detail"]
                and str(SMALL_FRAME_BYTES) in r.json()["detail"]
            ), r.text


def test_ancillary_chunks_are_not_stored_and_the_frames_decode(client, stack, redis_url):
    """Under the limit, a 600 kB tEXt chunk, a 600 kB private chunk and 600 kB of JPEG COM/APP15
    segments are accepted, dropped before the frames are stored, and the worker decodes them."""
    frames = [png_with_chunk(b"tEXt", 600_000), png_with_chunk(b"prVt", 600_000, seed=1)]
    jpeg = jpeg_with_segments(600_000)
    redis = Redis.from_url(redis_url)
    keys = Keys(stack.prefix)
    for blobs, ctype in ((frames, "image/png"), ([jpeg, jpeg], "image/jpeg")):
        r = post_frames(client, blobs, ctype)
        assert r.status_code == 202, r.text
        aid = r.json()["id"]
        stored = redis.lrange(keys.frames(aid), 0, -1)
        assert len(stored) == 2
        for blob in stored:
            assert len(blob) < 20_000, len(blob)
            assert b"tEXt" not in blob and b"prVt" not in blob and b"BBBB" not in blob
            assert cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)
        assert wait_final(client, aid, 60)["status"] == "done"


def test_stream_appends_are_held_to_the_same_frame_rules(client, stack, redis_url):
    """POST /assess/{id}/steps reads its frames as POST /assess does: the 50 MB chunk is a 413,
    a 600 kB one is dropped before the frame is stored, and the stream ends `done`."""
    r = client.post("/assess/stream", json={"instruction": "pick up the ball", "options": {"cache": False}})
    assert r.status_code == 201, r.text
    aid = r.json()["id"]
    steps = f"/assess/{aid}/steps"
    r = client.post(steps, files=[("frames", ("0.png", png_with_chunk(b"tEXt", 50_000_000), "image/png"))])
    assert r.status_code == 413 and "ALVA_MAX_FRAME_BYTES" in r.json()["detail"], r.text
    r = client.post(steps, files=[("frames", ("0.png", png_with_chunk(b"prVt", 600_000), "image/png"))])
    assert r.status_code == 200, r.text
    r = client.post(
        steps,
        files=[("frames", ("1.png", png_with_chunk(b"tEXt", 600_000, seed=1), "image/png"))],
        data={"actions": '["MoveAhead"]'},
    )
    assert r.status_code == 200 and r.json()["num_frames"] == 2, r.text
    stored = Redis.from_url(redis_url).lrange(Keys(stack.prefix).frames(aid), 0, -1)
    assert len(stored) == 2 and all(len(b) < 20_000 and b"tEXt" not in b and b"prVt" not in b for b in stored)
    assert client.post(f"/assess/{aid}/close").status_code == 202
    assert wait_final(client, aid, 60)["status"] == "done"


def test_everything_accepted_here_ended_final(stack, redis_url):
    def all_final():
        records = statuses_in_redis(redis_url, stack.prefix)
        return records if all(status in FINAL_STATUSES for status in records.values()) else None

    assert wait_until(all_final, 30, what="every accepted upload to be final")

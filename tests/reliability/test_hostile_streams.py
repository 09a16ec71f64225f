"""Hostile streams, Redis records and comparisons (issue 14, rows 2, 3, 4 and 6, and two more):
each test sends the request that broke the service, through the real stack (uvicorn, Redis, RQ
workers, the fake VLM).

- a stream of 65 frames of 4096² over 5 appends: the pixel budget holds for the stream;
- 2,000 streams opened and never closed: a cap with 429 and Retry-After, and idle expiry;
- streams, uploads and a comparison run to the end: nothing they wrote is left without a TTL;
- `/compare` with metadata "\\ud800" or nested 300 deep: 422, not a 202 and then 500s;
- a retried POST with the same `Idempotency-Key`: the first answer again, nothing created twice;
- 1,001 files sent to `/steps`: 413 naming the limit, never the form parser's 400.
"""

from __future__ import annotations

import io
import json
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from PIL import Image
from redis import Redis
from support import action_names, make_frames, npz_bytes, png_bytes, wait_until

from alva.store import Keys

INSTRUCTION = "pick up the ball"


def _files(frames: list[bytes], start: int = 0) -> list:
    return [("frames", (f"{start + i}.png", data, "image/png")) for i, data in enumerate(frames)]


def _open(client, **headers) -> str:
    r = client.post("/assess/stream", json={"instruction": INSTRUCTION}, headers=headers)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _append(client, aid: str, frames: list[bytes], actions: list[str]):
    return client.post(f"/assess/{aid}/steps", files=_files(frames), data={"actions": json.dumps(actions)})


def _answer_comparisons_too(fake_vlm) -> None:
    """Stage 2 answers 3; a comparison (its prompt has two agents) answers A."""
    fake_vlm.stage2_reply = lambda body: "A" if "Agent B (" in json.dumps(body) else "3"


def _final(client, aid: str, path: str = "assess") -> dict:
    def done():
        body = client.get(f"/{path}/{aid}", params={"wait": 5}).json()
        return body if body["status"] in ("done", "invalid", "failed") else None

    return wait_until(done, 60, 0.05, f"{path} {aid} to be final")


@pytest.fixture
def api_only(alva_stack):
    """The API with the default limits and no workers: nothing is summarised, only stored."""
    return alva_stack(workers=0)


# --- row 2: the pixel budget of a stream ----------------------------------------------------------


def test_pixel_budget_holds_for_a_whole_stream(api_only, redis_url):
    """65 frames of 4096² (58 KB PNGs each) over 5 appends of 13: each append is under
    ALVA_MAX_TOTAL_PIXELS (2^28, i.e. 16 such frames), the stream is not. Also one frame per
    append: the 17th frame is refused, whatever the appends' sizes."""
    buf = io.BytesIO()
    Image.new("RGB", (4096, 4096), (30, 60, 90)).save(buf, format="PNG")
    big = buf.getvalue()
    assert len(big) < 100_000  # the hostile request: small files, huge frames
    limit = 2**28
    with api_only.client() as client:
        aid = _open(client)
        r = _append(client, aid, [big] * 13, action_names(12))
        assert r.status_code == 200, r.text
        for _ in range(4):
            r = _append(client, aid, [big] * 13, action_names(13))
            assert r.status_code == 413, r.text
            detail = r.json()["detail"]
            assert "ALVA_MAX_TOTAL_PIXELS" in detail and str(limit) in detail and f"{26 * 4096 * 4096} pixels" in detail
        state = client.get(f"/assess/{aid}").json()
        assert state["status"] == "open" and state["num_frames"] == 13  # the refused appends wrote nothing
        assert Redis.from_url(redis_url).llen(Keys(api_only.prefix).frames(aid)) == 13

        one_by_one = _open(client)
        assert _append(client, one_by_one, [big], []).status_code == 200
        codes = [_append(client, one_by_one, [big], ["MoveAhead"]).status_code for _ in range(16)]
        assert codes == [200] * 15 + [413]  # 16 frames fit in 2^28 pixels exactly, the 17th does not
        assert client.get(f"/assess/{one_by_one}").json()["num_frames"] == 16


# --- row 3: open streams are capped and expire when idle ------------------------------------------


def test_streams_never_closed_are_capped(alva_stack, redis_url):
    """2,000 streams opened by 8 clients at once and never closed: exactly ALVA_MAX_OPEN_STREAMS
    (50 here) are accepted, the others get 429 with a Retry-After until the oldest may expire."""
    cap = 50
    stack = alva_stack(workers=0, env={"ALVA_MAX_OPEN_STREAMS": str(cap)})
    keys, redis = Keys(stack.prefix), Redis.from_url(redis_url)
    with stack.client() as client:

        def try_open(_):
            r = client.post("/assess/stream", json={"instruction": INSTRUCTION})
            return r.status_code, r.headers.get("retry-after"), r.json()

        began = time.monotonic()
        with ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(try_open, range(2000)))
        took = time.monotonic() - began
        opened = [body["id"] for code, _, body in answers if code == 201]
        refused = [(retry, body["detail"]) for code, retry, body in answers if code == 429]
        assert len(opened) == cap and len(refused) == 2000 - cap, {code for code, _, _ in answers}
        # the wait until the oldest stream has been idle for ALVA_STREAM_IDLE_S (600 s)
        assert all(retry is not None and 600 - took - 1 <= int(retry) <= 600 for retry, _ in refused), took
        assert "ALVA_MAX_OPEN_STREAMS" in refused[0][1]
        assert redis.zcard(keys.open_streams) == cap
        assert client.post(f"/assess/{opened[0]}/close").status_code == 422  # no frames: still open
        frames = [png_bytes(f) for f in make_frames(2)]
        assert _append(client, opened[0], frames, ["MoveAhead"]).status_code == 200
        assert client.post(f"/assess/{opened[0]}/close").status_code == 202  # a closed stream frees its place
        assert _open(client) and redis.zcard(keys.open_streams) == cap


def test_idle_streams_expire(alva_stack, redis_url):
    """Streams idle for ALVA_STREAM_IDLE_S (2 s here) expire: final `failed` with the reason on
    GET (even for a stream no request touches again: the API sweeps), frames deleted, 410 on an
    append or close, their places freed for new streams; a stream that keeps appending lives on."""
    idle_s, cap = 2, 4
    stack = alva_stack(workers=0, env={"ALVA_STREAM_IDLE_S": str(idle_s), "ALVA_MAX_OPEN_STREAMS": str(cap)})
    keys, redis = Keys(stack.prefix), Redis.from_url(redis_url)
    frame = png_bytes(make_frames(1)[0])
    with stack.client() as client:
        opened = [_open(client) for _ in range(cap)]
        r = client.post("/assess/stream", json={"instruction": INSTRUCTION})
        assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= idle_s, r.text
        alive, idle = opened[0], opened[1]
        for aid in (alive, idle):
            assert _append(client, aid, [frame], []).status_code == 200
        deadline = time.monotonic() + idle_s + 1.0
        while time.monotonic() < deadline:  # `alive` appends every 0.4 s; the others are idle
            time.sleep(0.4)
            r = _append(client, alive, [frame], ["MoveAhead"])
            assert r.status_code == 200, r.text
        r = _append(client, idle, [frame], ["MoveAhead"])
        assert r.status_code == 410 and "ALVA_STREAM_IDLE_S" in r.json()["detail"], r.text
        assert client.post(f"/assess/{idle}/close").status_code == 410
        state = client.get(f"/assess/{idle}").json()
        assert state["status"] == "failed" and "stream expired" in state["error"] and state["finished_at"]
        assert state["score"] is None and not redis.exists(keys.frames(idle))
        untouched = client.get(f"/assess/{opened[2]}").json()  # expired by the API's sweep (every 0.5 s here)
        assert untouched["status"] == "failed" and "stream expired" in untouched["error"]

        fresh = _open(client)  # the open sweeps the idle ones: room again
        statuses = {aid: redis.hget(keys.assessment(aid), "status") for aid in opened}
        assert statuses[alive] == b"open"
        assert {s for aid, s in statuses.items() if aid != alive} == {b"failed"}
        assert not any(redis.exists(keys.frames(aid)) for aid in opened if aid != alive)
        assert set(redis.zrange(keys.open_streams, 0, -1)) == {alive.encode(), fresh.encode()}
        assert client.post(f"/assess/{alive}/close").status_code == 202  # it is still a normal stream
        assert redis.zscore(keys.open_streams, alive) is None
    assert _keys_without_ttl(redis, stack.prefix, [*opened, fresh]) == []  # queued jobs expire too


# --- row 4: nothing an assessment writes outlives ALVA_DATA_TTL_S ---------------------------------


def _keys_without_ttl(redis: Redis, prefix: str, ids: list[str]) -> list[str]:
    """Keys of these assessments and comparisons, or under the stack's prefix, with no TTL."""
    allowed = {f"{prefix}:stats:final", f"{prefix}:vlm", f"{prefix}:streams:open"}
    bad = []
    for raw in redis.scan_iter(count=1000):
        key = raw.decode()
        mine = any(i in key for i in ids) or key.startswith(f"{prefix}:")
        if mine and key not in allowed and not key.startswith(f"{prefix}:metrics") and redis.ttl(raw) == -1:
            bad.append(key)
    return sorted(bad)


def test_nothing_outlives_the_data_ttl(alva_stack, redis_url, fake_vlm):
    """After an upload, a stream whose first segments finish before its close (the trainer's
    stream=true), and a comparison of the two, every key that belongs to them has a TTL.

    Allowed without a TTL, because they are shared infrastructure whose size does not grow with
    the assessments: the stack's `{p}:stats:final` (one counter per final status), `{p}:vlm`
    (one entry per live worker), `{p}:streams:open` (at most ALVA_MAX_OPEN_STREAMS members, each
    removed on close or expiry), the shared metrics `{p}:metrics*` (one series per label set),
    and RQ's per-queue keys (`rq:queue:<p>-stage1`, its registries `rq:wip:`, `rq:finished:`,
    `rq:deferred:`..., `rq:queues`, `rq:workers`), which hold job ids scored by expiry and are
    cleaned by the workers' maintenance. Everything that names an assessment's or a comparison's
    id (`rq:job:<id>`, `rq:job:<id>:dependents`, `rq:job:<id>:dependencies`, `rq:results:<id>`)
    and every record under the prefix must expire."""
    _answer_comparisons_too(fake_vlm)
    stack = alva_stack(workers=2)
    redis = Redis.from_url(redis_url)
    frames, actions = make_frames(31), action_names(30)
    encoded = [png_bytes(f) for f in frames]
    with stack.client() as client:
        r = client.post(
            "/assess",
            files={"trajectory": ("t.npz", npz_bytes(frames, actions, INSTRUCTION))},
            data={"options": json.dumps({"cache": False})},
        )
        assert r.status_code == 202, r.text
        upload = r.json()["id"]
        r = client.post("/assess/stream", json={"instruction": INSTRUCTION, "options": {"cache": False}})
        stream = r.json()["id"]
        assert client.post(f"/assess/{stream}/steps", files=_files(encoded[:1])).status_code == 200
        for t in range(0, 30, 10):
            r = client.post(
                f"/assess/{stream}/steps",
                files=_files(encoded[t + 1 : t + 11], t + 1),
                data={"actions": json.dumps(actions[t : t + 10])},
            )
            assert r.status_code == 200, r.text

        def three_done():
            return [s["status"] for s in client.get(f"/assess/{stream}").json()["segments"]] == ["done"] * 3

        wait_until(three_done, 30, 0.1, "the stream's first segments to finish before its close")
        assert client.post(f"/assess/{stream}/close").status_code == 202
        assert _final(client, upload)["status"] == "done" and _final(client, stream)["status"] == "done"
        r = client.post("/compare", json={"a": upload, "b": stream})
        assert r.status_code == 202, r.text
        comparison = r.json()["id"]
        assert _final(client, comparison, "compare")["status"] == "done"
    # the workers' last writes (results, registries) follow the final status by a few ms
    time.sleep(0.5)
    ids = [upload, stream, comparison]
    assert any(redis.scan_iter(match=f"rq:job:{stream}-s1-0*")), "the scan must see RQ's keys"
    assert _keys_without_ttl(redis, stack.prefix, ids) == []


# --- row 6: /compare's metadata is checked as /assess checks its own ------------------------------


@pytest.fixture
def two_assessed(alva_stack, fake_vlm):
    _answer_comparisons_too(fake_vlm)
    stack = alva_stack(workers=1)
    with stack.client() as client:
        ids = []
        for seed in (0, 1):
            npz = npz_bytes(make_frames(12, seed=seed), action_names(11), INSTRUCTION)
            ids.append(client.post("/assess", files={"trajectory": ("t.npz", npz)}).json()["id"])
        for aid in ids:
            assert _final(client, aid)["status"] == "done"
    return stack, ids


def test_compare_metadata_is_validated(two_assessed):
    stack, (a, b) = two_assessed
    deep: list = []
    for _ in range(300):
        deep = [deep]
    with stack.client() as client:
        for metadata, words in (
            ("\ud800", "lone surrogate"),
            ({"run": "\ud800"}, "lone surrogate"),
            (deep, "nested deeper"),
            ({"x": float("nan")}, "NaN"),
        ):
            body = json.dumps({"a": a, "b": b, "metadata": metadata})  # "\ud800" as its JSON escape
            r = client.post("/compare", content=body, headers={"content-type": "application/json"})
            assert r.status_code == 422, r.text
            assert r.json()["detail"].startswith("metadata:") and words in r.json()["detail"]
        r = client.post("/compare", json={"a": a, "b": b, "metadata": {"run": "ok", "nested": [[1]]}})
        assert r.status_code == 202, r.text
        result = _final(client, r.json()["id"], "compare")
        assert result["status"] == "done" and result["metadata"] == {"run": "ok", "nested": [[1]]}


# --- Idempotency-Key --------------------------------------------------------------------------------


def test_idempotency_key_creates_once(two_assessed, redis_url):
    """A retry with the same key answers the first 202 (or 201) again and creates nothing; the
    same key with another body is a 422 naming the header; keys are per route."""
    stack, (a, b) = two_assessed
    redis = Redis.from_url(redis_url)
    keys = Keys(stack.prefix)
    npz = npz_bytes(make_frames(12, seed=5), action_names(11), INSTRUCTION)
    other = npz_bytes(make_frames(12, seed=6), action_names(11), INSTRUCTION)

    def records():
        return {k for k in redis.scan_iter(match=f"{stack.prefix}:a:*", count=1000) if k.count(b":") == 2}

    with stack.client() as client:
        before = records()
        key = {"Idempotency-Key": "episode-17-try"}
        first = client.post("/assess", files={"trajectory": ("t.npz", npz)}, headers=key)
        again = client.post("/assess", files={"trajectory": ("t.npz", npz)}, headers=key)  # a new multipart boundary
        assert first.status_code == again.status_code == 202 and again.json() == first.json()
        assert again.headers["location"] == f"/assess/{first.json()['id']}"
        assert records() - before == {keys.assessment(first.json()["id"]).encode()}
        r = client.post("/assess", files={"trajectory": ("t.npz", other)}, headers=key)
        assert r.status_code == 422 and r.json()["detail"].startswith("Idempotency-Key:"), r.text
        assert records() - before == {keys.assessment(first.json()["id"]).encode()}
        assert (
            client.post(
                "/assess", files={"trajectory": ("t.npz", npz)}, headers={"Idempotency-Key": "x" * 256}
            ).status_code
            == 422
        )
        assert _final(client, first.json()["id"])["status"] == "done"

        opened = [client.post("/assess/stream", json={"instruction": INSTRUCTION}, headers=key) for _ in range(2)]
        assert [r.status_code for r in opened] == [201, 201] and opened[0].json() == opened[1].json()
        assert opened[0].json()["id"] != first.json()["id"]  # the same key on another route is another request
        r = client.post("/assess/stream", json={"instruction": "open the door"}, headers=key)
        assert r.status_code == 422 and "Idempotency-Key" in r.json()["detail"]
        assert redis.zcard(keys.open_streams) == 1

        compared = [client.post("/compare", json={"a": a, "b": b}, headers=key) for _ in range(2)]
        assert [r.status_code for r in compared] == [202, 202] and compared[0].json() == compared[1].json()
        r = client.post("/compare", json={"a": b, "b": a}, headers=key)
        assert r.status_code == 422 and "Idempotency-Key" in r.json()["detail"]
        assert len(list(redis.scan_iter(match=f"{stack.prefix}:c:*", count=1000))) == 1
        key_ttl = redis.ttl(next(redis.scan_iter(match=f"{stack.prefix}:idem:*", count=1000)))
        assert 0 < key_ttl <= 7 * 24 * 3600  # the mapping expires with the data


# --- 1,001 files in one append -------------------------------------------------------------------


def test_too_many_files_in_one_append_is_413(alva_stack, api_only):
    """Starlette's form parser stops at 1,000 files with a 400; an append may bring as many
    frames as a stream may hold (ALVA_MAX_FRAMES), and more is a 413 naming that limit."""
    frame = png_bytes(make_frames(1, size=(16, 16))[0])
    with api_only.client() as client:  # the default limit, 2,001 frames: 1,001 are fine
        aid = _open(client)
        r = _append(client, aid, [frame] * 1001, action_names(1000))
        assert r.status_code == 200 and r.json()["num_frames"] == 1001, r.text
    small = alva_stack(workers=0, env={"ALVA_MAX_FRAMES": "1000"})
    with small.client() as client:
        aid = _open(client)
        r = _append(client, aid, [frame] * 1001, action_names(1000))
        assert r.status_code == 413 and "ALVA_MAX_FRAMES" in r.json()["detail"], r.text
        r = client.post(f"/assess/{aid}/steps", json={"frames": [""] * 1001, "actions": action_names(1000)})
        assert r.status_code == 413 and "1000" in r.json()["detail"], r.text
        assert client.get(f"/assess/{aid}").json()["num_frames"] == 0

"""The HTTP edge under hostile clients and load (issue 14, rows 5, 7, 12, 13, 14, and the
aborted-upload log): each test sends the same requests to a real `alva serve` on loopback.

- 1,000 concurrent `GET ?wait=` share one subscription per API process and get their results,
  while plain GETs all answer 200 (they used to get 503 MaxConnectionsError);
- chunked bodies over ALVA_MAX_UPLOAD_BYTES answer 413 with a `detail` (they answered 500);
- clients dribbling a head or a body, a Content-Length longer than the body, and an idle
  connection are cut off within ALVA_HEADER_TIMEOUT_S / ALVA_BODY_TIMEOUT_S while others are served;
- a sweep of odd methods and random paths leaves the Prometheus series bounded;
- /docs, /openapi.json and /redoc are behind ALVA_API_KEY unless ALVA_PUBLIC_DOCS opens them;
- an aborted upload logs one line, without a traceback.
"""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import time
import uuid

import httpx
import pytest
from redis import Redis
from relsupport import ALVA, auth, start_stack, submit, trajectory, wait_ready
from support import Stack, base_env, make_frames, png_bytes, wait_until

from alva.processes import Supervisor
from alva.redis_server import EmbeddedRedis, free_port

pytestmark = pytest.mark.timeout(180)


def _host_port(stack) -> tuple[str, int]:
    url = httpx.URL(stack.url)
    return url.host, url.port


# --- row 5: a thousand waiters ----------------------------------------------------------------


async def _get(host: str, port: int, target: str) -> tuple[int, dict]:
    """One GET on a connection of its own, as a plain HTTP/1.1 client over a socket (httpx's pool
    costs ~20 ms of CPU per request at a thousand connections: the test would take a minute)."""
    reader, writer = await asyncio.open_connection(host, port)
    try:
        writer.write(f"GET {target} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        raw = await asyncio.wait_for(reader.read(), timeout=90)
    finally:
        writer.close()
    head, _, body = raw.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    return status, (json.loads(body) if body.startswith(b"{") else {"raw": body[:200].decode(errors="replace")})


def test_a_thousand_waiters_get_their_results_and_plain_gets_never_503(alva_stack, fake_vlm, redis_url):
    fake_vlm.stage2_latency_s = 2.0  # so the waiters really wait
    stack = alva_stack(workers=1, env={"ALVA_WORKER_THREADS": "4"})
    host, port = _host_port(stack)
    with stack.client() as client:
        ids = []
        for seed in range(4):
            r = client.post(
                "/assess",
                files={"trajectory": ("t.npz", trajectory(12, seed=seed))},
                data={"options": json.dumps({"cache": False})},
            )
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])

    async def run() -> tuple[list, list, list, int]:
        before = [await _get(host, port, f"/assess/{aid}") for aid in ids]
        waiters = [asyncio.create_task(_get(host, port, f"/assess/{ids[i % len(ids)]}?wait=60")) for i in range(1000)]
        await asyncio.sleep(0.5)
        # While they wait: nobody holds a subscription of their own to an assessment's channel.
        numsub = Redis.from_url(redis_url).pubsub_numsub(*[f"{stack.prefix}:done:{aid}" for aid in ids])
        plain = await asyncio.gather(*[_get(host, port, f"/assess/{ids[i % len(ids)]}") for i in range(300)])
        return before, await asyncio.gather(*waiters), plain, sum(n for _, n in numsub)

    before, waited, plain, subscribers = asyncio.run(run())
    assert "done" not in [body["status"] for _, body in before]  # the waiters started before any result existed
    assert [status for status, _ in plain] == [200] * 300, [b for s, b in plain if s != 200][:3]
    assert [status for status, _ in waited] == [200] * 1000, [b for s, b in waited if s != 200][:3]
    assert {body["status"] for _, body in waited} == {"done"}
    assert {body["score"] for _, body in waited} == {3}
    assert {body["id"] for _, body in waited} == set(ids)
    assert subscribers == 0


def test_waiters_ride_out_a_redis_restart_and_the_subscription_is_made_again(fake_vlm, tmp_path):
    """A waiter held while Redis is SIGKILLed and restarted gets its result once a worker (started
    after the restart) finishes the job: the API's one subscription was made again on the new server."""
    servers = [EmbeddedRedis(tmp_path / "redis", persist=True).start()]
    stack = None
    try:
        stack = start_stack(servers[0].url, fake_vlm, workers=0)
        host, port = _host_port(stack)
        with stack.client() as client:
            aid = submit(client, trajectory(6))

        async def run():
            waiter = asyncio.create_task(_get(host, port, f"/assess/{aid}?wait=40"))
            await asyncio.sleep(0.5)
            servers[0].process.kill()
            servers[0].process.wait(10)
            await asyncio.sleep(1.5)
            servers.append(EmbeddedRedis(servers[0].data_dir, port=servers[0].port, persist=True).start())
            restarted = Redis.from_url(servers[-1].url)
            await asyncio.to_thread(wait_until, lambda: restarted.pubsub_numpat() >= 2, 15, 0.1, "the re-subscription")
            stack.supervisor.start("workers", ALVA + ["worker", "-n", "1"], stack.env)
            return await waiter

        status, body = asyncio.run(run())
        assert status == 200 and body["status"] == "done" and body["id"] == aid, body
    finally:
        if stack is not None:
            stack.supervisor.stop()
        for server in servers:
            server.stop()


# --- row 7: chunked bodies over the limit -----------------------------------------------------


def _chunks(total: int, size: int = 16384):
    sent = 0
    while sent < total:
        yield b"x" * min(size, total - sent)
        sent += size


def test_chunked_bodies_over_the_limit_get_413_with_detail(alva_stack):
    limit = 64 * 1024
    stack = alva_stack(workers=0, env={"ALVA_MAX_UPLOAD_BYTES": str(limit)})
    with stack.client() as client:
        r = client.post("/assess/stream", json={"instruction": "pick up the ball"})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        targets = [
            ("/assess", "multipart/form-data; boundary=xyz"),
            ("/assess", "application/json"),
            (f"/assess/{sid}/steps", "multipart/form-data; boundary=xyz"),
            (f"/assess/{sid}/steps", "application/json"),
            ("/compare", "application/json"),
        ]
        for path, content_type in targets:
            # A generator body: httpx sends it chunked, with no Content-Length to refuse up front.
            r = client.post(path, content=_chunks(4 * limit), headers={"Content-Type": content_type})
            assert r.status_code == 413, (path, content_type, r.status_code, r.text)
            assert r.headers["content-type"] == "application/json"
            assert "ALVA_MAX_UPLOAD_BYTES" in r.json()["detail"]
        # The stream is intact and still takes a normal append.
        r = client.post(f"/assess/{sid}/steps", files={"frames": ("0.png", png_bytes(make_frames(1)[0]))})
        assert r.status_code == 200, r.text


# --- row 12: slow clients ---------------------------------------------------------------------

TIMEOUT_S = 1.5
SLACK_S = 2.5


async def _read_to_close(reader: asyncio.StreamReader) -> bytes:
    """What the server sent until it closed (a reset after an answer keeps the answer)."""
    data = b""
    try:
        while chunk := await asyncio.wait_for(reader.read(65536), timeout=30):
            data += chunk
    except ConnectionError:
        pass
    return data


async def _dribble(host: str, port: int, whole: bytes, dribbled: bytes, interval_s: float = 0.1) -> tuple[float, bytes]:
    """Sends `whole` at once, then `dribbled` one byte per interval, until the server closes:
    (seconds until it closed, what it answered)."""
    began = time.monotonic()
    reader, writer = await asyncio.open_connection(host, port)
    answer = asyncio.create_task(_read_to_close(reader))
    try:
        writer.write(whole)
        for byte in dribbled:
            if answer.done():
                break
            writer.write(bytes([byte]))
            await writer.drain()
            await asyncio.sleep(interval_s)
    except ConnectionError:
        pass
    data = await answer
    took = time.monotonic() - began
    writer.close()
    return took, data


async def _lie(host: str, port: int, head: bytes, body: bytes) -> tuple[float, bytes]:
    """Sends a head and a body shorter than its Content-Length (or nothing at all), then waits."""
    return await _dribble(host, port, head + body, b"")


def test_slow_clients_are_cut_off_while_others_are_served(alva_stack):
    stack = alva_stack(workers=0, env={"ALVA_HEADER_TIMEOUT_S": str(TIMEOUT_S), "ALVA_BODY_TIMEOUT_S": str(TIMEOUT_S)})
    host, port = _host_port(stack)
    request_head = f"GET /healthz HTTP/1.1\r\nHost: {host}\r\nUser-Agent: slowloris\r\nAccept: */*\r\n\r\n".encode()
    body = b"--xyz\r\n" + b"a" * 200
    upload_head = (
        f"POST /assess HTTP/1.1\r\nHost: {host}\r\nContent-Type: multipart/form-data; boundary=xyz\r\n"
        f"Content-Length: {len(body) + 1000}\r\n\r\n"
    ).encode()

    async def run():
        slow = [asyncio.create_task(_dribble(host, port, b"", request_head)) for _ in range(10)]
        slow += [asyncio.create_task(_dribble(host, port, upload_head, body)) for _ in range(10)]
        liar = asyncio.create_task(_lie(host, port, upload_head, body))
        idle = asyncio.create_task(_lie(host, port, b"", b""))
        await asyncio.sleep(0.5)
        served = []
        async with httpx.AsyncClient(base_url=stack.url, timeout=5) as http:
            for _ in range(10):  # a normal client meanwhile, answered at once each time
                began = time.monotonic()
                r = await http.get("/healthz")
                served.append((r.status_code, time.monotonic() - began))
                await asyncio.sleep(0.1)
        return await asyncio.gather(*slow), await liar, await idle, served

    slow, liar, idle, served = asyncio.run(run())
    assert all(status == 200 and took < 1.0 for status, took in served), served
    head_dribblers, body_dribblers = slow[:10], slow[10:]
    # A head dribbled a byte per 0.1 s (80 bytes: 8 s) is closed at the header timeout, with a 408.
    for took, answer in head_dribblers:
        assert TIMEOUT_S - 0.2 <= took < TIMEOUT_S + SLACK_S, took
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    # A body dribbled a byte per 0.1 s (207 bytes: 21 s) gets 408 with a detail at the body timeout.
    for took, answer in body_dribblers:
        assert TIMEOUT_S - 0.2 <= took < TIMEOUT_S + SLACK_S, took
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert b"ALVA_BODY_TIMEOUT_S" in answer
    took, answer = liar
    assert TIMEOUT_S - 0.2 <= took < TIMEOUT_S + SLACK_S, took
    assert answer.startswith(b"HTTP/1.1 408") and b"Content-Length announced" in answer, answer[:300]
    took, answer = idle  # connected, sent nothing: closed without an answer
    assert TIMEOUT_S - 0.2 <= took < TIMEOUT_S + SLACK_S and answer == b"", (took, answer)


def test_a_long_poll_and_a_steady_upload_outlive_the_timeouts(alva_stack):
    """The deadlines are for slow clients only: a request being handled is not cut at the head
    timeout, and a body arriving faster than ALVA_BODY_MIN_RATE may take longer than ALVA_BODY_TIMEOUT_S."""
    stack = alva_stack(workers=0, env={"ALVA_HEADER_TIMEOUT_S": "1", "ALVA_BODY_TIMEOUT_S": "1"})
    with stack.client() as client:
        sid = client.post("/assess/stream", json={"instruction": "pick up the ball"}).json()["id"]
        began = time.monotonic()
        r = client.get(f"/assess/{sid}", params={"wait": 2.5})  # an open stream is never final
        assert r.status_code == 200 and time.monotonic() - began >= 2.4

        def steady():  # 60 KB at about 24 KB/s (the minimum rate is 10 KiB/s): 2.5 s
            for _ in range(25):
                yield b"x" * 2400
                time.sleep(0.1)

        began = time.monotonic()
        r = client.post(f"/assess/{sid}/steps", content=steady(), headers={"Content-Type": "application/json"})
        assert time.monotonic() - began >= 2.4
        assert r.status_code == 422 and "not valid JSON" in r.json()["detail"], r.text  # read whole, then refused


# --- row 13: bounded metrics ------------------------------------------------------------------

# Methods that uvicorn's parser accepts (llhttp knows them), and that no route serves.
ODD_METHODS = [
    "PROPFIND",
    "PROPPATCH",
    "MKCOL",
    "COPY",
    "MOVE",
    "LOCK",
    "UNLOCK",
    "SEARCH",
    "PURGE",
    "REPORT",
    "MKACTIVITY",
    "CHECKOUT",
    "MERGE",
    "NOTIFY",
    "SUBSCRIBE",
    "UNSUBSCRIBE",
    "LINK",
    "UNLINK",
    "TRACE",
    "MKCALENDAR",
    "BIND",
    "REBIND",
    "UNBIND",
    "ACL",
    "QUERY",
    "SOURCE",
]
ROUTES = [
    "/assess",
    "/assess/{id}",
    "/assess/{id}/segments/0/image",
    "/assess/stream",
    "/assess/{id}/steps",
    "/assess/{id}/close",
    "/compare",
    "/compare/{id}",
    "/healthz",
    "/readyz",
    "/metrics",
]


def _series(client: httpx.Client) -> list[str]:
    r = client.get("/metrics")
    assert r.status_code == 200
    return [line for line in r.text.splitlines() if line.startswith("alva_http_")]


def _sweep(client: httpx.Client, methods: list[str], paths: int) -> None:
    aid = uuid.uuid4().hex
    for method in methods:
        for route in ROUTES:
            client.request(method, route.replace("{id}", aid))
    for _ in range(paths):
        client.request("GET", f"/{uuid.uuid4().hex}/{uuid.uuid4().hex[:6]}")
        client.request("POST", f"/assess/{uuid.uuid4().hex}/x")


def test_a_method_and_path_sweep_leaves_the_metrics_bounded(alva_stack):
    stack = alva_stack(workers=0)
    with stack.client() as client:
        for route in ROUTES:  # the normal series first
            client.get(route.replace("{id}", uuid.uuid4().hex))
        before = _series(client)
        _sweep(client, ODD_METHODS[:13], paths=100)
        after_first = _series(client)
        _sweep(client, ODD_METHODS[13:], paths=100)  # other methods, other paths: nothing new
        after_second = _series(client)
    text = "\n".join(after_second)
    assert 'method="other"' in text and 'route="unmatched"' in text
    assert not any(f'method="{m}"' in text for m in ODD_METHODS)
    assert len(after_second) == len(after_first), sorted(set(after_second) - set(after_first))[:10]
    # The first sweep adds "other" on each route it hit and the unmatched paths' statuses, no more.
    assert len(after_first) - len(before) < 40 * (len(ROUTES) + 1), (len(before), len(after_first))


# --- row 14: the docs behind the key ----------------------------------------------------------

KEY = "hostile-http-key-0123"
DOCS = ["/docs", "/openapi.json", "/redoc"]


def test_docs_are_behind_the_key_unless_opened(alva_stack):
    stack = alva_stack(workers=0, env={"ALVA_API_KEY": KEY})
    for path in [*DOCS, "/readyz", "/metrics", f"/assess/{uuid.uuid4().hex}"]:
        r = httpx.get(stack.url + path, timeout=10)
        assert r.status_code == 401 and "ALVA_API_KEY" in r.json()["detail"], (path, r.status_code)
    assert httpx.get(stack.url + "/healthz", timeout=10).status_code == 200
    for path in DOCS:
        assert httpx.get(stack.url + path, headers=auth(stack.env), timeout=10).status_code == 200, path
    assert "/assess" in httpx.get(stack.url + "/openapi.json", headers=auth(stack.env), timeout=10).json()["paths"]

    opened = alva_stack(workers=0, env={"ALVA_API_KEY": KEY, "ALVA_PUBLIC_DOCS": "true"})
    for path in DOCS:
        assert httpx.get(opened.url + path, timeout=10).status_code == 200, path
    for path in ["/readyz", "/metrics", f"/assess/{uuid.uuid4().hex}"]:  # only the docs are opened
        assert httpx.get(opened.url + path, timeout=10).status_code == 401, path


# --- also found: aborted uploads --------------------------------------------------------------


def test_an_aborted_upload_logs_one_line_without_a_traceback(redis_url, tmp_path):
    env = base_env(redis_url, None) | {"ALVA_LOG_FORMAT": "text"}
    port = free_port()
    supervisor = Supervisor(grace_s=10)
    stack = Stack(f"http://127.0.0.1:{port}", env["ALVA_KEY_PREFIX"], env, supervisor)
    log_path = tmp_path / "api.log"
    with open(log_path, "w") as log:
        try:
            supervisor.start(
                "api", [sys.executable, "-m", "alva", "serve", "--port", str(port), "--log-level", "info"], env, log=log
            )
            wait_ready(stack, 0)
            host, _ = _host_port(stack)
            body = b'--xyz\r\nContent-Disposition: form-data; name="trajectory"; filename="t.npz"\r\n\r\n' + b"z" * 5000
            for _ in range(3):
                with socket.create_connection((host, port)) as sock:
                    sock.sendall(
                        f"POST /assess HTTP/1.1\r\nHost: {host}\r\nContent-Type: multipart/form-data; "
                        f"boundary=xyz\r\nContent-Length: 100000\r\n\r\n".encode()
                        + body
                    )
                    time.sleep(0.3)  # the API is reading the body when the client goes
            time.sleep(1.0)
            assert httpx.get(stack.url + "/healthz", timeout=5).status_code == 200
        finally:
            supervisor.stop()
    lines = log_path.read_text().splitlines()
    disconnects = [line for line in lines if "client disconnected during POST /assess" in line]
    assert len(disconnects) == 3, lines[-30:]
    assert all(" INFO " in line for line in disconnects)
    assert not [line for line in lines if "Traceback" in line or " ERROR " in line], lines[-30:]

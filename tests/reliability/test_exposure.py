"""What an attacker could reach or read: nothing on the queue is pickled, nothing listens
beyond loopback by default, and no key appears in a log line, a response or Redis.

(The compose file's side, Redis unpublished and the API and dashboard published on 127.0.0.1
only, is checked by tests/compose/test_deployment.py::test_compose_file_validates.)
"""

from __future__ import annotations

import base64
import binascii
import ipaddress
import json
import os
import socket
import subprocess
import zlib
from pathlib import Path

import httpx
from redis import Redis
from relsupport import ALVA, auth, submit, trajectory, wait_final, wait_ready
from support import Stack, base_env, wait_until

from alva.processes import Supervisor
from alva.redis_server import free_port

PICKLE_PROTOCOLS = tuple(bytes([0x80, n]) for n in range(2, 6))


def decodings(value: bytes):
    """The value, and what it is once un-zlib'd and/or un-base64'd (RQ stores both forms)."""
    yield value
    for step in (zlib.decompress, lambda v: base64.b64decode(v, validate=True)):
        try:
            once = step(value)
        except (zlib.error, binascii.Error, ValueError):
            continue
        yield once
        try:
            yield zlib.decompress(once)
        except zlib.error:
            pass


def test_nothing_on_the_queue_is_pickled(alva_stack, fake_vlm, redis_url):
    stack = alva_stack(workers=1)
    fake_vlm.fail_next(
        3, status=500, stage=1
    )  # ALVA_VLM_MAX_ATTEMPTS=3: one assessment fails, so exc_info is stored too
    with stack.client() as client:
        failed = submit(client, trajectory(3, instruction="this one fails"))
        assert wait_final(client, failed, 30)["status"] == "failed"
        done = submit(client, trajectory(12))
        assert wait_final(client, done, 30)["status"] == "done"
    r = Redis.from_url(redis_url)
    job_keys = [k for aid in (failed, done) for k in r.scan_iter(match=f"rq:*{aid}*")]
    hashes = [k for k in job_keys if r.type(k) == b"hash"]
    streams = [k for k in job_keys if r.type(k) == b"stream"]
    assert len(hashes) == 5 and len(streams) >= 5  # 3 Stage-1 jobs and 2 Stage-2 jobs, and their results
    values = [v for k in hashes for v in r.hgetall(k).values()]
    values += [v for k in streams for _, entry in r.xrange(k) for v in entry.values()]
    for value in values:
        for form in decodings(value):
            assert not form.startswith(PICKLE_PROTOCOLS), value[:80]
    for key in hashes:  # the job itself: function name and arguments, as JSON
        func, instance, args, kwargs = json.loads(zlib.decompress(r.hget(key, "data")))
        assert func.startswith("worker.jobs.") and instance is None and kwargs == {}
        assert all(isinstance(a, (str, int, list)) for a in args)


def listening_sockets(pids: set[int]) -> list[str]:
    """host:port of every TCP socket in LISTEN state owned by one of `pids` (from /proc)."""
    inodes = set()
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    found = []
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and inode in inodes:  # 0A: LISTEN
                hex_ip, hex_port = local.split(":")
                raw = bytes.fromhex(hex_ip)
                # /proc prints each 32-bit word in host (little-endian) order
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                found.append(f"{socket.inet_ntop(family, raw)}:{int(hex_port, 16)}")
    return found


def family_of(pid: int) -> set[int]:
    children = {pid}
    for _ in range(5):  # up, its workers' supervisor, the workers: a few levels
        for task in Path("/proc").glob("[0-9]*"):
            try:
                ppid = int((task / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid in children:
                children.add(int(task.name))
    return children


def test_alva_up_without_a_key_listens_on_loopback_only(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    up = subprocess.Popen(
        ALVA
        + [
            "up",
            "--provider",
            "mock",
            "--host",
            "0.0.0.0",
            "--port",
            str(port),
            "--workers",
            "1",
            "--data-dir",
            str(tmp_path / "data"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:

        def ready():
            try:
                return httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(ready, 60, 0.2, "alva up")
        listening = listening_sockets(family_of(up.pid))
        assert any(addr.endswith(f":{port}") for addr in listening), listening
        assert len(listening) >= 2  # the API and the embedded Redis
        assert all(ipaddress.ip_address(addr.rsplit(":", 1)[0]).is_loopback for addr in listening), listening
        redis_port = next(int(a.rsplit(":", 1)[1]) for a in listening if not a.endswith(f":{port}"))
        embedded = Redis(port=redis_port)
        assert embedded.config_get("bind") == {"bind": "127.0.0.1"}
        assert embedded.config_get("protected-mode") == {"protected-mode": "yes"}
    finally:
        up.terminate()
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
    assert "binds to 127.0.0.1 only" in up.stdout.read()


API_KEY = "alva-api-key-SECRET-4f1e9a"
VLM_KEY = "sk-vlm-key-SECRET-8c2d7b"


def test_keys_are_never_logged_nor_stored(redis_url, fake_vlm, tmp_path):
    log_path = tmp_path / "all.log"
    env = base_env(redis_url, fake_vlm) | {
        "ALVA_API_KEY": API_KEY,
        "ALVA_VLM_API_KEY": VLM_KEY,
        "ALVA_LOG_LEVEL": "DEBUG",
    }
    port = free_port()
    supervisor = Supervisor(grace_s=10)
    stack = Stack(f"http://127.0.0.1:{port}", env["ALVA_KEY_PREFIX"], env, supervisor)
    with open(log_path, "w") as log:
        try:
            supervisor.start("api", ALVA + ["serve", "--port", str(port), "--log-level", "debug"], env, log=log)
            supervisor.start("worker", ALVA + ["worker", "-n", "1"], env, log=log)
            wait_ready(stack, 1)
            fake_vlm.fail_next(1, status=401, stage=1, body=b'{"error": {"message": "Incorrect API key provided"}}')
            fake_vlm.fail_next(1, status=500, stage=1)
            with httpx.Client(base_url=stack.url, headers=auth(env), timeout=30) as client:
                failed = submit(client, trajectory(3, instruction="a 401 from the VLM"))
                done = submit(client, trajectory(12, instruction="a 500, then fine"))
                results = [wait_final(client, aid, 30) for aid in (failed, done)]
                seen = [client.get(path).text for path in ("/metrics", "/readyz", "/openapi.json", f"/assess/{failed}")]
            # Wrong and missing keys: refused, and the wrong one is not echoed either.
            for headers in ({"Authorization": "Bearer wrong-key-SECRET"}, {}):
                r = httpx.post(f"{stack.url}/assess", headers=headers, files={"trajectory": ("t.npz", trajectory(3))})
                assert r.status_code == 401 and "SECRET" not in r.text
        finally:
            supervisor.stop()
    assert [r["status"] for r in results] == ["failed", "done"]
    assert all(c.headers.get("Authorization") == f"Bearer {VLM_KEY}" for c in fake_vlm.calls)  # the key was in use
    text = log_path.read_text()
    assert "DEBUG" in text and len(text.splitlines()) > 50  # a talkative log...
    for secret in (API_KEY, VLM_KEY, "wrong-key-SECRET"):  # ...that names no key
        assert secret not in text
        assert not any(secret in page for page in seen + [json.dumps(results)])
    r = Redis.from_url(redis_url)
    for key in r.scan_iter(match=f"*{env['ALVA_KEY_PREFIX']}*"):
        kind = r.type(key)
        dump = (
            r.hgetall(key)
            if kind == b"hash"
            else r.lrange(key, 0, -1)
            if kind == b"list"
            else r.get(key)
            if kind == b"string"
            else r.smembers(key)
            if kind == b"set"
            else b""
        )
        assert API_KEY.encode() not in repr(dump).encode() and VLM_KEY.encode() not in repr(dump).encode(), key

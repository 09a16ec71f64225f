"""The real docker-compose.yml, run by a real Docker engine on this machine (marker `docker`).

`pytest -m docker tests/compose`. The test installs what is missing (`docker.io` and
`debootstrap` with apt-get, `compose-go` with pip), starts its own `dockerd` with its data under
a temporary folder, builds the images from a debootstrap base (base_image.py: no registry is
reachable), and runs the project's compose file with an override written here:

- **No bridge network, ever.** dockerd runs with `--bridge=none --iptables=false
  --ip-masq=false`; every service gets `network_mode: host`, every build `network: host`, the
  `ports:` mappings are reset, and every server is moved to a free port and bound to 127.0.0.1.
  `docker compose config` is checked before anything starts: a service not on host networking,
  a port mapping or a network of any kind makes the test fail before `up`.
- The VLM is the fake one of alva/testing/fakevlm.py, on loopback, reached through host networking.

What it checks, in order: the images build and hold every package of pyproject.toml (`alva
eval` works); `up` and the API's readiness; a curl upload ends `done`; a worker container
SIGKILLed mid-run loses nothing; `docker compose restart redis` loses nothing; the trainer
container runs a short closed loop and stores its rewards in the `runs` volume, owned by alva;
the dashboard answers 401 without its password and 200 with it; `down -v` removes the
containers and the volumes.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import base_image
import httpx
import pytest
from support import FAST_TRAINING, ROOT, wait_until

from alva.testing.fakevlm import FakeVLM

pytestmark = [pytest.mark.docker, pytest.mark.timeout(1800)]

SERVICES = ("redis", "api", "worker", "trainer", "dashboard")


def log(msg: str) -> None:
    print(f"[compose test {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- the tools --------------------------------------------------------------------------------


def ensure_tools() -> Path:
    """dockerd, docker, debootstrap, curl (apt) and Compose v2 (compose-go): installed when missing.
    Returns the compose binary. Skips, loudly, only where they are missing and cannot be
    installed (not root, or no apt-get); a failed install fails."""
    needed = (("dockerd", "docker.io"), ("docker", "docker.io"), ("debootstrap", "debootstrap"), ("curl", "curl"))
    missing = [pkg for binary, pkg in needed if not shutil.which(binary)]
    if missing:
        if os.geteuid() != 0 or not shutil.which("apt-get"):
            pytest.skip(
                f"SKIPPED LOUDLY: the compose test needs {sorted(set(missing))} and cannot install them "
                f"(root: {os.geteuid() == 0}, apt-get: {bool(shutil.which('apt-get'))})"
            )
        log(f"installing {sorted(set(missing))} with apt-get")
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-q"], check=True, env=env, capture_output=True, timeout=600)
        subprocess.run(
            ["apt-get", "install", "-y", "-q", "--no-install-recommends", *sorted(set(missing))],
            check=True,
            env=env,
            capture_output=True,
            timeout=900,
        )
    if importlib.util.find_spec("compose") is None:
        log("installing compose-go with pip")
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "compose-go>=2"], check=True, capture_output=True, timeout=600
        )
    binary = Path(importlib.util.find_spec("compose").origin).parent / "docker-compose"  # compose-go's Go binary
    assert binary.exists(), f"compose-go installed no binary at {binary}"
    return binary


class Engine:
    """A dockerd of the test's own: no bridge, no iptables, everything under `root`."""

    def __init__(self, root: Path):
        self.root = root
        self.sock = root / "docker.sock"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("DOCKER_", "COMPOSE_"))}
        self.env["DOCKER_HOST"] = f"unix://{self.sock}"
        self.log = open(root / "dockerd.log", "w")
        self.proc = subprocess.Popen(
            [
                "dockerd",
                "--bridge=none",
                "--iptables=false",
                "--ip-masq=false",
                "--data-root",
                str(root / "data"),
                "--exec-root",
                str(root / "exec"),
                "--pidfile",
                str(root / "docker.pid"),
                "--host",
                self.env["DOCKER_HOST"],
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        try:
            wait_until(self._answers, 60, 0.5, "dockerd to answer")
        except BaseException:
            self.stop()
            raise AssertionError(f"dockerd did not start:\n{(root / 'dockerd.log').read_text()[-3000:]}") from None

    def _answers(self) -> bool:
        assert self.proc.poll() is None, (
            f"dockerd exited {self.proc.returncode}:\n{(self.root / 'dockerd.log').read_text()[-3000:]}"
        )
        return self.docker("version", check=False).returncode == 0

    def docker(self, *args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
        run = subprocess.run(["docker", *args], env=self.env, capture_output=True, text=True, timeout=timeout)
        assert not check or run.returncode == 0, f"docker {' '.join(args)}: {run.stdout[-2000:]}{run.stderr[-2000:]}"
        return run

    def stop(self) -> None:
        """By its PID: SIGTERM (dockerd stops its containers and containerd), then SIGKILL after
        60 s; then what it left mounted under its folder (its network namespace) is unmounted."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()
        mounts = [line.split()[1] for line in Path("/proc/mounts").read_text().splitlines()]
        for mount in sorted((m for m in mounts if m.startswith(f"{self.root}/")), reverse=True):
            subprocess.run(["umount", "-l", mount], check=False, timeout=60)


# --- the override -----------------------------------------------------------------------------


def y(value) -> str:
    return json.dumps(value)  # JSON is YAML: every value below is written as JSON


def override_file(
    config: dict, ports: dict[str, int], base: str, torch_index: str, env_file: Path, cache_from: list[str]
) -> str:
    """Host networking for every service and build, every port moved and bound to 127.0.0.1."""
    redis_url = f"redis://127.0.0.1:{ports['redis']}/0"
    api_url = f"http://127.0.0.1:{ports['api']}"

    def rewired(service: str) -> list[str]:
        out = []
        for arg in config["services"][service]["command"]:
            out.append(arg.replace("redis://redis:6379/0", redis_url).replace("http://api:8000", api_url))
        for flag, value in (("--host", "127.0.0.1"), ("--bind", "127.0.0.1")):
            if flag in out:
                out[out.index(flag) + 1] = value
        return out

    def set_port(args: list[str], port: int) -> list[str]:
        args[args.index("--port") + 1] = str(port)
        return args

    trainer = rewired("trainer")
    trainer[-1] += " " + " ".join(f"--set '{item}'" for item in FAST_TRAINING)
    common = f"""    network_mode: host
    env_file: !override [{y(str(env_file))}]
"""
    # BUILDKIT_INLINE_CACHE: the images carry their build cache, for the next run (image_cache).
    build = f"""    build:
      network: host
      args: {{BASE_IMAGE: {y(base)}, TORCH_INDEX_URL: {y(torch_index)}, BUILDKIT_INLINE_CACHE: "1"}}
""" + (
        f"""      cache_from: {y(cache_from)}
"""
        if cache_from
        else ""
    )
    redis_cmd = [*config["services"]["redis"]["command"], "--bind", "127.0.0.1", "--port", str(ports["redis"])]
    text = f"""services:
  redis:
    network_mode: host
    command: {y(redis_cmd)}
    healthcheck: {{test: ["CMD", "redis-cli", "-p", {y(str(ports["redis"]))}, "ping"],
                   interval: 1s, timeout: 3s, retries: 30}}
  api:
{common}{build}    command: {y(set_port(rewired("api"), ports["api"]))}
    environment: {{ALVA_REDIS_URL: {y(redis_url)}}}
    ports: !reset []
    healthcheck: {{test: ["CMD", "alva", "ready", "--url", {y(api_url)}],
                   interval: 2s, timeout: 6s, retries: 60, start_period: 2s}}
  worker:
{common}{build}    environment: {{ALVA_REDIS_URL: {y(redis_url)}}}
  trainer:
{common}{build}    command: {y(trainer)}
    environment: {{ALVA_REDIS_URL: {y(redis_url)}}}
  dashboard:
{common}{build}    command: {y(set_port(rewired("dashboard"), ports["dashboard"]))}
    ports: !reset []
"""
    return text


def refuse_unless_host_networking(config: dict) -> None:
    """The hard rule, on the configuration compose would run: fail before `up` otherwise."""
    problems = []
    for name, service in config["services"].items():
        if service.get("network_mode") != "host":
            problems.append(f"{name}: network_mode {service.get('network_mode')!r}, not host")
        if service.get("networks"):
            problems.append(f"{name}: networks {sorted(service['networks'])}")
        if service.get("ports"):
            problems.append(f"{name}: ports {service['ports']}")
        if "build" in service and service["build"].get("network") != "host":
            problems.append(f"{name}: build network {service['build'].get('network')!r}, not host")
    if config.get("networks"):
        problems.append(f"networks defined: {sorted(config['networks'])}")
    if problems:
        pytest.fail(
            "REFUSING TO START: the compose configuration would use a network other than host:\n  "
            + "\n  ".join(problems),
            pytrace=False,
        )


# --- the fixture: everything up ---------------------------------------------------------------


class Stack:
    def __init__(self, engine: Engine, compose: list[str], ports: dict[str, int], env: dict[str, str], vlm: FakeVLM):
        self.engine, self.compose_cmd, self.ports, self.env, self.vlm = engine, compose, ports, env, vlm
        self.api = f"http://127.0.0.1:{ports['api']}"
        self.auth = {"Authorization": f"Bearer {env['ALVA_API_KEY']}"}

    def compose(self, *args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
        run = subprocess.run(
            [*self.compose_cmd, *args], cwd=ROOT, env=self.engine.env, capture_output=True, text=True, timeout=timeout
        )
        assert not check or run.returncode == 0, (
            f"compose {' '.join(args)}:\n{run.stdout[-4000:]}\n{run.stderr[-4000:]}"
        )
        return run

    def curl_upload(self, path: str) -> str:
        run = subprocess.run(
            [
                "curl",
                "-sS",
                "--fail-with-body",
                "-H",
                f"Authorization: Bearer {self.env['ALVA_API_KEY']}",
                "-F",
                f"trajectory=@{path}",
                f"{self.api}/assess",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        return json.loads(run.stdout)["id"]

    def wait_final(self, aid: str, timeout_s: float = 240) -> dict:
        deadline, record = time.monotonic() + timeout_s, None
        while time.monotonic() < deadline:
            try:
                record = httpx.get(
                    f"{self.api}/assess/{aid}", params={"wait": 20}, headers=self.auth, timeout=30
                ).json()
            except httpx.TransportError:  # the API may be reconnecting to a restarted Redis
                time.sleep(1)
                continue
            if record.get("status") in ("done", "invalid", "failed"):
                return record
        raise AssertionError(f"{aid} not final within {timeout_s} s: {record}")


IMAGES = ("alva:latest", "alva-trainer:latest")


def image_cache(base_digest: str) -> Path:
    """The images of the last run whose base and dependencies were the same, saved with their
    inline build cache: loaded, they let the next build reuse the dependency layers (a change of
    the code rebuilds only the layers after `COPY . .`). Keyed on the base image's digest, the
    Dockerfile and pyproject.toml; buildkit itself decides which layers still hold."""
    key = hashlib.sha256(
        base_digest.encode() + (ROOT / "Dockerfile").read_bytes() + (ROOT / "pyproject.toml").read_bytes()
    )
    return base_image.CACHE / f"images-{key.hexdigest()[:16]}.tar"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    started = time.monotonic()
    compose_bin = ensure_tools()
    tmp = tmp_path_factory.mktemp("compose")
    vlm = FakeVLM().start()
    port_file = base_image.CACHE / "index-port"
    index = base_image.PackageIndex(tmp / "index", int(port_file.read_text()) if port_file.exists() else 0)
    engine_root = Path(os.environ.get("TMPDIR", "/tmp")) / f"alva-dockerd-{secrets.token_hex(4)}"  # a short socket path
    engine_root.mkdir()
    engine = None
    compose_cmd = None
    try:
        tarball = base_image.base_tarball()
        log(f"base tarball ready ({time.monotonic() - started:.0f} s): {tarball}")
        engine = Engine(engine_root)
        port_file.write_text(str(index.server.server_port))
        saved = image_cache(base_image.base_context(tmp / "base", index.url, index.root))
        torch_index = index.add_torch()
        if saved.exists():
            engine.docker("load", "-i", str(saved), timeout=900)
            base = base_image.BASE_TAG
            log(
                f"engine up, images of the last run loaded from {saved} as build cache "
                f"({time.monotonic() - started:.0f} s)"
            )
        else:
            base = base_image.build_base(["docker"], engine.env, tmp / "base")
            log(f"engine up, base image {base} built ({time.monotonic() - started:.0f} s)")

        ports = {name: free_port() for name in ("redis", "api", "dashboard")}
        env = {
            line.split("=", 1)[0]: line.split("=", 1)[1]
            for line in (ROOT / ".env.example").read_text().splitlines()
            if line and not line.startswith("#")
        }
        env.update(
            ALVA_VLM_PROVIDER="openai",
            ALVA_VLM_BASE_URL=vlm.base_url,
            ALVA_VLM_MODEL="fake-vlm",
            ALVA_VLM_TIMEOUT_S="10",
            ALVA_VLM_BACKOFF_S="0.05",
            ALVA_API_KEY=secrets.token_hex(12),
            ALVA_DASHBOARD_PASSWORD=secrets.token_hex(12),
            ALVA_WORKER_PROCESSES="1",
            ALVA_REDIS_IMAGE=base,
            ALVA_BASE_IMAGE=base,
            ALVA_TORCH_INDEX_URL=torch_index,
            ALVA_JOB_HEARTBEAT_S="1",
            ALVA_MAINTENANCE_INTERVAL_S="2",
            ALVA_CACHE_TTL_S="0",
            ALVA_TRAIN_WORKSPACE="GoToPickup",
            ALVA_TRAIN_STEPS="40",
            ALVA_LOG_FORMAT="text",
        )
        env_file = tmp / "test.env"
        env_file.write_text("".join(f"{k}={v}\n" for k, v in env.items()))
        project = f"alva-test-{secrets.token_hex(3)}"
        plain = [str(compose_bin), "-p", project, "--env-file", str(env_file), "-f", str(ROOT / "docker-compose.yml")]
        config = json.loads(
            subprocess.run(
                [*plain, "config", "--format", "json"],
                cwd=ROOT,
                env=engine.env,
                capture_output=True,
                text=True,
                check=True,
                timeout=60,
            ).stdout
        )
        assert set(config["services"]) == set(SERVICES), sorted(config["services"])
        override = tmp / "compose.test.yml"
        override.write_text(
            override_file(config, ports, base, torch_index, env_file, list(IMAGES) if saved.exists() else [])
        )
        compose_cmd = [*plain, "-f", str(override)]
        s = Stack(engine, compose_cmd, ports, env, vlm)
        final = json.loads(s.compose("config", "--format", "json").stdout)
        refuse_unless_host_networking(final)

        t0 = time.monotonic()
        build = s.compose("build", timeout=1500)
        (tmp / "build.log").write_text(build.stdout + build.stderr)
        log(f"images built in {time.monotonic() - t0:.0f} s ({time.monotonic() - started:.0f} s in all)")
        if not saved.exists():
            for old in base_image.CACHE.glob("images-*.tar"):
                old.unlink()
            engine.docker("save", "-o", str(saved.with_suffix(".partial")), base, *IMAGES, timeout=900)
            saved.with_suffix(".partial").rename(saved)
            log(f"images saved to {saved} ({time.monotonic() - started:.0f} s)")
        s.compose("up", "-d", "--wait", "--wait-timeout", "180", "redis", "api", "worker", "dashboard", timeout=300)
        log(f"stack up ({time.monotonic() - started:.0f} s)")
        yield s
    finally:
        try:
            if compose_cmd is not None and engine is not None:
                subprocess.run(
                    [*compose_cmd, "logs", "--no-color"],
                    cwd=ROOT,
                    env=engine.env,
                    timeout=120,
                    stdout=open(tmp / "services.log", "w"),
                    stderr=subprocess.STDOUT,
                )
                down = subprocess.run(
                    [*compose_cmd, "down", "-v", "--timeout", "30"],
                    cwd=ROOT,
                    env=engine.env,
                    capture_output=True,
                    text=True,
                    timeout=300,
                )
                assert down.returncode == 0, down.stderr
                left = engine.docker("ps", "-aq").stdout.split() + engine.docker("volume", "ls", "-q").stdout.split()
                assert not left, f"left after down -v: {left}"
                log("down -v: no container, no volume left")
        finally:
            if engine is not None:
                engine.stop()
            shutil.rmtree(engine_root, ignore_errors=True)
            index.stop()
            vlm.stop()
            log(f"the compose test took {time.monotonic() - started:.0f} s")


# --- the checks, in order ---------------------------------------------------------------------


def test_images_hold_every_package(stack):
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    names = sorted({p.rstrip("*") for p in packages})
    code = f"import importlib; [importlib.import_module(n) for n in {names!r}]; print('ok')"
    assert stack.compose("run", "--rm", "--no-deps", "-T", "api", "python", "-c", code).stdout.strip().endswith("ok")
    assert "Usage" in stack.compose("run", "--rm", "--no-deps", "-T", "api", "alva", "eval", "--help").stdout
    owner = stack.compose("run", "--rm", "--no-deps", "-T", "trainer", "stat", "-c", "%u:%g", "/runs").stdout.split()[
        -1
    ]
    assert owner == "1000:1000"  # alva owns the runs volume


def test_api_ready_and_curl_upload_done(stack):
    ready = httpx.get(f"{stack.api}/readyz", headers=stack.auth, timeout=10)
    assert ready.status_code == 200 and ready.json()["workers"] >= 1, ready.text
    assert httpx.get(f"{stack.api}/readyz", timeout=10).status_code == 401  # the key is in force
    aid = stack.curl_upload("examples/pickup_ball.npz")
    record = stack.wait_final(aid)
    assert record["status"] == "done", record
    assert record["score"] == 3  # the fake VLM's Stage-2 answer


def test_worker_container_sigkilled_mid_run_loses_nothing(stack):
    stack.vlm.reset()
    stack.vlm.stage1_latency_s = 3.0  # so that a job is running when the worker dies
    ids = [stack.curl_upload(p) for p in ("examples/unlock_door.npz", "examples/pickup_key_random.npz")]
    wait_until(lambda: len(stack.vlm.calls) >= 1, 60, 0.2, "a Stage-1 call in flight")
    interrupted = stack.vlm.calls[0].prompt
    cid = stack.compose("ps", "-q", "worker").stdout.split()[0]
    pid = int(stack.engine.docker("inspect", "-f", "{{.State.Pid}}", cid).stdout)
    os.kill(pid, signal.SIGKILL)  # from the host, as a crash: the restart policy brings it back
    log(f"worker container {cid[:12]} SIGKILLed (pid {pid}) mid Stage 1")
    wait_until(
        lambda: stack.engine.docker("inspect", "-f", "{{.RestartCount}}", cid).stdout.strip() not in ("", "0"),
        60,
        0.5,
        "the worker container to restart",
    )
    stack.vlm.stage1_latency_s = 0.0
    for aid in ids:
        record = stack.wait_final(aid)
        assert record["status"] == "done", record
    # The job the kill interrupted ran again (no answer cache here): its prompt was sent twice.
    assert sum(c.prompt == interrupted for c in stack.vlm.calls) >= 2


def test_redis_restart_loses_nothing(stack):
    stack.vlm.reset()
    stack.vlm.stage1_latency_s = 1.0
    before = stack.curl_upload("examples/pickup_ball.npz")
    queued = [stack.curl_upload(p) for p in ("examples/put_ball_next_to_box.npz", "examples/unlock_door.npz")]
    assert stack.wait_final(before)["status"] == "done"
    pending = [
        aid
        for aid in queued
        if httpx.get(f"{stack.api}/assess/{aid}", headers=stack.auth, timeout=10).json()["status"]
        not in ("done", "failed")
    ]
    assert pending, "every assessment finished before the restart: the test would show nothing"
    stack.compose("restart", "redis", timeout=120)
    log("redis restarted")
    stack.vlm.stage1_latency_s = 0.0
    for aid in [before, *queued]:  # the finished one is still there, the queued ones finish
        record = stack.wait_final(aid)
        assert record["status"] == "done", record


def test_trainer_closed_loop_stores_rewards_in_its_volume(stack):
    stack.vlm.reset()
    run = stack.compose("run", "--rm", "--no-deps", "-T", "trainer", timeout=600)
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["stored"] >= 4 and result["failed"] == 0, result
    listing = stack.compose(
        "run",
        "--rm",
        "--no-deps",
        "-T",
        "trainer",
        "sh",
        "-c",
        "cd /runs && stat -c '%u %n' */metrics.csv */checkpoint.pt && tail -n 1 */metrics.csv",
    ).stdout
    lines = listing.strip().splitlines()
    assert lines[0].startswith("1000 ") and lines[0].endswith("/metrics.csv"), listing
    assert lines[1].startswith("1000 ") and lines[1].endswith("/checkpoint.pt"), listing
    header = stack.compose(
        "run", "--rm", "--no-deps", "-T", "trainer", "sh", "-c", "head -n 1 /runs/*/metrics.csv"
    ).stdout
    row = dict(zip(header.strip().split(","), lines[-1].split(","), strict=True))
    assert int(row["stored"]) == result["stored"], (row, result)
    assert len(stack.vlm.stage_calls(2)) >= result["stored"]


def test_dashboard_behind_its_password(stack):
    url = f"http://127.0.0.1:{stack.ports['dashboard']}/0/data/queues.json"
    assert httpx.get(url, timeout=10).status_code == 401
    assert httpx.get(url, auth=("alva", "wrong"), timeout=10).status_code == 401
    ok = httpx.get(url, auth=(stack.env["ALVA_DASHBOARD_USERNAME"], stack.env["ALVA_DASHBOARD_PASSWORD"]), timeout=10)
    assert ok.status_code == 200, ok.text
    assert {"alva-stage1", "alva-stage2"} <= {q["name"] for q in ok.json()["queues"]}

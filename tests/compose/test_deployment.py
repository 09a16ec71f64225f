"""The compose deployment: the file validates, and its topology runs as processes on this machine.

There is no Docker engine here, so the containers themselves cannot run. Instead the test
reads the compose file as `docker compose config` renders it (with .env.example), and starts
each service's own command and environment as a process: Redis with the compose persistence
flags, the API, two workers, the trainer for a few episodes and the dashboard, rewired from the
compose network's host names to loopback ports, against the fake VLM.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from redis import Redis
from support import FAST_TRAINING, ROOT, wait_until

from alva.processes import Supervisor
from alva.redis_server import free_port, redis_binary

COMPOSE = shutil.which("docker-compose") or str(Path(sys.executable).parent / "docker-compose")
SERVICES_RUN_HERE = {"redis", "api", "worker", "trainer", "dashboard"}


def compose_config(*extra: str) -> dict:
    run = subprocess.run(
        [COMPOSE, "--env-file", ".env.example", *extra, "config", "--format", "json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def test_compose_file_validates():
    for profile in ([], ["--profile", "ollama"]):
        run = subprocess.run(
            [COMPOSE, "--env-file", ".env.example", *profile, "config", "-q"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 0, run.stderr
    services = compose_config()["services"]
    assert set(services) == SERVICES_RUN_HERE  # ollama only with its profile
    assert set(compose_config("--profile", "ollama")["services"]) == SERVICES_RUN_HERE | {"ollama", "ollama-pull"}
    # Only loopback is published; Redis is not published at all.
    assert "ports" not in services["redis"]
    for name in ("api", "dashboard"):
        assert all(p["host_ip"] == "127.0.0.1" for p in services[name]["ports"])
    assert services["api"]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert services["trainer"]["depends_on"]["api"]["condition"] == "service_healthy"
    assert services["redis"]["volumes"][0]["source"] == "redis-data"


def rewire(args: list[str], urls: dict[str, str], ports: dict[str, int]) -> list[str]:
    """A compose command, pointed at this machine: host names to loopback URLs, ports to free ones."""
    out = []
    for arg in args:
        arg = arg.replace("$$", "$")  # compose's escape of a literal $
        for host, url in urls.items():
            arg = arg.replace(host, url)
        out.append(arg)
    for flag, value in (("--host", "127.0.0.1"), ("--bind", "127.0.0.1")):
        if flag in out:
            out[out.index(flag) + 1] = value
    if "--port" in out and ports.get("port"):
        out[out.index("--port") + 1] = str(ports["port"])
    return out


def as_process(args: list[str]) -> list[str]:
    """Run the image's entry points from this virtual environment."""
    bin_dir = Path(sys.executable).parent
    if args[0] in ("alva", "rq-dashboard"):
        return [str(bin_dir / args[0]), *args[1:]]
    return args


@pytest.mark.timeout(240)
def test_compose_topology_as_processes(fake_vlm, tmp_path):
    services = compose_config()["services"]
    env_file = dict(
        line.split("=", 1)
        for line in (ROOT / ".env.example").read_text().splitlines()
        if line and not line.startswith("#")
    )
    base = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    base["PATH"] = f"{Path(sys.executable).parent}:{base['PATH']}"
    base.update(env_file)
    base.update(
        ALVA_VLM_PROVIDER="openai",
        ALVA_VLM_BASE_URL=fake_vlm.base_url,
        ALVA_VLM_MODEL="fake-vlm",
        ALVA_WORKER_PROCESSES="1",
        ALVA_TRAIN_STEPS="40",
        ALVA_TRAIN_WORKSPACE="GoToPickup",
        ALVA_VLM_TIMEOUT_S="5",
        ALVA_VLM_BACKOFF_S="0.05",
    )
    api_key = base["ALVA_API_KEY"]
    ports = {"redis": free_port(), "api": free_port(), "dashboard": free_port()}
    urls = {
        "redis://redis:6379/0": f"redis://127.0.0.1:{ports['redis']}/0",
        "http://api:8000": f"http://127.0.0.1:{ports['api']}",
        "/runs": str(tmp_path / "runs"),
        "/data": str(tmp_path / "redis"),
    }
    (tmp_path / "redis").mkdir()
    supervisor = Supervisor(grace_s=20)
    logs = open(tmp_path / "services.log", "w")
    try:
        redis_cmd = rewire(services["redis"]["command"], urls, {})
        assert redis_cmd[0] == "redis-server"
        supervisor.start(
            "redis",
            [redis_binary(), *redis_cmd[1:], "--port", str(ports["redis"]), "--bind", "127.0.0.1"],
            base,
            log=logs,
        )
        redis_url = urls["redis://redis:6379/0"]
        wait_until(lambda: _pings(redis_url), 20, 0.1, "redis")
        assert Redis.from_url(redis_url).config_get("appendonly") == {"appendonly": "yes"}

        def env_of(name):  # .env, then the service's own environment, rewired
            return base | {k: urls.get(str(v), str(v)) for k, v in (services[name].get("environment") or {}).items()}

        api = rewire(services["api"]["command"], urls, {"port": ports["api"]})
        supervisor.start("api", as_process(api), env_of("api"), log=logs)
        for i in range(2):  # `docker compose up --scale worker=2`
            supervisor.start(
                f"worker {i}", as_process(rewire(services["worker"]["command"], urls, {})), env_of("worker"), log=logs
            )
        dashboard = rewire(services["dashboard"]["command"], urls, {"port": ports["dashboard"]})
        supervisor.start("dashboard", as_process(dashboard), env_of("dashboard"), log=logs)

        health = services["api"]["healthcheck"]["test"][1:]  # the compose health check, ["alva", "ready", ...]
        health = as_process(rewire(health, {"http://127.0.0.1:8000": urls["http://api:8000"]}, {}))
        wait_until(
            lambda: subprocess.run(health, env=env_of("api"), capture_output=True).returncode == 0,
            60,
            0.5,
            "the api health check",
        )
        assert httpx.get(urls["http://api:8000"] + "/readyz").status_code == 401  # the key of .env.example is in force
        ready = httpx.get(urls["http://api:8000"] + "/readyz", headers={"Authorization": f"Bearer {api_key}"}).json()
        assert ready["workers"] == 2

        trainer = rewire(services["trainer"]["command"], urls, {})
        assert trainer[:2] == ["sh", "-c"]
        trainer[2] += " " + " ".join(f"--set '{item}'" for item in FAST_TRAINING)
        run = subprocess.run(trainer, env=env_of("trainer"), capture_output=True, text=True, timeout=180)
        assert run.returncode == 0, run.stdout + run.stderr
        result = json.loads(run.stdout.strip().splitlines()[-1])
        assert result["stored"] >= 4 and result["failed"] == 0
        run_dirs = list((tmp_path / "runs").iterdir())
        assert len(run_dirs) == 1 and (run_dirs[0] / "metrics.csv").exists()
        with (run_dirs[0] / "metrics.csv").open() as f:
            assert int(list(csv.DictReader(f))[-1]["stored"]) == result["stored"]
        assert len(fake_vlm.stage_calls(2)) >= result["stored"]

        queues = f"http://127.0.0.1:{ports['dashboard']}/0/data/queues.json"
        assert httpx.get(queues, timeout=10).status_code == 401  # basic auth, from the compose environment
        dashboard_env = env_of("dashboard")
        page = httpx.get(
            queues, auth=(dashboard_env["RQ_DASHBOARD_USERNAME"], dashboard_env["RQ_DASHBOARD_PASSWORD"]), timeout=10
        ).json()
        assert {"alva-stage1", "alva-stage2"} <= {q["name"] for q in page["queues"]}
    finally:
        supervisor.stop()
        logs.close()


def _pings(url: str) -> bool:
    try:
        return Redis.from_url(url, socket_connect_timeout=0.5).ping()
    except Exception:
        return False

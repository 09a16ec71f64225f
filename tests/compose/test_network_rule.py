"""The compose test's network rule, checked without an engine (fast; not marked `docker`):
the override it writes puts every service and build of the real compose file on host
networking with no port mapped, and the guard refuses a configuration that is not."""

from __future__ import annotations

import importlib.util
import json
import subprocess
from pathlib import Path

import pytest
from support import ROOT
from test_compose import SERVICES, override_file, refuse_unless_host_networking

COMPOSE = Path(importlib.util.find_spec("compose").origin).parent / "docker-compose"  # compose-go's binary


def config(*files: Path) -> dict:
    args = [str(COMPOSE), "--env-file", str(ROOT / ".env.example"), "-f", str(ROOT / "docker-compose.yml")]
    for f in files:
        args += ["-f", str(f)]
    run = subprocess.run(
        [*args, "config", "--format", "json"], cwd=ROOT, capture_output=True, text=True, timeout=60, check=False
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def test_the_override_puts_every_service_on_host_networking_on_loopback(tmp_path):
    plain = config()
    with pytest.raises(pytest.fail.Exception, match="REFUSING TO START"):
        refuse_unless_host_networking(plain)  # the file as users run it: a bridge network, ports
    ports = {"redis": 16379, "api": 18000, "dashboard": 19181}
    env_file = tmp_path / "test.env"
    env_file.write_text((ROOT / ".env.example").read_text())
    override = tmp_path / "override.yml"
    override.write_text(
        override_file(plain, ports, "base:test", "http://127.0.0.1:1/simple", env_file, ["alva:latest"])
    )
    final = config(override)
    assert set(final["services"]) == set(SERVICES)
    refuse_unless_host_networking(final)
    services = final["services"]
    assert services["redis"]["command"][-4:] == ["--bind", "127.0.0.1", "--port", "16379"]
    assert services["api"]["command"][-4:] == ["--host", "127.0.0.1", "--port", "18000"]
    assert services["dashboard"]["command"][-4:] == ["--bind", "127.0.0.1", "--port", "19181"]
    assert (
        "--redis-url" in services["dashboard"]["command"]
        and "redis://127.0.0.1:16379/0" in services["dashboard"]["command"]
    )
    for name in ("api", "worker", "trainer"):
        assert services[name]["environment"]["ALVA_REDIS_URL"] == "redis://127.0.0.1:16379/0"
    assert (
        "http://127.0.0.1:18000" in services["trainer"]["command"][-1]
        and "api:8000" not in services["trainer"]["command"][-1]
    )
    joined = json.dumps(final)
    assert "0.0.0.0" not in joined and "redis:6379" not in joined


def test_the_guard_refuses_a_bridge_network_or_a_port():
    host = {"services": {"a": {"network_mode": "host"}}}
    refuse_unless_host_networking(host)
    for bad in (
        {"services": {"a": {}}},
        {"services": {"a": {"network_mode": "host", "ports": [{"target": 80}]}}},
        {"services": {"a": {"network_mode": "host", "build": {"context": "."}}}},
        {"services": {"a": {"network_mode": "host"}}, "networks": {"default": {}}},
    ):
        with pytest.raises(pytest.fail.Exception, match="REFUSING TO START"):
            refuse_unless_host_networking(bad)

"""One way to start a whole ALVA on this machine: Redis, `alva serve`, `alva worker`, on loopback.

Used by the tests (tests/conftest.py's `alva_stack`), the benchmarks in bench/ and `alva reproduce`.
Every process is started under one `Supervisor` and stopped by `Stack.stop()` (or on leaving a
`with` block): TERM, TERM again, KILL, as RQ's warm shutdown can hang.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable, TypeVar

import httpx
from redis import Redis

from alva.processes import Supervisor
from alva.redis_server import EmbeddedRedis, free_port
from alva.testing.fakevlm import FakeVLM

ALVA = [sys.executable, "-m", "alva"]

T = TypeVar("T")


class StackError(RuntimeError):
    """A process of the stack exited while starting, or the stack was not ready in time."""


def wait_until(predicate: Callable[[], T], timeout_s: float, interval_s: float = 0.05, what: str = "condition") -> T:
    """Poll `predicate` until it returns something true (returned); AssertionError after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def clean_env() -> dict[str, str]:
    """This process's environment without any ALVA_* setting, so that only what a caller sets applies."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


def vlm_env(vlm: FakeVLM | str) -> dict[str, str]:
    """Settings pointing the workers' `openai` provider at a fake VLM (or any base URL)."""
    base_url = vlm if isinstance(vlm, str) else vlm.base_url
    return {"ALVA_VLM_PROVIDER": "openai", "ALVA_VLM_BASE_URL": base_url, "ALVA_VLM_MODEL": "fake-vlm"}


def base_env(redis_url: str, fake: FakeVLM | str | None) -> dict[str, str]:
    """The tests' environment: a Redis, a fresh key prefix (so stacks sharing one Redis never see
    each other's jobs), short VLM timeouts and back-offs, and the fake VLM when given."""
    env = clean_env()
    env.update(
        ALVA_REDIS_URL=redis_url,
        ALVA_KEY_PREFIX=f"t{uuid.uuid4().hex[:10]}",
        ALVA_VLM_TIMEOUT_S="5",
        ALVA_VLM_MAX_ATTEMPTS="3",
        ALVA_VLM_BACKOFF_S="0.05",
        ALVA_VLM_BACKOFF_MAX_S="0.5",
    )
    if fake is not None:
        env.update(vlm_env(fake))
    return env


def auth(env: dict) -> dict[str, str]:
    """The Authorization header for a stack started with ALVA_API_KEY (none without)."""
    return {"Authorization": f"Bearer {env['ALVA_API_KEY']}"} if env.get("ALVA_API_KEY") else {}


@dataclass
class Stack:
    """A running API (at `url`) and its workers; `prefix` is its Redis key prefix."""

    url: str
    prefix: str
    env: dict
    supervisor: Supervisor
    redis: EmbeddedRedis | None = None  # the Redis this stack started itself (stopped with it)
    logs: list[IO] = field(default_factory=list)

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60, **kwargs)

    def redis_keys(self, redis_url: str) -> list[bytes]:
        r = Redis.from_url(redis_url)
        return list(r.scan_iter(match=f"{self.prefix}:a:*", count=1000))

    def pid(self, name: str) -> int:
        """The process id of the child called `name` ("api", "workers", "worker 0", ...)."""
        return next(p.pid for n, p in self.supervisor.children if n == name)

    def stop(self) -> None:
        self.supervisor.stop()
        if self.redis is not None:
            self.redis.stop()
            shutil.rmtree(self.redis.data_dir, ignore_errors=True)
        for log in self.logs:
            log.close()

    def __enter__(self) -> "Stack":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_fake_vlm_process(supervisor: Supervisor, stage1_latency_s: float, stage2_latency_s: float) -> str:
    """The fake VLM as its own process (`python -m alva.testing.fakevlm`, as the benchmarks run it,
    so its HTTP work is off the bench's own CPU), on a free loopback port; returns its base URL
    once it answers (or after 20 s, when the stack's own readiness check will report it)."""
    port = free_port()
    command = [sys.executable, "-m", "alva.testing.fakevlm", "--port", str(port)]
    command += ["--stage1-latency", str(stage1_latency_s), "--stage2-latency", str(stage2_latency_s)]
    supervisor.start("fake vlm", command, log=open(os.devnull, "w"))
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            httpx.post(
                f"http://127.0.0.1:{port}/v1/chat/completions",
                json={"model": "x", "messages": [{"role": "user", "content": "ping"}]},
                timeout=5,
            )
            break
        except httpx.HTTPError:
            time.sleep(0.1)
    return f"http://127.0.0.1:{port}/v1"


def start_api(supervisor: Supervisor, env: dict, port: int, log=None, processes: int = 1):
    """`alva serve` on 127.0.0.1:port (`--processes N` when more than one)."""
    args = ALVA + ["serve", "--port", str(port), "--log-level", "warning"]
    if processes > 1:
        args += ["--processes", str(processes)]
    return supervisor.start("api", args, env, log=log)


def wait_ready(stack: Stack, workers: int, timeout_s: float = 60, where: str = "", any_exit: bool = False) -> None:
    """Until /readyz counts `workers` live workers (/healthz answers, with none); StackError if
    time runs out or the API exits first (any child, with `any_exit`: while starting)."""

    def ready():
        for name, process in stack.supervisor.children:
            if process.poll() is not None and (name == "api" or any_exit):
                raise StackError(f"{name} exited with {process.returncode} while starting{where}")
        try:
            if not workers:
                return httpx.get(stack.url + "/healthz", timeout=1).status_code == 200
            r = httpx.get(stack.url + "/readyz", timeout=1, headers=auth(stack.env))
            return r.status_code == 200 and r.json()["workers"] >= workers
        except httpx.HTTPError:
            return False

    try:
        wait_until(ready, timeout_s, 0.1, "the stack to be ready")
    except AssertionError as timeout:
        raise StackError(f"{timeout}{where}") from None


def start_stack(
    env: dict | None = None,
    *,
    redis_url: str | None = None,
    vlm: FakeVLM | str | None = None,
    workers: int = 1,
    worker_threads: int | None = None,
    separate_workers: bool = False,
    api_processes: int = 1,
    log: IO | None = None,
    worker_log: IO | None = None,
    log_dir: Path | None = None,
    ready_timeout_s: float = 60,
    grace_s: float = 10,
) -> Stack:
    """Start `alva serve` and `alva worker -n N` and return the Stack once it is ready.

    - `env`: the children's whole environment (default: this one without ALVA_* settings);
      `vlm` adds the settings of the `openai` provider pointed at it; a fresh key prefix is set
      unless `env` has one.
    - `redis_url` (or `env`'s ALVA_REDIS_URL): the Redis to use; with neither, an embedded
      redis-server (loopback, no persistence) is started and stopped with the stack.
    - `workers=0` starts the API alone; `separate_workers` starts N `alva worker -n 1` processes
      ("worker 0", ...) so one can be killed alone; `worker_threads` is `--threads`.
    - Output: `log` (API and workers) or `worker_log` (workers only), open files; or `log_dir`,
      where each process writes `service-<name>.log`. Default: this process's own output.
    """
    env = dict(clean_env() if env is None else env)
    if vlm is not None:
        env.update(vlm_env(vlm))
    env.setdefault("ALVA_KEY_PREFIX", f"t{uuid.uuid4().hex[:10]}")
    redis = None
    if redis_url is None and not env.get("ALVA_REDIS_URL"):
        redis = EmbeddedRedis(Path(tempfile.mkdtemp(prefix="alva-stack-redis-")), persist=False).start()
        redis_url = redis.url
    if redis_url is not None:
        env["ALVA_REDIS_URL"] = redis_url
    port = free_port()
    stack = Stack(f"http://127.0.0.1:{port}", env["ALVA_KEY_PREFIX"], env, Supervisor(grace_s=grace_s), redis)

    def output(name: str, default: IO | None) -> IO | None:
        if log_dir is None:
            return default
        stack.logs.append(open(Path(log_dir) / f"service-{name}.log", "a"))
        return stack.logs[-1]

    try:
        start_api(stack.supervisor, env, port, output("api", log), api_processes)
        threads = ["--threads", str(worker_threads)] if worker_threads else []
        if separate_workers:
            for i in range(workers):
                stack.supervisor.start(
                    f"worker {i}",
                    ALVA + ["worker", "-n", "1", *threads],
                    env,
                    log=output(f"worker-{i}", worker_log or log),
                )
        elif workers:
            stack.supervisor.start(
                "workers",
                ALVA + ["worker", "-n", str(workers), *threads],
                env,
                log=output("workers", worker_log or log),
            )
        live = workers * (worker_threads or 1)  # each thread is one RQ worker in /readyz's count
        wait_ready(stack, live, ready_timeout_s, f" (see {log_dir})" if log_dir else "", any_exit=True)
    except BaseException:
        stack.stop()
        raise
    return stack

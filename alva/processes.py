"""Supervising child processes: `alva up` (Redis, API, workers) and `alva worker -n N`.

Children run in their own sessions, so a Ctrl-C in the terminal reaches the supervisor only,
which then stops them in order: SIGTERM (RQ's warm shutdown: finish the current job), a second
SIGTERM after half the grace period (RQ's cold shutdown, since warm shutdown can hang), SIGKILL
at the end of it. Every child is gone within `grace_s` of the stop.
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Linux: the child gets SIGTERM when its supervisor dies, even by SIGKILL, so none is orphaned."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Supervisor:
    grace_s: float = 20.0
    children: list[tuple[str, subprocess.Popen]] = field(default_factory=list)
    _stop_requested: bool = False

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None, log=None) -> subprocess.Popen:
        """Start a child; `log`, an open file, takes its stdout and stderr (default: ours)."""
        process = subprocess.Popen(
            args, env=env, start_new_session=True, stdout=log, stderr=log, preexec_fn=die_with_parent
        )
        self.children.append((name, process))
        return process

    def _request_stop(self, signum, frame) -> None:
        self._stop_requested = True

    def wait(self) -> int:
        """Block until a signal or a child's exit; then stop everything. Returns an exit code."""
        previous = {s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        code = 0
        try:
            while not self._stop_requested:
                exited = [(n, p) for n, p in self.children if p.poll() is not None]
                if exited:
                    name, process = exited[0]
                    print(f"alva: {name} exited with code {process.returncode}; stopping the rest", file=sys.stderr)
                    code = process.returncode or 1
                    break
                time.sleep(0.2)
        finally:
            self.stop()
            for s, handler in previous.items():
                signal.signal(s, handler)
        return code

    def stop(self) -> None:
        """TERM, TERM again, KILL: every child is gone within grace_s."""
        deadline = time.monotonic() + self.grace_s
        for until in (deadline - self.grace_s / 2, deadline):  # the first TERM, then the second
            for _, process in self.children:
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)
            while time.monotonic() < until and any(p.poll() is None for _, p in self.children):
                time.sleep(0.05)
        for _, process in self.children:
            if process.poll() is None:
                process.kill()
            process.wait()


def descendants(pid: int) -> list[int]:
    """Every process below `pid` (Linux /proc), children first: for checks that none is left."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found

"""A small, thread-safe HTTP client of the service for the evaluation runs.

Transient trouble (connection errors, timeouts, 429 honouring Retry-After, 5xx) is retried with
exponential back-off; a refusal (4xx) is returned to the caller as `Refused`; a wrong API key
(401) is `AuthError`, which stops a run (no retry can fix it).
"""

from __future__ import annotations

import json
import random
import threading
import time
from pathlib import Path

import httpx


class ServiceError(Exception):
    pass


class Unreachable(ServiceError):
    """The service did not answer usefully after every retry."""


class AuthError(ServiceError):
    """401: a missing or wrong API key."""


class Refused(ServiceError):
    """A 4xx other than 401 (and 404 on GET): the request itself is at fault."""

    def __init__(self, status: int, detail: str):
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail", response.text))
    except ValueError:
        return response.text[:500]


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


class ServiceClient:
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        attempts: int = 6,
        backoff_s: float = 1.0,
        backoff_max_s: float = 30.0,
        request_timeout_s: float = 60.0,
        max_connections: int = 32,
        transport: httpx.BaseTransport | None = None,
    ):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.url = url.rstrip("/")
        self.attempts = max(1, attempts)
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.request_timeout_s = request_timeout_s
        self._http = httpx.Client(
            base_url=self.url,
            headers=headers,
            timeout=request_timeout_s,
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
            transport=transport,
        )
        self.counts = {"posts": 0, "retries": 0}
        self._lock = threading.Lock()

    def close(self) -> None:
        self._http.close()

    def _count(self, key: str) -> None:
        with self._lock:
            self.counts[key] = self.counts.get(key, 0) + 1

    def _request(self, method: str, path: str, stop: threading.Event | None = None, **kwargs) -> httpx.Response:
        last = "no attempt"
        for attempt in range(self.attempts):
            if attempt:
                self._count("retries")
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                last = f"{exc.__class__.__name__}: {exc}"
                wait = None
            else:
                if response.status_code == 401:
                    raise AuthError(_detail(response))
                if response.status_code == 429 or response.status_code >= 500:
                    last = f"HTTP {response.status_code}: {_detail(response)}"
                    wait = _retry_after(response)
                else:
                    return response
            if attempt + 1 < self.attempts:
                delay = wait if wait is not None else self.backoff_s * 2**attempt * (0.5 + random.random())
                delay = min(delay, self.backoff_max_s)
                if stop is not None:
                    if stop.wait(delay):
                        break
                else:
                    time.sleep(delay)
        raise Unreachable(f"{method} {self.url}{path} failed after {self.attempts} attempts: {last}")

    # --- assessments --------------------------------------------------------------------
    def post_assess(self, npz_path: Path, options: dict, stop: threading.Event | None = None) -> dict:
        """POST /assess with the trajectory's .npz; the 202 body, or Refused."""
        files = {"trajectory": (Path(npz_path).name, Path(npz_path).read_bytes(), "application/octet-stream")}
        self._count("posts")
        response = self._request("POST", "/assess", stop, files=files, data={"options": json.dumps(options)})
        if response.status_code != 202:
            raise Refused(response.status_code, _detail(response))
        return response.json()

    def get_assess(self, aid: str, wait_s: float = 0, stop: threading.Event | None = None) -> dict | None:
        """The assessment, or None on 404 (never existed or expired)."""
        return self._get(f"/assess/{aid}", wait_s, stop)

    # --- comparisons --------------------------------------------------------------------
    def post_compare(self, a: str, b: str, metadata=None, stop: threading.Event | None = None) -> dict:
        self._count("posts")
        response = self._request("POST", "/compare", stop, json={"a": a, "b": b, "metadata": metadata})
        if response.status_code != 202:
            raise Refused(response.status_code, _detail(response))
        return response.json()

    def get_compare(self, cid: str, wait_s: float = 0, stop: threading.Event | None = None) -> dict | None:
        return self._get(f"/compare/{cid}", wait_s, stop)

    def _get(self, path: str, wait_s: float, stop) -> dict | None:
        params = {"wait": round(wait_s, 3)} if wait_s > 0 else None
        response = self._request("GET", path, stop, params=params, timeout=self.request_timeout_s + wait_s)
        if response.status_code == 404:
            return None
        if response.status_code != 200:
            raise Refused(response.status_code, _detail(response))
        return response.json()

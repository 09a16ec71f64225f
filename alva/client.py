"""The Python client of the ALVA service: the one client `alva assess`, the trainer and `alva eval` use.

    from alva.client import Client

    with Client("http://127.0.0.1:8000") as alva:             # or Client() to read ALVA_URL
        accepted = alva.submit(frames=frames, actions=actions, instruction="go to the red ball")
        result = alva.wait(accepted["id"], timeout_s=300)
        print(result["status"], result["score"])

One back-off policy for every request: connection errors, timeouts, 429 and 5xx are retried up to
`attempts` times with exponential, jittered delays that never undercut the server's `Retry-After`;
a `stop` event (the trainer's or the harness's cancellation) ends a wait at once. Every
submission (assessment, stream, comparison) carries an `Idempotency-Key`, the same on each of its
retries, so a retry after a lost answer never creates a second record. Failures are exceptions:
`Unreachable` (nothing useful came back after every attempt), `AuthError` (401/403: no retry can
fix a key), `Refused` (any other 4xx: the request itself is at fault, `status` and `detail` say
why), `WaitTimeout` and `BadInput` (a local problem, nothing was sent).

The service's URL comes from `ALVA_URL`; `ALVA_SERVICE_URL`, its name before, still works with a
DeprecationWarning.
"""

from __future__ import annotations

import base64
import io
import json
import mimetypes
import os
import random
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from alva.store import FINAL_STATUSES

__all__ = [
    "FINAL_STATUSES",
    "URL_ENV",
    "DEFAULT_URL",
    "Client",
    "ClientError",
    "BadInput",
    "Unreachable",
    "AuthError",
    "Refused",
    "WaitTimeout",
    "Backoff",
    "default_url",
    "write_npz",
]

URL_ENV = "ALVA_URL"
DEPRECATED_URL_ENV = "ALVA_SERVICE_URL"  # the trainer's and `alva assess`'s name before ALVA_URL
DEFAULT_URL = "http://127.0.0.1:8000"
IDEMPOTENCY_HEADER = "Idempotency-Key"
VIDEO_SUFFIXES = {".mp4", ".avi", ".webm", ".mkv", ".mov", ".m4v"}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


def default_url(warn: Callable[[str], None] | None = None) -> str:
    """`ALVA_URL`, else the deprecated `ALVA_SERVICE_URL` (with a DeprecationWarning, or `warn(message)`
    when given, for a command line), else http://127.0.0.1:8000."""
    if os.environ.get(URL_ENV):
        return os.environ[URL_ENV]
    if os.environ.get(DEPRECATED_URL_ENV):
        message = f"{DEPRECATED_URL_ENV} is deprecated; set {URL_ENV} instead"
        if warn is not None:
            warn(message)
        else:
            warnings.warn(message, DeprecationWarning, stacklevel=2)
        return os.environ[DEPRECATED_URL_ENV]
    return DEFAULT_URL


# --- errors ---------------------------------------------------------------------------------
class ClientError(Exception):
    """Anything the client could not do."""


class BadInput(ClientError, ValueError):
    """The input is unusable before anything is sent (a missing file, frames of the wrong shape)."""


class Unreachable(ClientError):
    """The service did not answer usefully after every attempt (connection errors, timeouts, 429, 5xx).

    `retry_after` is the last `Retry-After` the service sent, in seconds, or None.
    """

    def __init__(self, message: str, retry_after: float | None = None):
        super().__init__(message)
        self.retry_after = retry_after


class AuthError(ClientError):
    """401 or 403: a missing or wrong API key."""

    def __init__(self, status: int, detail: str):
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail = status, detail


class Refused(ClientError):
    """A 4xx other than 401/403 (and 429): the request itself is at fault; `detail` names the field."""

    def __init__(self, status: int, detail: str):
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail = status, detail


class WaitTimeout(ClientError):
    """`wait` ran out of time before the record reached a final status (it is still being worked on)."""


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail", response.text))
    except (ValueError, AttributeError):
        return response.text[:500]


def _retry_after(response: httpx.Response) -> float | None:
    try:
        return float(response.headers.get("retry-after"))
    except (TypeError, ValueError):
        return None


class Backoff:
    """The one back-off policy: `base * 2**attempt`, jittered (x0.5 to x1.5), capped at `max_s`,
    and never shorter than the server's `Retry-After` (itself capped at `max_s`)."""

    def __init__(self, base_s: float = 1.0, max_s: float = 30.0):
        self.base_s, self.max_s = base_s, max_s

    def delay(self, attempt: int, retry_after: float | None = None) -> float:
        """Seconds to wait before retry number `attempt + 1` (attempt 0 is the first retry)."""
        wait = min(self.max_s, self.base_s * 2 ** max(0, attempt)) * (0.5 + random.random())
        if retry_after is not None:
            wait = max(wait, min(retry_after, self.max_s))
        return wait


# --- the .npz format ------------------------------------------------------------------------
def write_npz(
    frames,
    actions: Sequence[str],
    instruction: str | None = None,
    path: Path | str | None = None,
    compress: bool = True,
) -> bytes:
    """A trajectory in the service's `.npz` format: frames uint8 [T+1,H,W,3], actions [T] str,
    instruction (optional); no object arrays; compressed unless `compress=False`. Written to
    `path` too when given."""
    frames = np.asarray(np.stack(frames) if isinstance(frames, (list, tuple)) else frames, dtype=np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) != len(actions) + 1:
        raise BadInput(f"frames: need uint8 [T+1,H,W,3] for T actions, got {frames.shape} for {len(actions)} actions")
    arrays = {"frames": frames, "actions": np.array(list(actions), dtype=str)}
    if instruction is not None:
        arrays["instruction"] = np.array(instruction)
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    data = buf.getvalue()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
    return data


def _png(frame) -> bytes:
    """One RGB frame (uint8 [H,W,3]) as PNG bytes."""
    import cv2

    ok, encoded = cv2.imencode(".png", cv2.cvtColor(np.asarray(frame, dtype=np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise BadInput("frames: a frame could not be encoded as PNG; give uint8 [H,W,3] RGB arrays")
    return encoded.tobytes()


def _image_part(i: int, frame) -> tuple[str, bytes, str]:
    """A multipart `frames` part from an RGB array, PNG/JPEG bytes, or an image file's path."""
    if isinstance(frame, (str, Path)):
        path = Path(frame)
        return path.name, path.read_bytes(), mimetypes.guess_type(path.name)[0] or "image/png"
    if isinstance(frame, (bytes, bytearray)):
        return f"{i}.png", bytes(frame), "image/jpeg" if bytes(frame[:2]) == b"\xff\xd8" else "image/png"
    return f"{i}.png", _png(frame), "image/png"


def _file_part(source, name: str, mime: str) -> tuple[str, bytes, str]:
    if isinstance(source, (bytes, bytearray)):
        return name, bytes(source), mime
    path = Path(source)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    return path.name, path.read_bytes(), mimetypes.guess_type(path.name)[0] or mime


# --- the client -----------------------------------------------------------------------------
class Client:
    """A thread-safe, synchronous client of one ALVA service.

    `url` defaults to `ALVA_URL`; `api_key` is sent as a bearer token. `attempts` bounds the tries
    of each request (1: no retry, for callers that schedule their own, like the trainer);
    `backoff_s`/`backoff_max_s` shape the delays between them (see `Backoff`). `stop`, here or on
    a call, is a `threading.Event` that ends any back-off or wait when set. `transport` is
    httpx's, for tests.
    """

    def __init__(
        self,
        url: str | None = None,
        api_key: str | None = None,
        *,
        attempts: int = 6,
        backoff_s: float = 1.0,
        backoff_max_s: float = 30.0,
        request_timeout_s: float = 60.0,
        max_connections: int = 32,
        stop: threading.Event | None = None,
        transport: httpx.BaseTransport | None = None,
    ):
        self.url = (url or default_url()).rstrip("/")
        self.attempts = max(1, attempts)
        self.backoff = Backoff(backoff_s, backoff_max_s)
        self.request_timeout_s = request_timeout_s
        self.stop = stop
        self.counts = {"posts": 0, "retries": 0}
        self._lock = threading.Lock()
        self._http = httpx.Client(
            base_url=self.url,
            headers={"Authorization": f"Bearer {api_key}"} if api_key else {},
            timeout=request_timeout_s,
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
            transport=transport,
        )

    def close(self) -> None:
        """Close the connections."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the one request loop ---------------------------------------------------------------
    def _count(self, key: str) -> None:
        with self._lock:
            self.counts[key] += 1

    def _request(
        self, method: str, path: str, stop: threading.Event | None = None, replayable: bool = True, **kwargs
    ) -> httpx.Response:
        """One request with the back-off policy. A `replayable=False` request (appending steps) is
        retried only when it cannot have been applied: no connection, or a 429/503 answer."""
        stop = stop or self.stop
        last, retry_after = "no attempt", None
        for attempt in range(self.attempts):
            if attempt:
                self._count("retries")
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                last, retry_after = f"{type(exc).__name__}: {exc}", None
                if not replayable and not isinstance(exc, httpx.ConnectError):
                    break
            else:
                status = response.status_code
                if status in (401, 403):
                    raise AuthError(status, _detail(response))
                if status != 429 and status < 500:
                    return response
                last, retry_after = f"HTTP {status}: {_detail(response)}", _retry_after(response)
                if not replayable and status not in (429, 503):
                    break
            if attempt + 1 < self.attempts:
                delay = self.backoff.delay(attempt, retry_after)
                if stop is not None:
                    if stop.wait(delay):
                        last += " (stopped)"
                        break
                else:
                    time.sleep(delay)
        raise Unreachable(
            f"the service at {self.url} cannot be reached: {method} {path} failed after "
            f"{self.attempts} attempt(s): {last}",
            retry_after,
        )

    def _expect(self, response: httpx.Response, *statuses: int) -> dict:
        if response.status_code not in statuses:
            raise Refused(response.status_code, _detail(response))
        return response.json()

    def _create(self, path: str, stop, idempotency_key: str | None, status: int = 202, **kwargs) -> dict:
        """POST a new record with one Idempotency-Key for all its retries."""
        self._count("posts")
        headers = {IDEMPOTENCY_HEADER: idempotency_key or uuid.uuid4().hex}
        return self._expect(self._request("POST", path, stop, headers=headers, **kwargs), status)

    # --- assessments ------------------------------------------------------------------------
    def submit(
        self,
        trajectory: Path | str | bytes | None = None,
        *,
        frames=None,
        actions: Sequence[str] | str | None = None,
        instruction: str | None = None,
        video: Path | str | bytes | None = None,
        options: dict | None = None,
        as_json: bool = False,
        idempotency_key: str | None = None,
        stop: threading.Event | None = None,
    ) -> dict:
        """POST /assess; the 202 body (`id`, `num_frames`, `num_segments`, ...).

        Give one of: `trajectory`, an `.npz` (its path or bytes); `frames`, an RGB array
        [T+1,H,W,3] (sent as one `.npz`) or a list of image files / PNG or JPEG bytes (sent as
        `frames` parts), with `actions` (T names) and `instruction`; `video`, a video file (its
        path or bytes) with `actions` and `instruction`. `as_json=True` sends frames as base64
        PNGs in an `application/json` body instead. `options`: `segment_length`, `use_actions`,
        `use_timesteps`, `scene` (`household` or `gridworld`), `cache`, `mode` (`two-stage` or
        `one-stage`), `prompt_variant` (`paper`, `plain`, `checklist`), `frame_selection` (`all` or
        `changed`), `metadata`, and the Stage-2 options `samples` (1-16), `distribution`,
        `progress`, `explain`, `influence` (the README's table of options; their result fields are
        in the result JSON). `idempotency_key` defaults to a fresh one per call.
        """
        given = [x is not None for x in (trajectory, frames, video)]
        if sum(given) != 1:
            raise BadInput("give exactly one of trajectory (.npz), frames or video")
        if as_json:
            if frames is None or actions is None or instruction is None:
                raise BadInput("as_json: give frames, actions and instruction")
            body = {
                "instruction": instruction,
                "actions": json.loads(actions) if isinstance(actions, str) else list(actions),
                "frames": [base64.b64encode(_image_part(i, f)[1]).decode() for i, f in enumerate(frames)],
            }
            if options:
                body["options"] = options
            return self._create("/assess", stop, idempotency_key, json=body)
        data: dict[str, str] = {}
        if frames is not None and not isinstance(frames, (list, tuple)):  # one array: the .npz form
            if actions is None:
                raise BadInput("actions: give the T action names for T+1 frames")
            if isinstance(actions, str):
                actions = json.loads(actions)
            files: list = [
                ("trajectory", ("trajectory.npz", write_npz(frames, actions, instruction), "application/octet-stream"))
            ]
            actions = instruction = None
        elif frames is not None:
            files = [("frames", _image_part(i, f)) for i, f in enumerate(frames)]
        elif video is not None:
            files = [("video", _file_part(video, "video.mp4", "video/mp4"))]
        else:
            files = [("trajectory", _file_part(trajectory, "trajectory.npz", "application/octet-stream"))]
        if (video is not None or isinstance(frames, (list, tuple))) and actions is None:
            raise BadInput("actions: give the T action names for T+1 frames")
        if actions is not None:
            data["actions"] = actions if isinstance(actions, str) else json.dumps(list(actions))
        if instruction is not None:
            data["instruction"] = instruction
        if options:
            data["options"] = json.dumps(options)
        return self._create("/assess", stop, idempotency_key, files=files, data=data)

    def submit_path(
        self,
        path: Path | str,
        actions: Sequence[str] | str | None = None,
        instruction: str | None = None,
        options: dict | None = None,
        stop: threading.Event | None = None,
    ) -> dict:
        """Submit a file as `alva assess PATH` does: a `.npz`, a video (with `actions` and
        `instruction`), or a folder of frame images sorted by name, with `actions.json` and
        `instruction.txt` beside them unless given."""
        path = Path(path)
        if path.is_dir():
            frames = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not frames:
                raise BadInput(f"{path}: no .png or .jpg frames in this folder")
            if actions is None and (path / "actions.json").exists():
                actions = (path / "actions.json").read_text()
            if instruction is None and (path / "instruction.txt").exists():
                instruction = (path / "instruction.txt").read_text().strip()
            if actions is None:
                raise BadInput("actions: give --actions '[\"MoveAhead\", ...]' (or actions.json in the frames folder)")
            return self.submit(frames=frames, actions=actions, instruction=instruction, options=options, stop=stop)
        if path.suffix.lower() == ".npz":  # `actions`, `instruction` given here override the archive's
            return self.submit(path, actions=actions, instruction=instruction, options=options, stop=stop)
        if path.suffix.lower() in VIDEO_SUFFIXES:
            if actions is None:
                raise BadInput("actions: give --actions '[\"MoveAhead\", ...]' for a video")
            return self.submit(video=path, actions=actions, instruction=instruction, options=options, stop=stop)
        raise BadInput(f"{path}: not a .npz, a video ({', '.join(sorted(VIDEO_SUFFIXES))}) or a folder of frames")

    def get(self, assessment_id: str, wait_s: float = 0, stop: threading.Event | None = None) -> dict | None:
        """GET /assess/{id}, long-polling up to `wait_s` seconds for a final status; None on 404
        (it never existed or has expired)."""
        return self._get(f"/assess/{assessment_id}", wait_s, stop)

    def wait(
        self,
        assessment_id: str,
        timeout_s: float = 600,
        poll_s: float = 2.0,
        on_update: Callable[[dict], None] | None = None,
        stop: threading.Event | None = None,
    ) -> dict:
        """Long-poll until the assessment is final (`FINAL_STATUSES`) and return it.

        `on_update(record)` sees every intermediate answer (for a progress bar). A service that
        cannot be reached for a while (an API restart) does not end the wait; the deadline does:
        `WaitTimeout`. `Refused` (404) when the assessment is gone; `Unreachable` when stopped."""
        return self._wait(f"/assess/{assessment_id}", timeout_s, poll_s, on_update, stop)

    def segment_image(self, assessment_id: str, index: int, stop: threading.Event | None = None) -> bytes:
        """GET /assess/{id}/segments/{k}/image: the composite of segment k as sent to the VLM (PNG or JPEG bytes)."""
        response = self._request("GET", f"/assess/{assessment_id}/segments/{index}/image", stop)
        if response.status_code != 200:
            raise Refused(response.status_code, _detail(response))
        return response.content

    # --- streams ----------------------------------------------------------------------------
    def open_stream(
        self,
        instruction: str,
        options: dict | None = None,
        idempotency_key: str | None = None,
        stop: threading.Event | None = None,
    ) -> dict:
        """POST /assess/stream: open a streaming assessment; its state (`id`, ...). 429 (too
        many open streams) is retried after `Retry-After` like any other."""
        body: dict[str, Any] = {"instruction": instruction}
        if options:
            body["options"] = options
        return self._create("/assess/stream", stop, idempotency_key, status=201, json=body)

    def append_steps(
        self, stream_id: str, frames: Iterable, actions: Sequence[str], stop: threading.Event | None = None
    ) -> dict:
        """POST /assess/{id}/steps: append frames (RGB arrays, image bytes or files) and the actions
        that led to them (the first call carries I_0 and one action fewer than frames). Retried
        only when it cannot have been applied."""
        files = [("frames", _image_part(i, f)) for i, f in enumerate(frames)]
        response = self._request(
            "POST",
            f"/assess/{stream_id}/steps",
            stop,
            replayable=False,
            files=files,
            data={"actions": json.dumps(list(actions))},
        )
        return self._expect(response, 200)

    def close_stream(self, stream_id: str, stop: threading.Event | None = None) -> dict:
        """POST /assess/{id}/close: no more steps; the last segment and Stage 2 are queued (202)."""
        return self._expect(self._request("POST", f"/assess/{stream_id}/close", stop), 202)

    # --- comparisons ------------------------------------------------------------------------
    def compare(
        self,
        a: str,
        b: str,
        metadata: Any = None,
        idempotency_key: str | None = None,
        stop: threading.Event | None = None,
    ) -> dict:
        """POST /compare: which of two finished assessments better follows its instruction; the 202 body."""
        return self._create("/compare", stop, idempotency_key, json={"a": a, "b": b, "metadata": metadata})

    def get_compare(self, comparison_id: str, wait_s: float = 0, stop: threading.Event | None = None) -> dict | None:
        """GET /compare/{id}, long-polling up to `wait_s`; None on 404."""
        return self._get(f"/compare/{comparison_id}", wait_s, stop)

    def wait_compare(
        self, comparison_id: str, timeout_s: float = 600, poll_s: float = 2.0, stop: threading.Event | None = None
    ) -> dict:
        """Long-poll until the comparison is final and return it (as `wait`)."""
        return self._wait(f"/compare/{comparison_id}", timeout_s, poll_s, None, stop)

    # --- reading ----------------------------------------------------------------------------
    def _get(self, path: str, wait_s: float, stop) -> dict | None:
        params = {"wait": round(wait_s, 3)} if wait_s > 0 else None
        response = self._request("GET", path, stop, params=params, timeout=self.request_timeout_s + wait_s)
        if response.status_code == 404:
            return None
        return self._expect(response, 200)

    def _wait(self, path: str, timeout_s: float, poll_s: float, on_update, stop) -> dict:
        stop = stop or self.stop
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise WaitTimeout(f"{path} is not final after {timeout_s:.0f} s")
            if stop is not None and stop.is_set():
                raise Unreachable(f"waiting for {path} was stopped")
            try:
                body = self._get(path, min(left, poll_s), stop)
            except Unreachable:
                if stop is not None and stop.is_set():
                    raise
                time.sleep(min(1.0, max(0.0, deadline - time.monotonic())))  # an API restart: keep waiting
                continue
            if body is None:
                raise Refused(404, f"{path}: it never existed or has expired")
            if on_update is not None:
                on_update(body)
            if body["status"] in FINAL_STATUSES:
                return body

"""The `openai` provider: any OpenAI-compatible Chat Completions endpoint, over httpx.

Images go as base64 data URLs in `image_url` content parts, after the text: the prompt's parts
first, each its own text part (the first is what every segment of an episode shares: the scene
and the instruction), then the images, so the prefix caches of vLLM, SGLang and OpenAI can serve
the shared start of every segment's request (docs/design.md, "Request layout"). Timeouts, connection errors, 429
(honouring Retry-After) and 5xx are retried with exponential back-off and jitter, up to
`ALVA_VLM_MAX_ATTEMPTS` attempts; anything else fails the call at once.

`sample` asks for n answers in one request (`n`), with `logprobs` / `top_logprobs` when asked:
a provider that refuses `n` (HTTP 400 naming it) or returns fewer choices gets the missing ones
as separate requests, in parallel; one that refuses `logprobs` (HTTP 400 naming it) is asked without them,
and the answers say why they have none.
"""

from __future__ import annotations

import base64
import email.utils
import math
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from typing import Any, Callable, Sequence

import httpx
from tenacity import Retrying, retry_if_exception_type, stop_after_attempt, wait_exponential_jitter

from alva.settings import Settings
from alva.shared_metrics import VLM_ERRORS, VLM_RETRIES, SharedMetrics
from worker.limits import LimitTimeout, SharedLimiter
from worker.vlm.base import Answer, Prompt, VLMError

# Alternatives asked for the first token: at least the four digits of the Stage-2 scale.
TOP_LOGPROBS = 5
# Separate requests of one `sample` in flight at once, when `n` is refused (the shared limiter caps the fleet).
MAX_PARALLEL = 16


class TransientVLMError(VLMError):
    """Worth retrying: the server was busy, slow or unreachable."""

    def __init__(self, message: str, kind: str, retry_after: float | None = None):
        super().__init__(message, kind)
        self.retry_after = retry_after


def parse_retry_after(value: str | None) -> float | None:
    """Retry-After as seconds or an HTTP date; None when absent or unreadable."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        return max(0.0, email.utils.parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError):
        return None


def sniff_mime(image: bytes) -> str:
    return "image/png" if image.startswith(b"\x89PNG") else "image/jpeg"


def answer_text(body: object, index: int = 0) -> str:
    """The text of `choices[index].message.content` (a string, or a list of text parts)."""
    try:
        content = body["choices"][index]["message"]["content"]  # type: ignore[index]
    except (KeyError, IndexError, TypeError):
        raise VLMError(f"malformed response: no choices[{index}].message.content", "malformed") from None
    if isinstance(content, list):
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise VLMError(f"malformed response: choices[{index}].message.content holds no text", "malformed")
    return content


def message_content(prompt: Prompt, images: Sequence[bytes]) -> list[dict]:
    """The user message's content parts: the prompt's text parts in order, then the images."""
    parts = (prompt,) if isinstance(prompt, str) else prompt
    content: list[dict] = [{"type": "text", "text": text} for text in parts]
    content.extend(
        {"type": "image_url", "image_url": {"url": f"data:{sniff_mime(img)};base64,{base64.b64encode(img).decode()}"}}
        for img in images
    )
    return content


def first_token_logprobs(choice: object) -> dict[str, float] | None:
    """`choice.logprobs.content[0].top_logprobs` as {token: logprob}; None when absent or unreadable."""
    try:
        top = choice["logprobs"]["content"][0]["top_logprobs"]  # type: ignore[index]
        found = {str(t["token"]): float(t["logprob"]) for t in top}
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return {t: lp for t, lp in found.items() if not math.isnan(lp)} or None


def refuses(error: VLMError, parameter: str) -> bool:
    """An HTTP 400 whose message names `parameter` (e.g. "n", "logprobs"): the provider does not take it."""
    return (
        error.kind == "http_4xx"
        and "HTTP 400" in str(error)
        and re.search(rf"\b(?:{parameter})\b", str(error).split(":", 2)[-1]) is not None
    )


class OpenAIVLM:
    provider = "openai"

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        max_attempts: int = 5,
        backoff_s: float = 1.0,
        backoff_max_s: float = 30.0,
        temperature: float | None = None,
        limiter: SharedLimiter | None = None,
        metrics: SharedMetrics | None = None,
    ):
        self.model = model
        self.temperature = temperature
        self.limiter = limiter
        self.metrics = metrics
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s, headers=headers)
        exponential = wait_exponential_jitter(initial=backoff_s, max=backoff_max_s)

        def wait(state) -> float:
            exc = state.outcome.exception()
            if isinstance(exc, TransientVLMError) and exc.retry_after is not None:
                return min(exc.retry_after, backoff_max_s)
            return exponential(state)

        def count_retry(state) -> None:
            if self.metrics:
                self.metrics.inc(VLM_RETRIES, provider=self.provider, kind=state.outcome.exception().kind)

        self.retrying = Retrying(
            stop=stop_after_attempt(max_attempts),
            wait=wait,
            retry=retry_if_exception_type(TransientVLMError),
            before_sleep=count_retry,
            reraise=True,
        )

    @classmethod
    def from_settings(
        cls, settings: Settings, limiter: SharedLimiter | None = None, metrics: SharedMetrics | None = None
    ) -> "OpenAIVLM":
        key = settings.vlm_api_key.get_secret_value() if settings.vlm_api_key else None
        return cls(
            base_url=settings.vlm_base_url,
            model=settings.vlm_model or "",
            api_key=key,
            timeout_s=settings.vlm_timeout_s,
            max_attempts=settings.vlm_max_attempts,
            backoff_s=settings.vlm_backoff_s,
            backoff_max_s=settings.vlm_backoff_max_s,
            temperature=settings.vlm_temperature,
            limiter=limiter,
            metrics=metrics,
        )

    def complete(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int) -> str:
        content = message_content(prompt, images)
        body = {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": max_tokens,
        }
        if self.temperature is not None:  # unset: the provider's default decoding (the paper's setting)
            body["temperature"] = self.temperature
        return self.retrying(self._attempt, body)

    def _attempt(self, body: dict, read: Callable[[httpx.Response], Any] | None = None) -> Any:
        """One request, under the shared limits; a failure is counted by kind, then raised."""
        try:
            try:
                with self.limiter.slot() if self.limiter else nullcontext():
                    response = self._post(body)
            except LimitTimeout as exc:
                raise TransientVLMError(str(exc), "limit") from None
            return (read or self._answer)(response)
        except VLMError as exc:
            if self.metrics:
                self.metrics.inc(VLM_ERRORS, provider=self.provider, kind=exc.kind)
            raise

    def _post(self, body: dict) -> httpx.Response:
        try:
            return self.client.post("/chat/completions", json=body)
        except httpx.TimeoutException as exc:
            raise TransientVLMError(f"VLM call timed out ({exc.__class__.__name__})", "timeout") from None
        except httpx.TransportError as exc:
            raise TransientVLMError(f"VLM unreachable ({exc.__class__.__name__}: {exc})", "connection") from None

    @staticmethod
    def _answer(response: httpx.Response) -> str:
        return answer_text(OpenAIVLM._payload(response))

    @staticmethod
    def _payload(response: httpx.Response) -> Any:
        """The JSON body of a 2xx answer; a transient or final VLMError otherwise."""
        status = response.status_code
        if status == 429 or status >= 500:
            raise TransientVLMError(
                f"VLM answered HTTP {status}",
                "http_429" if status == 429 else "http_5xx",
                retry_after=parse_retry_after(response.headers.get("retry-after")),
            )
        if status >= 400:
            raise VLMError(f"VLM refused the request: HTTP {status}: {response.text[:300]}", "http_4xx")
        try:
            payload = response.json()
        except ValueError:
            raise VLMError(f"malformed response: not JSON ({response.text[:100]!r})", "malformed") from None
        return payload

    def sample(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int, n: int, logprobs: bool) -> list[Answer]:
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [{"role": "user", "content": message_content(prompt, images)}],
            "max_tokens": max_tokens,
        }
        if self.temperature is not None:
            body["temperature"] = self.temperature
        if logprobs:
            body |= {"logprobs": True, "top_logprobs": TOP_LOGPROBS}
        state: dict[str, Any] = {"body": body, "refused": None}
        lock = threading.Lock()

        def request(want: int) -> list[Answer]:
            """One request for `want` answers: [] when the provider refuses `n`."""
            while True:  # at most twice: once more without log-probabilities when they are refused
                sent = state["body"] | ({"n": want} if want > 1 else {})
                try:
                    return self.retrying(self._attempt, sent, self._choices)[:want]
                except VLMError as exc:
                    if want > 1 and refuses(exc, "n"):
                        return []
                    if "logprobs" in sent and refuses(exc, "logprobs|top_logprobs"):
                        with lock:
                            state["refused"] = f"the provider refused log-probabilities: {exc}"
                            state["body"] = {
                                k: v for k, v in sent.items() if k not in ("n", "logprobs", "top_logprobs")
                            }
                        continue
                    raise

        answers = request(n)
        missing = n - len(answers)  # n refused, or fewer choices came back: one request each, in parallel
        if missing:
            with ThreadPoolExecutor(max_workers=min(missing, MAX_PARALLEL)) as pool:
                for got in pool.map(lambda _: request(1), range(missing)):
                    answers.extend(got)
        if logprobs:
            why = state["refused"] or "the provider returned no log-probabilities for the first token"
            answers = [a if a.top_logprobs else Answer(a.text, None, why) for a in answers]
        return answers

    @staticmethod
    def _choices(response: httpx.Response) -> list[Answer]:
        payload = OpenAIVLM._payload(response)
        choices = payload.get("choices") if isinstance(payload, dict) else None
        if not isinstance(choices, list) or not choices:
            raise VLMError("malformed response: no choices", "malformed")
        return [Answer(answer_text(payload, i), first_token_logprobs(c)) for i, c in enumerate(choices)]

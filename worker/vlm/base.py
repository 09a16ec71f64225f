"""The one small interface every VLM provider implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence, Union

# A prompt is one text, or its parts in order: the parts joined are the prompt. The openai provider
# sends each part as its own text content part (the first, shared by every segment of an episode,
# first of all, so a prefix cache can serve it); the other providers read the joined text.
Prompt = Union[str, tuple[str, ...]]


def prompt_text(prompt: Prompt) -> str:
    """The whole text of a prompt."""
    return prompt if isinstance(prompt, str) else "".join(prompt)


class VLMError(Exception):
    """A VLM call failed for good (after the provider's own retries); the job fails with it.

    `kind` names the failure for the metrics: timeout, connection, http_429, http_5xx,
    http_4xx, malformed, limit, or other.
    """

    def __init__(self, message: str, kind: str = "other"):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Answer:
    """One sampled answer, and the log-probabilities of its first token's top alternatives.

    `top_logprobs` maps a token's text to its natural-log probability; None when the provider
    gave none (not asked, or it cannot); `logprobs_error` then says why, when it was asked.
    """

    text: str
    top_logprobs: dict[str, float] | None = None
    logprobs_error: str | None = None


class VLM(Protocol):
    """A vision-language model that answers one prompt, with optional images.

    `prompt` is one text or its parts (`Prompt`). `images` are encoded JPEG or PNG bytes, in the
    order the prompt refers to them.
    `max_tokens` bounds the answer. The answer is returned as the model wrote it (unstripped).
    """

    provider: str  # "openai", "hf" or "mock": recorded in every result
    model: str  # the model id: recorded in every result

    def complete(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int) -> str: ...

    def sample(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int, n: int, logprobs: bool) -> list[Answer]:
        """`n` distinct samples of the answer (each an `Answer`), with the first token's top
        log-probabilities when `logprobs` is true and the provider has them. Exactly n answers."""
        ...

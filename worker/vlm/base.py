"""The one small interface every VLM provider implements."""

from __future__ import annotations

from typing import Protocol, Sequence


class VLMError(Exception):
    """A VLM call failed for good (after the provider's own retries); the job fails with it."""


class VLM(Protocol):
    """A vision-language model that answers one prompt, with optional images.

    `images` are encoded JPEG or PNG bytes, in the order the prompt refers to them.
    `max_tokens` bounds the answer. The answer is returned as the model wrote it (unstripped).
    """

    provider: str  # "openai", "hf" or "mock": recorded in every result
    model: str  # the model id: recorded in every result

    def complete(self, prompt: str, images: Sequence[bytes], max_tokens: int) -> str: ...

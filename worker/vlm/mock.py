"""The `mock` provider: a dry run for trying the plumbing without a model.

Its answers are made up from a hash of the prompt (so they are repeatable) and say so: every
summary starts with "[mock]", and every result records `provider: "mock"`, `model: "mock"`.
A score is a digit 0-3, a comparison a letter A or B, both drawn from the prompt's hash.
Sample i of `sample` is drawn from the hash of the prompt and i; it has no log-probabilities.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

from worker.vlm.base import Answer, Prompt, prompt_text


class MockVLM:
    provider = "mock"
    model = "mock"

    def complete(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int) -> str:
        prompt = prompt_text(prompt)
        digest = hashlib.sha256(prompt.encode()).hexdigest()
        if images and "0, 1, 2 or 3" not in prompt:  # a one-stage call has images and asks for a digit
            return (
                f"[mock] dry-run summary of {len(images)} composite image(s), prompt {digest[:8]}; no model was called."
            )
        if "A or B" in prompt:  # a comparison (prompts/stage2_compare.txt): a letter, drawn the same way
            return "AB"[int(digest, 16) % 2]
        return str(int(digest, 16) % 4)

    def sample(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int, n: int, logprobs: bool) -> list[Answer]:
        prompt = prompt_text(prompt)
        why = "the mock provider has no log-probabilities (a dry run)" if logprobs else None
        texts = [self.complete(prompt if i == 0 else f"{prompt}\0sample {i}", images, max_tokens) for i in range(n)]
        return [Answer(text, None, why) for text in texts]

"""`hf`: a local Hugging Face `transformers` image-text-to-text model (SmolVLM, Qwen2-VL, Idefics3, ...).

The model and its processor are loaded once, when the provider is built; the worker keeps the
instance for the life of its process. Torch and transformers are imported only here.
"""

from __future__ import annotations

import io
import math
import threading
from pathlib import Path
from typing import Sequence

import torch
from PIL import Image
from transformers import AutoModelForImageTextToText, AutoProcessor

from alva.settings import Settings
from worker.vlm.base import Answer, Prompt, VLMError, prompt_text

TOP_LOGPROBS = 5  # alternatives kept of the first token: at least the four digits


class HFVLM:
    provider = "hf"

    def __init__(self, model: str, device: str = "cpu", temperature: float | None = None):
        self.model = model
        self.device = device
        self.temperature = temperature
        source = str(Path(model).expanduser())
        try:
            self._processor, self._model = _load(source)
        except Exception as e:  # OSError (not found, offline), ValueError (not an image-text-to-text model), ...
            raise VLMError(f"hf provider: cannot load model {model!r}: {_why(source)} ({type(e).__name__}: {e})") from e
        try:
            self._model.to(device).eval()
        except Exception as e:  # e.g. ALVA_HF_DEVICE=cuda on a machine without one
            raise VLMError(f"hf provider: cannot put the model on device {device!r} (ALVA_HF_DEVICE): {e}") from e
        self._lock = threading.Lock()  # one generate() at a time on the shared model

    @classmethod
    def from_settings(cls, settings: Settings) -> "HFVLM":
        return cls(settings.vlm_model or "", device=settings.hf_device, temperature=settings.vlm_temperature)

    def complete(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int) -> str:
        inputs = self._inputs(prompt, images)
        with self._lock, torch.inference_mode():
            out = self._model.generate(**inputs, max_new_tokens=max_tokens, **self.decoding())
        new_tokens = out[0, inputs["input_ids"].shape[1] :]
        return self._processor.decode(new_tokens, skip_special_tokens=True)

    def sample(self, prompt: Prompt, images: Sequence[bytes], max_tokens: int, n: int, logprobs: bool) -> list[Answer]:
        """n sequences of one generate() (`num_return_sequences`; sampled when n > 1, at the set
        temperature or 1.0), and the first token's top log-probabilities from `output_scores`."""
        inputs = self._inputs(prompt, images)
        decoding = self.decoding()
        if n > 1 and not decoding.get("do_sample"):  # n greedy sequences would all be the same one
            decoding = {"do_sample": True, "temperature": self.temperature or 1.0}
        with self._lock, torch.inference_mode():
            out = self._model.generate(
                **inputs,
                max_new_tokens=max_tokens,
                num_return_sequences=n,
                output_scores=logprobs,
                return_dict_in_generate=True,
                **decoding,
            )
        start = inputs["input_ids"].shape[1]
        texts = [self._processor.decode(seq[start:], skip_special_tokens=True) for seq in out.sequences]
        if not logprobs:
            return [Answer(t) for t in texts]
        if not out.scores:
            return [Answer(t, None, "the model generated no token") for t in texts]
        # The first token's distribution is the same for every sequence: the prompt alone decides it.
        first = torch.log_softmax(out.scores[0][0].float(), dim=-1)
        top = torch.topk(first, TOP_LOGPROBS)
        tokenizer = getattr(self._processor, "tokenizer", self._processor)
        table: dict[str, float] = {}
        for logprob, token in zip(top.values.tolist(), top.indices.tolist(), strict=True):
            text = tokenizer.decode([token])
            table[text] = max(table.get(text, -math.inf), logprob)
        return [Answer(t, dict(table)) for t in texts]

    def _inputs(self, prompt: Prompt, images: Sequence[bytes]):
        prompt = prompt_text(prompt)
        try:
            pil_images = [Image.open(io.BytesIO(b)).convert("RGB") for b in images]
        except Exception as e:
            raise VLMError(f"hf provider: an image could not be decoded ({e})") from e
        content = [{"type": "image"} for _ in pil_images] + [{"type": "text", "text": prompt}]
        chat = self._processor.apply_chat_template(
            [{"role": "user", "content": content}], add_generation_prompt=True, tokenize=False
        )
        inputs = self._processor(text=chat, images=pil_images or None, return_tensors="pt")
        return inputs.to(self._model.device, dtype=self._model.dtype)  # casts only the float tensors

    def decoding(self) -> dict:
        """generate() overrides: none when no temperature is set (the model's own generation config)."""
        if self.temperature is None:
            return {}
        return {"do_sample": True, "temperature": self.temperature} if self.temperature > 0 else {"do_sample": False}


def _load(model: str):
    """Processor and model from a folder or the local hub cache; only then from the hub (a download)."""
    try:
        return _load_from(model, local_files_only=True)
    except OSError:
        if Path(model).exists() or _looks_like_path(model):
            raise
    return _load_from(model, local_files_only=False)


def _load_from(model: str, local_files_only: bool):
    processor = AutoProcessor.from_pretrained(model, local_files_only=local_files_only)
    net = AutoModelForImageTextToText.from_pretrained(model, dtype="auto", local_files_only=local_files_only)
    return processor, net


def _looks_like_path(model: str) -> bool:
    return model.startswith((".", "/", "~")) or model.count("/") > 1 or "\\" in model


def _why(model: str) -> str:
    if Path(model).is_dir():
        return (
            "the folder does not hold a transformers image-text-to-text model and its processor "
            "(save both with save_pretrained)"
        )
    if _looks_like_path(model):
        return "no such folder"
    return (
        "it is not in the local Hugging Face cache and could not be downloaded; download it first "
        f"(`hf download {model}` on a machine with network, HF_HOME pointing at the cache) "
        "or set ALVA_VLM_MODEL to a local folder"
    )

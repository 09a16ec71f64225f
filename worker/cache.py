"""The VLM answer cache: content-addressed, shared by every worker through Redis.

The key is a hash of everything that determines an answer: the stage, the provider, the model,
the sampling settings (the temperature, or none), the whole prompt (instruction, actions,
timesteps, segment position, scene, ablation options and prompt templates all end up in it) and
the content behind the images: the segment's frame bytes and the composite's settings (its
drawing version, size, format and timestep labels), from which the composite is built
deterministically. A hit therefore skips building the composite too: the entry keeps it, for the
segment's image route. So an identical trajectory costs no VLM call, and trajectories
that share a segment share its call. Entries live `ALVA_CACHE_TTL_S`; a request can bypass the
lookup (`options.cache=false`), and its fresh answer then replaces the entry.
"""

from __future__ import annotations

import hashlib
import json
import time
from typing import Sequence, cast

from redis import Redis

from alva.settings import get_settings
from alva.shared_metrics import CACHE_LOOKUPS, VLM_CALL_DURATION, SharedMetrics
from worker.vlm.base import Prompt, prompt_text


class AnswerCache:
    def __init__(self, redis: Redis, prefix: str, ttl_s: int, metrics: SharedMetrics):
        self.redis, self.prefix, self.ttl_s, self.metrics = redis, prefix, ttl_s, metrics

    @property
    def enabled(self) -> bool:
        return self.ttl_s > 0

    def key(
        self, stage: str, vlm, prompt: str, content: Sequence[bytes], max_tokens: int, temperature: float | None
    ) -> str:
        digest = hashlib.sha256(json.dumps([stage, vlm.provider, vlm.model, max_tokens, temperature, prompt]).encode())
        for part in content:
            digest.update(len(part).to_bytes(8, "big") + part)
        return f"{self.prefix}:cache:{stage}:{digest.hexdigest()}"

    def get(self, stage: str, key: str, use: bool) -> tuple[str | None, bytes | None]:
        """(answer, image) of an entry; (None, None) on a miss or a bypass."""
        if not self.enabled or not use:
            self.metrics.inc(CACHE_LOOKUPS, stage=stage, result="bypass")
            return None, None
        # the client is built without decode_responses, so redis-py returns bytes (its stubs also allow str)
        answer, image = cast("list[bytes | None]", self.redis.hmget(key, "answer", "image"))
        self.metrics.inc(CACHE_LOOKUPS, stage=stage, result="hit" if answer is not None else "miss")
        return (answer.decode() if answer is not None else None), image

    def put(self, key: str, answer: str, image: bytes | None = None) -> None:
        if self.enabled:
            with self.redis.pipeline(transaction=True) as pipe:
                pipe.hset(key, mapping={"answer": answer, **({"image": image} if image is not None else {})})
                pipe.expire(key, self.ttl_s)
                pipe.execute()


def cached_answer(
    redis: Redis,
    prefix: str,
    vlm,
    stage: str,
    prompt: Prompt,
    content: list[bytes],
    make_images,
    max_tokens: int,
    use_cache: bool,
    cacheable=lambda answer: True,
) -> tuple[str, float, bool, bytes | None]:
    """The VLM's answer, from the cache when an identical call was answered before.

    `content` is what determines the images; `make_images()` builds them only on a miss.
    Returns (answer, latency, cached, the first image sent).
    """
    settings = get_settings()
    metrics = SharedMetrics(redis, prefix)
    cache = AnswerCache(redis, prefix, settings.cache_ttl_s, metrics)
    key = cache.key(stage, vlm, prompt_text(prompt), content, max_tokens, settings.vlm_temperature)
    cached, image = cache.get(stage, key, use_cache)
    if cached is not None and (image is not None or stage != "stage1"):  # a Stage-1 hit brings its composite
        return cached, 0.0, True, image
    images = make_images()
    began = time.perf_counter()
    try:
        answer = vlm.complete(prompt, images, max_tokens)
    finally:
        metrics.observe(VLM_CALL_DURATION, time.perf_counter() - began, provider=vlm.provider, stage=stage)
    if cacheable(answer):  # a Stage-1 entry keeps its composite for the image route; no other needs one
        cache.put(key, answer, images[0] if images and stage == "stage1" else None)
    return answer, round(time.perf_counter() - began, 4), False, images[0] if images else None

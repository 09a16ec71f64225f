"""The VLM answer cache: content-addressed, shared by every worker through Redis.

The key is a hash of everything that determines an answer: the stage, the provider, the model,
the sampling settings, the whole prompt (instruction, actions, timesteps, segment position,
ablation options and prompt templates all end up in it) and the exact image bytes (the composite,
built from the segment's frames). So an identical trajectory costs no VLM call, and trajectories
that share a segment share its call. Entries live `ALVA_CACHE_TTL_S`; a request can bypass the
lookup (`options.cache=false`), and its fresh answer then replaces the entry.
"""

from __future__ import annotations

import hashlib
import json
from typing import Sequence

from redis import Redis

from alva.shared_metrics import CACHE_LOOKUPS, SharedMetrics


class AnswerCache:
    def __init__(self, redis: Redis, prefix: str, ttl_s: int, metrics: SharedMetrics):
        self.redis, self.prefix, self.ttl_s, self.metrics = redis, prefix, ttl_s, metrics

    @property
    def enabled(self) -> bool:
        return self.ttl_s > 0

    def key(self, stage: str, vlm, prompt: str, images: Sequence[bytes], max_tokens: int, temperature: float) -> str:
        digest = hashlib.sha256(json.dumps([stage, vlm.provider, vlm.model, max_tokens, temperature, prompt]).encode())
        for image in images:
            digest.update(len(image).to_bytes(8, "big") + image)
        return f"{self.prefix}:cache:{stage}:{digest.hexdigest()}"

    def get(self, stage: str, key: str, use: bool) -> str | None:
        if not self.enabled or not use:
            self.metrics.inc(CACHE_LOOKUPS, stage=stage, result="bypass")
            return None
        found = self.redis.get(key)
        self.metrics.inc(CACHE_LOOKUPS, stage=stage, result="hit" if found is not None else "miss")
        return found.decode() if found is not None else None

    def put(self, key: str, answer: str) -> None:
        if self.enabled:
            self.redis.set(key, answer, ex=self.ttl_s)

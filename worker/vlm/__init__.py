"""VLM providers behind one interface (`VLM`), chosen by `ALVA_VLM_PROVIDER`.

Each provider module is imported only when chosen, so torch and transformers load only for `hf`.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache

from redis import Redis

from alva.settings import Settings, get_settings
from worker.vlm.base import VLM, VLMError

__all__ = ["VLM", "VLMError", "make_vlm", "get_vlm"]


def make_vlm(settings: Settings, redis=None) -> VLM:
    """Build the provider the settings name; a clear error when none or an incomplete one is set.

    With `redis`, the openai provider records its errors and retries in the shared metrics and
    obeys the concurrency and rate limits shared by every worker on that Redis.
    """
    provider = settings.vlm_provider
    if provider is None:
        raise VLMError("no VLM configured: set ALVA_VLM_PROVIDER to openai, hf or mock")
    if provider == "mock":
        from worker.vlm.mock import MockVLM

        return MockVLM()
    if not settings.vlm_model:
        raise VLMError(f"ALVA_VLM_PROVIDER={provider} needs ALVA_VLM_MODEL (a model name, hub id or folder)")
    if provider == "openai":
        from worker.vlm.openai import OpenAIVLM

        if redis is None:
            return OpenAIVLM.from_settings(settings)
        from alva.shared_metrics import SharedMetrics
        from worker.limits import SharedLimiter

        metrics = SharedMetrics(redis, settings.key_prefix)
        scope = f"{settings.key_prefix}:limit:{hashlib.sha256(settings.vlm_base_url.encode()).hexdigest()[:10]}"
        limiter = SharedLimiter(
            redis,
            scope,
            settings.vlm_max_concurrency,
            settings.vlm_max_rpm,
            lease_s=settings.vlm_timeout_s + 30,
            max_wait_s=settings.job_timeout_s / 2,
            metrics=metrics,
        )
        return OpenAIVLM.from_settings(settings, limiter=limiter, metrics=metrics)
    from worker.vlm.hf import HFVLM

    return HFVLM.from_settings(settings)


@lru_cache
def get_vlm() -> VLM:
    """The worker process's provider, built once (a local model is loaded once per process)."""
    settings = get_settings()
    redis = Redis.from_url(settings.redis_url) if settings.redis_url else None
    return make_vlm(settings, redis)

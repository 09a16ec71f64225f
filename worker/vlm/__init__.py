"""VLM providers behind one interface (`VLM`), chosen by `ALVA_VLM_PROVIDER`.

Each provider module is imported only when chosen, so torch and transformers load only for `hf`.
"""

from __future__ import annotations

from functools import lru_cache

from alva.settings import Settings, get_settings
from worker.vlm.base import VLM, VLMError

__all__ = ["VLM", "VLMError", "make_vlm", "get_vlm"]


def make_vlm(settings: Settings) -> VLM:
    """Build the provider the settings name; a clear error when none or an incomplete one is set."""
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

        return OpenAIVLM.from_settings(settings)
    from worker.vlm.hf import HFVLM

    return HFVLM.from_settings(settings)


@lru_cache
def get_vlm() -> VLM:
    """The worker process's provider, built once (a local model is loaded once per process)."""
    return make_vlm(get_settings())

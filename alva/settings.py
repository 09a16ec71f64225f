"""The one settings class: every `ALVA_*` environment variable, its default and why.

README.md's configuration table has one row per field (`ALVA_<FIELD>`, its default, its meaning):
add the row with the field; tests/test_settings_table.py fails naming any row missing, extra or with
another default.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

Provider = Literal["openai", "hf", "mock"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ALVA_", env_file=None, extra="ignore")

    # --- Redis and the queue -------------------------------------------------------------
    redis_url: str | None = Field(
        None, description="Redis URL. Unset: `alva up` starts an embedded Redis for one machine."
    )
    key_prefix: str = Field("alva", description="Prefix of every Redis key this service writes.")
    data_ttl_s: int = Field(
        7 * 24 * 3600,
        description="How long an assessment (frames, summaries, result) is kept in Redis, in seconds.",
    )
    job_timeout_s: int = Field(600, description="RQ job timeout for one Stage-1 or Stage-2 job.")
    job_retries: int = Field(
        2,
        ge=0,
        description="Re-runs of a job whose worker died or was stopped mid-job (not of a VLM that keeps failing).",
    )
    job_heartbeat_s: int = Field(
        10, ge=1, description="Heartbeat of a running job; a job silent for 3 heartbeats is abandoned and re-queued."
    )
    maintenance_interval_s: int = Field(
        15, ge=1, description="How often each worker looks for abandoned jobs (RQ's registry cleaning)."
    )
    worker_threads: int = Field(
        1,
        ge=1,
        description="RQ workers per worker process, in threads: VLM calls are I/O-bound, so T threads keep "
        "T calls in flight for the memory of one process (`hf` wants 1: its model is CPU-bound).",
    )
    worker_class: Literal["simple", "fork"] = Field(
        "simple",
        description="`simple` runs jobs in the worker process, so a provider (an HTTP pool, a local "
        "model) is loaded once per process; `fork` forks a work horse per job (RQ's default).",
    )

    # --- The VLM ---------------------------------------------------------------------------
    vlm_provider: Provider | None = Field(
        None, description="`openai`, `hf` or `mock` (a dry run). Unset: workers refuse to start."
    )
    vlm_base_url: str = Field(
        "https://api.openai.com/v1", description="Base URL of an OpenAI-compatible Chat Completions API."
    )
    vlm_model: str | None = Field(None, description="Model id: the API's model name, or a hub id or folder for `hf`.")
    vlm_api_key: SecretStr | None = Field(
        None,
        validation_alias=AliasChoices("ALVA_VLM_API_KEY", "OPENAI_API_KEY"),
        description="API key for the `openai` provider; falls back to OPENAI_API_KEY.",
    )
    vlm_timeout_s: float = Field(60.0, description="Timeout of one VLM HTTP call, in seconds.")
    vlm_max_attempts: int = Field(
        5, ge=1, description="Attempts per VLM call on timeouts, 429 and 5xx, with exponential back-off."
    )
    vlm_backoff_s: float = Field(1.0, description="First back-off wait; doubles each retry (with jitter).")
    vlm_backoff_max_s: float = Field(30.0, description="Longest single back-off wait, Retry-After included.")
    vlm_max_tokens_stage1: int = Field(512, description="Token budget of one segment summary.")
    vlm_max_tokens_stage2: int = Field(16, description="Token budget of the Stage-2 answer.")
    vlm_temperature: float | None = Field(
        None,
        ge=0,
        description="Sampling temperature sent to the VLM. Unset (the default): none is sent, so the provider's "
        "default decoding applies (the `hf` provider uses the model's generation config), as in the paper. "
        "0: greedy; above 0: sampling at that temperature.",
    )
    cache_ttl_s: int = Field(
        24 * 3600, ge=0, description="How long a VLM answer is cached for identical inputs, in seconds (0: no cache)."
    )
    vlm_max_concurrency: int = Field(
        0, ge=0, description="Most VLM requests in flight across all workers sharing this Redis (0: no cap)."
    )
    vlm_max_rpm: int = Field(0, ge=0, description="Most VLM requests per minute across all workers (0: no limit).")
    hf_device: str = Field("cpu", description="torch device of the `hf` provider (`cpu`, `cuda`, ...).")

    # --- The composite image (Ω) -----------------------------------------------------------
    composite_max_side: int = Field(1536, ge=64, description="Longest side of a segment's composite image, in pixels.")
    composite_format: Literal["jpeg", "png"] = Field("jpeg", description="Encoding of the composite.")
    composite_jpeg_quality: int = Field(
        90,
        ge=1,
        le=100,
        description="JPEG quality of the composite (with ALVA_COMPOSITE_FORMAT=jpeg); bytes sent against it: "
        "bench/results/image_tokens.md.",
    )
    frame_change_tolerance: float = Field(
        0.0,
        ge=0,
        le=255,
        description='With `frame_selection: "changed"`, a frame is left out of its composite when its mean absolute '
        "difference from the last kept frame (0-255 levels, over all pixels and channels) is at most this; "
        "0: only a pixel-identical frame is left out.",
    )
    verify_frames: Literal["header", "decode"] = Field(
        "header",
        description="`header`: PNG/JPEG frames are checked from their header, size and end marker and stored as "
        "sent; `decode`: every frame is decoded in full and re-encoded (slower, catches corruption inside a file).",
    )
    frame_format: Literal["jpeg", "png"] = Field(
        "jpeg", description="Encoding of frames stored in Redis (JPEG quality 95, or lossless PNG)."
    )

    # --- The API ---------------------------------------------------------------------------
    api_key: SecretStr | None = Field(
        None,
        description="When set, every route but /healthz needs `Authorization: Bearer <key>` (/readyz, "
        "/metrics and the docs too, unless ALVA_PUBLIC_DOCS opens the docs).",
    )
    max_upload_bytes: int = Field(256 * 1024 * 1024, description="Largest request body (413 above).")
    max_frames: int = Field(2001, ge=2, description="Most frames in one trajectory (413 above).")
    max_frame_pixels: int = Field(
        4096 * 4096, description="Most pixels in one frame; a larger image is refused (413) before it is decoded."
    )
    max_total_pixels: int = Field(
        2**28,
        description="Most pixels in all the frames of one assessment (805 MB as RGB), counted over every append "
        "of a stream too: frames can't add up to a bomb.",
    )
    stream_idle_s: int = Field(
        600,
        ge=1,
        description="An open stream with no append for this long (10 min: a trainer appends every step, "
        "so its client is gone) expires: it ends `failed` with the reason, its frames are deleted, "
        "and an append gets 410.",
    )
    max_open_streams: int = Field(
        1000,
        ge=1,
        description="Most streams open at once under one key prefix; one more gets 429 with Retry-After "
        "(the wait until the oldest idle one expires), so clients that never close cannot fill Redis.",
    )
    max_frame_bytes: int = Field(
        16 * 1024 * 1024,
        ge=1024,
        description="Largest file of one PNG/JPEG frame, in bytes (413 above). 16 MiB holds a lossless 1920x1080 "
        "frame of pure noise (6.2 MB) twice over, or a photographic 4096x4096 PNG; frames carry no metadata "
        "(ancillary PNG chunks and JPEG APPn/COM segments are dropped before a frame is stored).",
    )
    max_decode_pixels: int = Field(
        2**26,
        ge=1,
        description="Most pixels one API process decodes at once, across all concurrent uploads (503 with "
        "Retry-After above): 2^26 is 200 MB as RGB, four 4096x4096 frames or 32 1080p frames. Videos and "
        ".npz frames are decoded and re-encoded one frame at a time, so an upload holds one frame of it.",
    )
    max_instruction_chars: int = Field(2000, description="Longest instruction, in characters.")
    default_segment_length: int = Field(10, ge=2, description="Frames per segment F when a request gives none.")
    max_segment_length: int = Field(64, ge=2, description="Largest `segment_length` a request may ask for.")
    max_wait_s: float = Field(120.0, description="Longest `?wait=` a GET may hold the request.")
    public_docs: bool = Field(
        False,
        description="Serve /docs, /redoc and /openapi.json without the key even when ALVA_API_KEY is set "
        "(default false: with a key, only /healthz is open).",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="Seconds a connection has to deliver a complete request head (line and headers), from "
        "its opening or the end of the previous response; then it is closed (408 if it had begun), so slow clients "
        "cannot hold connections open.",
    )
    body_timeout_s: float = Field(
        30.0,
        gt=0,
        description="Seconds a request body may take to arrive, plus one second per ALVA_BODY_MIN_RATE "
        "bytes received; then 408 and the connection is closed (a body dribbled or shorter than its Content-Length).",
    )
    body_min_rate: int = Field(
        10240,
        ge=1,
        description="Bytes per second a body must keep up after ALVA_BODY_TIMEOUT_S (default 10 KiB/s): "
        "large uploads get the time their size needs, a dribbling client does not.",
    )
    redis_max_connections: int = Field(
        64,
        ge=2,
        description="Connections of one API process's async Redis pool; requests beyond it wait for a free "
        "connection (up to 10 s) instead of failing, so a burst of GETs never answers 503 while Redis is up.",
    )

    # --- Operations ------------------------------------------------------------------------
    log_format: Literal["json", "text"] = Field(
        "json", description="`json`: one JSON object per log line, with `assessment_id` where it applies."
    )
    log_level: str = Field("INFO", description="Level of the service's and workers' logs.")


@lru_cache
def get_settings() -> Settings:
    """The process's settings, read once from the environment."""
    return Settings()

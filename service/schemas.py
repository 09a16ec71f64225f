"""Response bodies of the HTTP contract (they document /docs; the store builds the data)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

Status = Literal["open", "queued", "running", "done", "invalid", "failed"]


class Accepted(BaseModel):
    id: str
    status: Literal["queued"]
    num_frames: int
    num_actions: int
    num_segments: int


class StreamState(BaseModel):
    id: str
    status: Literal["open", "running"]
    num_frames: int
    num_actions: int
    num_segments: int = Field(description="Segments known so far (all of them once closed).")


class SegmentOut(BaseModel):
    index: int
    frame_start: int = Field(description="First frame of the segment (inclusive).")
    frame_end: int = Field(description="Last frame of the segment (inclusive); shared with the next segment.")
    status: Literal["queued", "running", "done", "failed"]
    summary: str | None = None
    latency_s: float | None = Field(None, description="Seconds of the segment's VLM call (0 when cached).")
    cached: bool | None = Field(None, description="The summary came from the answer cache (no VLM call).")
    error: str | None = None


class Stage2Out(BaseModel):
    response: str = Field(description="The raw Stage-2 answer (kept as is when it is invalid).")
    latency_s: float
    cached: bool = False


class AssessmentOut(BaseModel):
    id: str
    status: Status
    score: int | None = Field(None, description="0-3, set only when status is done.")
    segments: list[SegmentOut]
    stage2: Stage2Out | None = None
    error: str | None = None
    provider: str | None = None
    model: str | None = None
    prompt_version: str | None = None
    instruction: str
    num_frames: int
    num_actions: int
    options: dict[str, Any]
    metadata: Any = None
    created_at: str
    finished_at: str | None = None


class ErrorOut(BaseModel):
    detail: str = Field(description="What is wrong and how to fix it.")

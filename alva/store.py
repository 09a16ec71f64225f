"""Where an assessment lives in Redis, shared by the API (which writes it) and the workers.

Keys, all under `ALVA_KEY_PREFIX` (default `alva`); every key of one assessment or comparison
expires after `ALVA_DATA_TTL_S` (the shared ones marked * below have no TTL and stay bounded):

- `{p}:a:{id}`           hash: `meta` (JSON, fixed at creation), `status`, and once final `result` (JSON)
- `{p}:a:{id}:frames`    list: the encoded frames I_0 … I_T (JPEG or PNG bytes)
- `{p}:a:{id}:seg:{k}`   hash: segment k's `status`, `summary`, `latency_s`, `error`, `image_format`
- `{p}:a:{id}:img:{k}`   string: segment k's composite image exactly as sent to the VLM
- `{p}:done:{id}`        pub/sub channel: one message when the assessment reaches a final status
- `{p}:stats:final`      hash*: count of assessments by final status (exported on /metrics)
- `{p}:vlm`              hash*: worker name -> "provider:model" of the live workers (for /readyz)
- `{p}:streams:open`     sorted set*: id -> time of the last append of every open stream (at most
                         `ALVA_MAX_OPEN_STREAMS` members; idle ones expire, see service/streams.py)
- `{p}:idem:{kind}:{h}`  string: the response of the request that first sent `Idempotency-Key` h
                         (sha256 of the header) to `kind` (assess, stream, compare)
- `{p}:c:{id}`           hash: a pairwise comparison (POST /compare): `meta` (JSON), `status`, `result` (JSON)
- `{p}:cdone:{id}`       pub/sub channel: one message when the comparison reaches a final status
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

FINAL_STATUSES = ("done", "invalid", "failed")


def utcnow() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclass(frozen=True)
class Keys:
    """Redis key names for one key prefix."""

    prefix: str = "alva"

    def assessment(self, aid: str) -> str:
        return f"{self.prefix}:a:{aid}"

    def frames(self, aid: str) -> str:
        return f"{self.prefix}:a:{aid}:frames"

    def segment(self, aid: str, k: int) -> str:
        return f"{self.prefix}:a:{aid}:seg:{k}"

    def image(self, aid: str, k: int) -> str:
        return f"{self.prefix}:a:{aid}:img:{k}"

    def done_channel(self, aid: str) -> str:
        return f"{self.prefix}:done:{aid}"

    @property
    def final_stats(self) -> str:
        return f"{self.prefix}:stats:final"

    @property
    def worker_vlms(self) -> str:
        return f"{self.prefix}:vlm"

    @property
    def open_streams(self) -> str:
        return f"{self.prefix}:streams:open"

    def idempotency(self, kind: str, key_hash: str) -> str:
        return f"{self.prefix}:idem:{kind}:{key_hash}"

    # RQ queue names: Stage 2 is listed first by workers, so ready summaries are scored first.
    @property
    def stage1_queue(self) -> str:
        return f"{self.prefix}-stage1"

    @property
    def stage2_queue(self) -> str:
        return f"{self.prefix}-stage2"

    def stage1_job_id(self, aid: str, k: int) -> str:
        return f"{aid}-s1-{k}"

    def stage2_job_id(self, aid: str) -> str:
        return f"{aid}-s2"

    # Pairwise comparisons (POST /compare): one record and one job on the Stage-2 queue each.
    def comparison(self, cid: str) -> str:
        return f"{self.prefix}:c:{cid}"

    def comparison_done_channel(self, cid: str) -> str:
        return f"{self.prefix}:cdone:{cid}"

    def compare_job_id(self, cid: str) -> str:
        return f"{cid}-cmp"


def _text(value: Any) -> str | None:
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def _decode_hash(raw: dict) -> dict[str, str]:
    return {_text(k): _text(v) for k, v in raw.items()}


def assemble(assessment_hash: dict, segment_hashes: list[dict]) -> dict[str, Any]:
    """The public JSON of an assessment (the GET /assess/{id} body) from its raw Redis hashes."""
    a = _decode_hash(assessment_hash)
    meta = json.loads(a["meta"])
    result = json.loads(a["result"]) if a.get("result") else {}
    segments = []
    for (k, (start, end)), raw in zip(enumerate(meta["segments"]), segment_hashes):
        s = _decode_hash(raw)
        latency = s.get("latency_s")
        segments.append(
            {
                "index": k,
                "frame_start": start,
                "frame_end": end,
                "status": s.get("status", "queued"),
                "summary": s.get("summary"),
                "latency_s": float(latency) if latency is not None else None,
                "cached": s.get("cached") == "1" if s.get("status") == "done" else None,
                "error": s.get("error"),
            }
        )
    status = a.get("status", "queued")
    return {
        "id": meta["id"],
        "status": status,
        "score": result.get("score") if status == "done" else None,
        "segments": segments,
        "stage2": result.get("stage2"),
        "error": result.get("error"),
        "provider": result.get("provider") or a.get("provider"),
        "model": result.get("model") or a.get("model"),
        "prompt_version": result.get("prompt_version") or a.get("prompt_version"),
        "instruction": meta["instruction"],
        "num_frames": meta["num_frames"],
        "num_actions": len(meta["actions"]),
        "options": meta["options"],
        "metadata": meta.get("metadata"),
        "created_at": meta["created_at"],
        "finished_at": result.get("finished_at"),
    }

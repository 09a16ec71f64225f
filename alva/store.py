"""The names of ALVA's Redis keys and RQ queues; what the keys hold is alva/records.py's.

Keys, all under `ALVA_KEY_PREFIX` (default `alva`); every key of one assessment or comparison
expires after `ALVA_DATA_TTL_S` (the shared ones marked * below have no TTL and stay bounded):

- `{p}:a:{id}`           hash: the assessment's record (its fields: alva/records.py)
- `{p}:a:{id}:frames`    list: the encoded frames I_0 … I_T (JPEG or PNG bytes)
- `{p}:a:{id}:seg:{k}`   hash: segment k's record (alva/records.py)
- `{p}:a:{id}:img:{k}`   string: segment k's composite image exactly as sent to the VLM
- `{p}:done:{id}`        pub/sub channel: one message when the assessment reaches a final status
- `{p}:stats:final`      hash*: count of assessments by final status (exported on /metrics)
- `{p}:vlm`              hash*: worker name -> "provider:model" of the live workers (for /readyz)
- `{p}:streams:open`     sorted set*: id -> time of the last append of every open stream (at most
                         `ALVA_MAX_OPEN_STREAMS` members; idle ones expire, see service/streams.py)
- `{p}:idem:{kind}:{h}`  string: the response of the request that first sent `Idempotency-Key` h
                         (sha256 of the header) to `kind` (assess, stream, compare)
- `{p}:c:{id}`           hash: a pairwise comparison's record (POST /compare; alva/records.py)
- `{p}:cdone:{id}`       pub/sub channel: one message when the comparison reaches a final status
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone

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

    def progress(self, aid: str) -> str:
        return f"{self.prefix}:a:{aid}:progress"

    def progress_claim(self, aid: str, k: int) -> str:
        return f"{self.prefix}:a:{aid}:progress:{k}:claim"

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

"""Creating an assessment: frames and record written, and all its jobs enqueued, in one transaction.

What is written, and the job graph (one Stage-1 job per segment and a Stage-2 job depending on
all of them, with Retry and the data TTL on every key), is alva/records.py's. Here: it all goes
into a single MULTI/EXEC: if Redis is unreachable, nothing is written; once EXEC succeeds,
nothing accepted can be lost.

A request with an `Idempotency-Key` header is created once: the key's first response is stored,
in the same transaction as the record, and returned again for a retry with the same key.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

from redis import Redis
from redis.exceptions import RedisError, WatchError

from alva import records
from alva.segments import split_segments
from alva.settings import Settings
from alva.store import Keys
from service.errors import IdempotencyMismatch, InvalidTrajectory, QueueUnavailable
from service.trajectory import Options, Trajectory


@contextmanager
def queue_errors():
    """Redis unreachable: a 503 that says nothing was stored."""
    try:
        yield
    except RedisError as exc:
        raise QueueUnavailable(
            f"the queue (Redis) cannot be reached ({exc.__class__.__name__}); nothing was stored, retry later"
        ) from None


IDEMPOTENCY_HEADER = "Idempotency-Key"
MAX_IDEMPOTENCY_KEY_CHARS = 255


@dataclass(frozen=True)
class Idempotency:
    """A request's `Idempotency-Key`: the Redis key its first response is kept under, and a
    fingerprint of what the request asks for (its parsed content, not its bytes: a multipart
    retry has a new boundary)."""

    redis_key: str
    fingerprint: str

    @classmethod
    def of(cls, header: str | None, settings: Settings, kind: str, *parts: bytes | str) -> Idempotency | None:
        """None without the header; 422 for a header that is not 1 to 255 printable ASCII characters."""
        if header is None:
            return None
        if not 0 < len(header) <= MAX_IDEMPOTENCY_KEY_CHARS or not (header.isascii() and header.isprintable()):
            raise InvalidTrajectory(
                f"{IDEMPOTENCY_HEADER}: send 1 to {MAX_IDEMPOTENCY_KEY_CHARS} printable ASCII characters "
                "(e.g. a UUID), the same for every retry of one request"
            )
        digest = hashlib.sha256()
        for part in parts:
            data = part.encode("utf-8", "surrogatepass") if isinstance(part, str) else part
            digest.update(len(data).to_bytes(8, "big") + data)
        key_hash = hashlib.sha256(header.encode()).hexdigest()
        return cls(Keys(settings.key_prefix).idempotency(kind, key_hash), digest.hexdigest())

    def stored(self, response: dict) -> str:
        return json.dumps({"fingerprint": self.fingerprint, "response": response})

    def replay(self, raw: bytes | str) -> dict:
        """The first response, if this request is the same as the first; 422 if not."""
        first = json.loads(raw)
        if first["fingerprint"] != self.fingerprint:
            raise IdempotencyMismatch(
                f"{IDEMPOTENCY_HEADER}: this key was already used for a different request "
                f"(id {first['response']['id']}); send a new key for a new request, "
                "or the same body to get the first one's answer"
            )
        return first["response"]


def create_once(
    redis: Redis, settings: Settings, idempotency: Idempotency | None, write: Callable
) -> tuple[dict, bool]:
    """Run `write(pipe)` (it queues a creation on a MULTI pipeline and returns the response) in
    one transaction with the idempotency record; returns (response, replayed)."""
    with queue_errors(), redis.pipeline(transaction=True) as pipe:
        for _ in range(3):  # a WatchError means a request with this key committed first: replay it
            try:
                if idempotency is not None:
                    pipe.watch(idempotency.redis_key)
                    first = pipe.get(idempotency.redis_key)
                    if first is not None:
                        return idempotency.replay(first), True
                pipe.multi()
                response = write(pipe)
                if idempotency is not None:
                    pipe.set(idempotency.redis_key, idempotency.stored(response), ex=settings.data_ttl_s)
                pipe.execute()
                return response, False
            except WatchError:
                pipe.reset()
    raise QueueUnavailable(f"{IDEMPOTENCY_HEADER}: the key kept changing during this request; retry it")


def new_meta(aid: str, instruction: str, options: Options, frame_size: list[int]) -> dict:
    """The record's meta for checked options (their `metadata` kept apart, as GET shows it)."""
    return records.new_meta(aid, instruction, options.model_dump(exclude={"metadata"}), options.metadata, frame_size)


def create_assessment(
    redis: Redis, settings: Settings, trajectory: Trajectory, idempotency_key: str | None = None
) -> tuple[dict, bool]:
    """Store a checked trajectory and enqueue its jobs; returns (the 202 body, replayed)."""
    aid = uuid.uuid4().hex
    segment_length = trajectory.options.segment_length
    assert segment_length is not None  # a Trajectory's options are checked: the default is filled in
    segments = split_segments(len(trajectory.frames), segment_length)
    first = trajectory.frames[0]
    meta = new_meta(aid, trajectory.instruction, trajectory.options, [first.width, first.height]) | {
        "actions": trajectory.actions,
        "num_frames": len(trajectory.frames),
        "segments": [[s.frame_start, s.frame_end] for s in segments],
    }
    encoded = [frame.encoded for frame in trajectory.frames]
    idempotency = Idempotency.of(
        idempotency_key,
        settings,
        "assess",
        trajectory.instruction,
        json.dumps(trajectory.actions),
        json.dumps(trajectory.options.model_dump(), sort_keys=True),
        *encoded,
    )

    def write(pipe) -> dict:
        records.write_assessment(pipe, redis, settings, meta, encoded, segments)
        return {
            "id": aid,
            "status": "queued",
            "num_frames": len(trajectory.frames),
            "num_actions": len(trajectory.actions),
            "num_segments": len(segments),
        }

    return create_once(redis, settings, idempotency, write)

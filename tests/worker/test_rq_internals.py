"""RQ's internals that worker/classes.py and worker/run.py rely on, checked one by one.

ALVA's worker classes override and call private or undocumented parts of RQ (pinned in
pyproject.toml to the minor version they were written against). When RQ is upgraded, this test
names exactly what moved, before a worker fails at run time (a missed heartbeat, a job that is
never handed back).
"""

from __future__ import annotations

import inspect

import pytest
import rq
from redis import Redis
from rq import Queue, SimpleWorker, Worker
from rq.job import Job
from rq.registry import StartedJobRegistry

# method -> the parameter names (after self) our code passes or overrides with, in order.
WORKER_METHODS = {
    # worker/classes.py: overridden
    "subscribe": [],
    "get_heartbeat_ttl": ["job", "working_time"],
    "handle_job_success": ["job", "queue", "started_job_registry", "execution"],
    "handle_job_failure": ["job", "queue", "started_job_registry", "exc_string", "execution"],
    "execute_job": ["job", "queue"],
    "request_force_stop": ["signum", "frame"],
    "_install_signal_handlers": [],
    "procline": ["message"],
    "heartbeat": ["timeout", "pipeline"],
    # worker/classes.py: called
    "prepare_execution": ["job"],
    "maintain_heartbeats": ["job", "execution"],
    "perform_job": ["job", "queue", "execution"],
    "set_state": ["state", "pipeline"],
    "get_current_job": [],
    "get_state": [],
    "handle_payload": ["message"],
    "_pubsub_exception_handler": ["exc", "pubsub", "pubsub_thread"],
    # worker/run.py: called
    "register_death": [],
}
# keyword arguments worker/run.py passes.
WORKER_INIT_KWARGS = [
    "queues",
    "name",
    "connection",
    "serializer",
    "job_monitoring_interval",
    "maintenance_interval",
    "worker_ttl",
]
WORK_KWARGS = ["burst", "logging_level", "with_scheduler"]
# instance attributes read or written.
WORKER_ATTRIBUTES = [
    "_stop_requested",
    "_shutdown_requested_date",
    "pubsub_channel_name",
    "connection",
    "queues",
    "log",
    "name",
    "death_penalty_class",
]


def _params(func) -> list[str]:
    return [p for p in inspect.signature(func).parameters if p != "self"]


def test_rq_is_the_pinned_minor_version():
    major, minor = (int(x) for x in rq.__version__.split(".")[:2])
    assert (major, minor) == (3, 1), (
        f"rq {rq.__version__} is installed; worker/classes.py and worker/run.py were checked against 3.1 "
        "(pyproject.toml pins rq>=3.1,<3.2): re-check the internals below, then move the pin and this test"
    )


@pytest.mark.parametrize("name", sorted(WORKER_METHODS))
def test_worker_method_keeps_its_signature(name):
    method = getattr(Worker, name, None)
    assert callable(method), f"rq {rq.__version__}: Worker.{name} is gone; worker/classes.py or worker/run.py uses it"
    expected = WORKER_METHODS[name]
    got = _params(method)
    assert got[: len(expected)] == expected, (
        f"rq {rq.__version__}: Worker.{name} now takes {got}, not {expected}; "
        "update the override or the call in worker/classes.py / worker/run.py"
    )


def test_simple_worker_still_inherits_the_work_horse_methods():
    for name in ("execute_job", "perform_job", "prepare_execution", "maintain_heartbeats"):
        assert callable(getattr(SimpleWorker, name, None)), f"rq {rq.__version__}: SimpleWorker.{name} is gone"


def test_worker_constructor_and_work_loop_keep_their_keywords():
    init = _params(Worker.__init__)
    missing = [k for k in WORKER_INIT_KWARGS if k not in init]
    assert not missing, f"rq {rq.__version__}: Worker() no longer takes {missing} (worker/run.py:_make_worker)"
    work = _params(Worker.work)
    missing = [k for k in WORK_KWARGS if k not in work]
    assert not missing, f"rq {rq.__version__}: Worker.work() no longer takes {missing} (worker/run.py)"


def test_worker_instance_attributes_exist():
    # prepare_for_work=False: no connection is made, the attributes are set all the same.
    worker = SimpleWorker(["q"], connection=Redis(port=1), prepare_for_work=False)
    missing = [a for a in WORKER_ATTRIBUTES if not hasattr(worker, a)]
    assert not missing, f"rq {rq.__version__}: a worker has no {missing} any more (worker/classes.py, worker/run.py)"
    assert worker._stop_requested is False
    assert worker._shutdown_requested_date is None


def test_registries_and_requeue_used_by_the_hand_back():
    assert _params(StartedJobRegistry.remove_executions)[:1] == ["job"], (
        f"rq {rq.__version__}: StartedJobRegistry.remove_executions(job) changed (worker/run.py cold stop)"
    )
    enqueue = _params(Queue.enqueue_job)
    assert enqueue[:1] == ["job"] and "at_front" in enqueue, (
        f"rq {rq.__version__}: Queue.enqueue_job(job, at_front=...) changed to {enqueue} (worker/run.py cold stop)"
    )
    assert isinstance(getattr(Queue, "ready_job_registry", None), property), (
        f"rq {rq.__version__}: Queue.ready_job_registry is gone (worker/classes.py:_drain_ready)"
    )
    assert isinstance(getattr(Job, "started_job_registry", None), property), (
        f"rq {rq.__version__}: Job.started_job_registry is gone (worker/run.py cold stop)"
    )


def test_helpers_imported_from_rq_modules():
    from rq.exceptions import StopRequested
    from rq.timeouts import TimerDeathPenalty
    from rq.utils import now
    from rq.worker import WorkerStatus

    assert issubclass(StopRequested, BaseException)
    assert callable(now) and now().tzinfo is not None, "rq.utils.now() must stay timezone-aware (request_force_stop)"
    assert {WorkerStatus.IDLE, WorkerStatus.BUSY} <= set(WorkerStatus)
    assert hasattr(TimerDeathPenalty, "setup_death_penalty")


def _state(redis: Redis, prefix_keys: list[bytes]) -> dict:
    """Every key's type, TTL (rounded to 10 s) and content, the times (created_at, enqueued_at) left out."""
    state = {}
    for key in sorted(prefix_keys):
        kind = redis.type(key)
        if kind == b"hash":
            value = {k: v for k, v in redis.hgetall(key).items() if k not in (b"enqueued_at", b"created_at")}
        elif kind == b"list":
            value = redis.lrange(key, 0, -1)
        elif kind == b"set":
            value = sorted(redis.smembers(key))
        else:
            value = redis.get(key)
        state[key] = (kind, round(redis.ttl(key), -1), value)
    return state


def test_enqueue_new_jobs_writes_what_rq_enqueue_job_writes(redis_url):
    """alva.records.enqueue_new_jobs writes new jobs in fewer commands than RQ's enqueue_job; the
    Redis state must be the same, field for field (the job hashes, TTLs, the queue, RQ's set of
    queues), so that RQ's workers cannot tell the difference."""
    from rq.serializers import JSONSerializer

    from alva.records import enqueue_new_jobs

    redis = Redis.from_url(redis_url)
    states = []
    for way in ("rq", "alva"):
        redis.flushdb()
        queue = Queue("q-internals", connection=redis, serializer=JSONSerializer)
        jobs = [
            Job.create(
                "worker.jobs.summarise_segment",
                args=["aid", k],
                id=f"aid-s1-{k}",
                connection=redis,
                serializer=JSONSerializer,
                timeout=600,
                ttl=3600,
                result_ttl=3600,
                failure_ttl=3600,
            )
            for k in range(3)
        ]
        with redis.pipeline(transaction=True) as pipe:
            if way == "rq":
                for job in jobs:
                    queue.enqueue_job(job, pipeline=pipe)
            else:
                enqueue_new_jobs(pipe, queue, jobs)
            pipe.execute()
        states.append(_state(redis, list(redis.scan_iter(count=1000))))
    assert states[0] == states[1]
    assert b"aid-s1-2" in states[1][b"rq:queue:q-internals"][2]
    assert states[1][b"rq:job:aid-s1-0"][2][b"status"] == b"queued"
    redis.flushdb()

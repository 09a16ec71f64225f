"""ALVA's RQ worker classes: RQ's, with the three changes this service needs.

1. Prompt shutdown. RQ's command listener polls with a 60 s timeout and closing it waits for
   that poll, so an idle worker took a minute to stop after SIGTERM; it polls every second here.
2. Abandoned jobs are found fast. A job's execution lives in RQ's StartedJobRegistry for a
   heartbeat TTL of 3 heartbeats (`ALVA_JOB_HEARTBEAT_S`, default 10 s), renewed while the job
   runs (for `SimpleWorker` by a thread: RQ renews only forked work horses), and every worker
   cleans the registries every `ALVA_MAINTENANCE_INTERVAL_S`. A worker killed mid-job (SIGKILL,
   a lost machine) is noticed within heartbeat TTL + maintenance interval (45 s by default), and
   RQ re-queues its job (`Retry(max=ALVA_JOB_RETRIES)` on every job) instead of the 11 minutes
   RQ's defaults would take for a 600 s job timeout.
3. Ready dependents are never left waiting. RQ moves a dependent whose parents are all done to
   a "ready" registry and enqueues it at once, but concedes under contention (two segments
   finishing together) and leaves it to the next registry cleaning: Stage 2 then started up to a
   maintenance interval late. Every worker drains the ready registries after each job.
4. Hand-back on a forced stop. A second SIGTERM (cold shutdown) interrupts the running job with
   `JobHandedBack`; the job's failure callback leaves its retry in place, so RQ re-queues it for
   another worker instead of failing the assessment.
"""

from __future__ import annotations

import logging
import threading
from datetime import timedelta

from redis.exceptions import RedisError
from rq import Queue, SimpleWorker, Worker
from rq.exceptions import StopRequested
from rq.timeouts import TimerDeathPenalty
from rq.utils import now
from rq.worker import WorkerStatus

# A job's execution stays in RQ's StartedJobRegistry for this many heartbeats without a renewal:
# three lets two beats go missing (a slow Redis, a long GC pause) before the job counts as abandoned.
HEARTBEAT_TTL_BEATS = 3
# How often the command listener polls its pub/sub channel (RQ: 60 s), i.e. how long a stop
# request may wait to be noticed by an idle worker.
PUBSUB_POLL_S = 1
# A repeat of the first stop signal within this window is one signal (a pool and a terminal both
# sending it), not a request for a cold shutdown.
REPEAT_SIGNAL_WINDOW = timedelta(seconds=1)


class JobHandedBack(BaseException):
    """Raised inside a running job when its worker is stopped for good: the job goes back to its queue."""


class AlvaWorkerMixin:
    heartbeat_s: float = 10.0
    # Set by the RQ Worker this is mixed into (declared for the type checker).
    queues: list[Queue]
    log: logging.Logger

    def subscribe(self):
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(
            sleep_time=PUBSUB_POLL_S, daemon=True, exception_handler=self._pubsub_exception_handler
        )

    def get_heartbeat_ttl(self, job, working_time: float = 0.0) -> int:
        return int(self.heartbeat_s * HEARTBEAT_TTL_BEATS)

    def handle_job_success(self, *args, **kwargs):
        super().handle_job_success(*args, **kwargs)
        self._drain_ready()

    def handle_job_failure(self, *args, **kwargs):
        super().handle_job_failure(*args, **kwargs)
        self._drain_ready()

    def _drain_ready(self) -> None:
        for queue in self.queues:
            try:
                queue.ready_job_registry.cleanup()
            except RedisError as exc:  # the next job's drain, or RQ's maintenance, retries
                self.log.warning("could not drain the ready registry of %s: %s", queue.name, exc)


class AlvaSimpleWorker(AlvaWorkerMixin, SimpleWorker):
    """Runs jobs in its own process (the provider is loaded once), renewing their heartbeats."""

    def execute_job(self, job, queue):
        execution = self.prepare_execution(job)
        done = threading.Event()

        def beat():
            while not done.wait(self.heartbeat_s):
                try:
                    self.maintain_heartbeats(job, execution)
                except Exception as exc:  # a missed beat is retried at the next one
                    self.log.warning("heartbeat of job %s failed: %s", job.id, exc)

        beater = threading.Thread(target=beat, name="alva-heartbeat", daemon=True)
        beater.start()
        try:
            self.perform_job(job, queue, execution)
        finally:
            done.set()
            beater.join()
            self.set_state(WorkerStatus.IDLE)

    def request_force_stop(self, signum, frame):
        # RQ ignores a repeat of the first signal within a second (a pool and a terminal both sending it).
        if self._shutdown_requested_date and now() - self._shutdown_requested_date < REPEAT_SIGNAL_WINDOW:
            return
        job = self.get_current_job() if self.get_state() == WorkerStatus.BUSY else None
        if job is None:
            return super().request_force_stop(signum, frame)
        self.log.warning("Worker %s: cold shut down; handing job %s back to its queue", self.name, job.id)
        self._stop_requested = True
        raise JobHandedBack(f"worker {self.name} was stopped")


class AlvaThreadWorker(AlvaSimpleWorker):
    """One of several workers in threads of one process (`alva worker --threads T`).

    VLM calls are I/O-bound: T threads keep T calls in flight for the memory of one process.
    Signals belong to the main thread (`worker.run`), which stops these workers; job timeouts
    use a timer thread instead of SIGALRM.
    """

    death_penalty_class = TimerDeathPenalty

    def _install_signal_handlers(self):
        pass

    def procline(self, message):
        pass  # one process title for all threads

    def heartbeat(self, *args, **kwargs):
        # RQ's idle loop re-blocks on the queues after each timeout without looking at stop
        # requests (a signal would interrupt it, but signals go to the main thread); it calls
        # heartbeat() each round, so an idle thread stops here within one dequeue timeout.
        if self._stop_requested and self.get_state() != WorkerStatus.BUSY:
            raise StopRequested()
        return super().heartbeat(*args, **kwargs)


class AlvaForkWorker(AlvaWorkerMixin, Worker):
    """RQ's default model: a work horse forked per job (RQ renews its heartbeats itself)."""

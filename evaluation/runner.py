"""`alva eval run`: submit every trajectory of a data set, with bounded concurrency; resumable.

A run folder holds:

    run.json              the configuration (options, data set path and fingerprint, URL)
    pending.jsonl         {"id", "assessment_id"}: appended as soon as the service accepted (202)
    results.jsonl         one line per trajectory that reached a final status: its label, the
                          status and score, and the raw GET /assess/{id} body
    pairs_pending.jsonl   the same for the pairwise mode (`--pairwise`) ...
    pairs.jsonl           ... one line per compared pair, with the raw GET /compare/{id} body

Resuming (running the same command again) reads these files: a trajectory with a result is not
submitted again, an accepted one without a result is polled again by its id (resubmitted only if
the service no longer knows it, 404), and only the rest is submitted. `--retry-failed` submits
again those that ended `failed` (an infrastructure error) or were refused.
"""

from __future__ import annotations

import concurrent.futures as cf
import fcntl
import hashlib
import json
import os
import threading
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from alva.client import FINAL_STATUSES as FINAL
from alva.client import AuthError, Client, Refused, Unreachable
from evaluation.dataset import Dataset, label_of

RUN_FORMAT = "alva-eval-run/1"

# The paper's ablation configurations, in the order of its table.
ABLATIONS: dict[str, tuple[bool, bool]] = {  # name -> (use_actions, use_timesteps)
    "video": (False, False),
    "timesteps": (False, True),
    "actions": (True, False),
    "both": (True, True),
}
ABLATION_LABELS = {
    "video": "video only",
    "timesteps": "+ timesteps",
    "actions": "+ actions",
    "both": "+ timesteps + actions",
}


@contextmanager
def _guarded(summary, stop: threading.Event, lock: threading.Lock, label: str):
    """One submission's failures: a refused key or an unreachable service stops the run, a
    refused request is noted and the run goes on."""
    try:
        yield
    except AuthError as exc:
        summary.aborted = f"the service refused the API key: {exc}"
        stop.set()
    except Unreachable as exc:
        summary.aborted = str(exc)
        stop.set()
    except Refused as exc:
        with lock:
            summary.errors.append(f"{label}: {exc}")


def result_key(tid: str, repeat: int = 0) -> str:
    """A result's key in the run folder: the trajectory id, with `#k` for test–retest repeat k ≥ 1."""
    return tid if repeat == 0 else f"{tid}#{repeat}"


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


MODES = ("two-stage", "one-stage")
FRAME_SELECTIONS = ("all", "changed")


@dataclass(frozen=True)
class RunConfig:
    """What the service is asked to do with every trajectory of a run.

    Beyond the paper's three options, the ones that change the answers (issue 11), each off by
    default: `mode` (the one-stage baseline), `prompt_variant` (a paraphrase set of the prompts),
    `frame_selection` (`changed`: frames with no visible change left out of the composites),
    `samples` k (Stage 2 asked k times, majority vote), `distribution` (the digits' probabilities
    and `expected_score`) and `explain` (which segment first went wrong). Only the ones set go
    into `options()` and the run's name, so a paper-configuration run keeps its name and options.
    """

    segment_length: int = 10
    use_actions: bool = True
    use_timesteps: bool = True
    mode: str = "two-stage"
    prompt_variant: str | None = None
    frame_selection: str = "all"
    samples: int | None = None
    distribution: bool = False
    explain: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.frame_selection not in FRAME_SELECTIONS:
            raise ValueError(
                f"frame_selection must be one of {', '.join(FRAME_SELECTIONS)}, not {self.frame_selection!r}"
            )
        if self.samples is not None and not 1 <= self.samples <= 16:
            raise ValueError(f"samples must be in 1..16, not {self.samples}")

    @property
    def ablation(self) -> str:
        return next(k for k, v in ABLATIONS.items() if v == (self.use_actions, self.use_timesteps))

    @property
    def is_plain(self) -> bool:
        """The paper's pipeline with none of the extra options: the ablation and F tables use these."""
        return self == RunConfig(self.segment_length, self.use_actions, self.use_timesteps)

    def plain(self) -> "RunConfig":
        return RunConfig(self.segment_length, self.use_actions, self.use_timesteps)

    def _extras(self) -> list[tuple[str, str]]:
        """(name suffix, label part) of each extra option set."""
        out = []
        if self.mode != "two-stage":
            out.append((self.mode, self.mode))
        if self.prompt_variant is not None:
            out.append((f"pv-{self.prompt_variant}", f"prompts {self.prompt_variant}"))
        if self.frame_selection != "all":
            out.append((f"fs-{self.frame_selection}", f"frames {self.frame_selection}"))
        if self.samples is not None:
            out.append((f"k{self.samples}", f"{self.samples} samples"))
        if self.distribution:
            out.append(("dist", "distribution"))
        if self.explain:
            out.append(("explain", "explain"))
        return out

    @property
    def name(self) -> str:
        return "-".join([f"F{self.segment_length}-{self.ablation}"] + [n for n, _ in self._extras()])

    @property
    def label(self) -> str:
        return ", ".join([f"F={self.segment_length}", ABLATION_LABELS[self.ablation]] + [x for _, x in self._extras()])

    def options(self) -> dict:
        out: dict[str, Any] = {
            "segment_length": self.segment_length,
            "use_actions": self.use_actions,
            "use_timesteps": self.use_timesteps,
        }
        if self.mode != "two-stage":
            out["mode"] = self.mode
        if self.prompt_variant is not None:
            out["prompt_variant"] = self.prompt_variant
        if self.frame_selection != "all":
            out["frame_selection"] = self.frame_selection
        if self.samples is not None:
            out["samples"] = self.samples
        if self.distribution:
            out["distribution"] = True
        if self.explain:
            out["explain"] = True
        return out

    @classmethod
    def from_options(cls, options: dict) -> "RunConfig":
        return cls(
            int(options["segment_length"]),
            bool(options["use_actions"]),
            bool(options["use_timesteps"]),
            mode=options.get("mode", "two-stage"),
            prompt_variant=options.get("prompt_variant"),
            frame_selection=options.get("frame_selection", "all"),
            samples=options.get("samples"),
            distribution=bool(options.get("distribution", False)),
            explain=bool(options.get("explain", False)),
        )


# --- the run folder ---------------------------------------------------------------------------


def read_jsonl(path: Path) -> list[dict]:
    """The lines of a JSONL file; a torn last line (a crash mid-write) is skipped."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


@contextmanager
def folder_lock(root: Path, holder: str, error: type[Exception]) -> Iterator[None]:
    """An exclusive lock on `root/.lock` while a run writes in `root`; `error` if another holds it."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise error(f"{root} is in use by another {holder}; wait for it or stop it") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


class RunStore:
    """The files of one run folder; appends are serialised and flushed to disk at once."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self._lock = threading.Lock()

    @property
    def info_path(self) -> Path:
        return self.root / "run.json"

    def exists(self) -> bool:
        return self.info_path.exists()

    def info(self) -> dict:
        return json.loads(self.info_path.read_text())

    def config(self) -> RunConfig:
        return RunConfig.from_options(self.info()["options"])

    def init(self, dataset: Dataset, config: RunConfig, url: str, repeats: int = 1) -> tuple[dict, list[str]]:
        """Create run.json, or check that an existing one matches; returns (info, notices).

        `repeats` (test–retest) is recorded as the most any invocation asked for: a resume with
        more repeats adds them, one with fewer keeps those already made."""
        notices: list[str] = []
        self.root.mkdir(parents=True, exist_ok=True)
        if self.exists():
            info = self.info()
            if info.get("options") != config.options():
                raise ValueError(
                    f"{self.root} holds a run with options {info.get('options')}, not {config.options()}; "
                    "resume it with the same options, or give another --out"
                )
            if info.get("dataset_fingerprint") != dataset.fingerprint():
                notices.append(
                    "the data set's index changed since this run started; "
                    "trajectories already assessed keep their results"
                )
                info["dataset_fingerprint"] = dataset.fingerprint()
            if info.get("url") != url:
                notices.append(f"resuming against {url} (the run started against {info.get('url')})")
                info["url"] = url
            info["resumed_at"] = now()
            info["repeats"] = max(int(info.get("repeats", 1)), repeats)
        else:
            info = {
                "format": RUN_FORMAT,
                "name": config.name,
                "label": config.label,
                "options": config.options(),
                "dataset": str(dataset.root),
                "dataset_name": dataset.name,
                "dataset_fingerprint": dataset.fingerprint(),
                "dataset_params": dataset.info.get("params"),
                "num_trajectories": len(dataset),
                "repeats": repeats,
                "url": url,
                "created_at": now(),
            }
        self.info_path.write_text(json.dumps(info, indent=2) + "\n")
        return info, notices

    def locked(self):
        """Held while a run writes here: a second `alva eval run` on the same folder is refused."""
        return folder_lock(self.root, "`alva eval` process", ValueError)

    def _append(self, name: str, record: dict) -> None:
        line = json.dumps(record) + "\n"
        with self._lock, open(self.root / name, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def add_pending(self, tid: str, aid: str) -> None:
        self._append("pending.jsonl", {"id": tid, "assessment_id": aid, "at": now()})

    def add_result(self, record: dict) -> None:
        self._append("results.jsonl", record)

    def add_pair_pending(self, key: str, cid: str) -> None:
        self._append("pairs_pending.jsonl", {"pair": key, "comparison_id": cid, "at": now()})

    def add_pair(self, record: dict) -> None:
        self._append("pairs.jsonl", record)

    def results(self) -> dict[str, dict]:
        """Trajectory id -> the latest result line of its first assessment (repeat 0)."""
        return {r["id"]: r for r in read_jsonl(self.root / "results.jsonl") if r.get("repeat", 0) == 0}

    def all_results(self) -> dict[str, dict]:
        """result_key(id, repeat) -> the latest result line, every repeat."""
        return {result_key(r["id"], r.get("repeat", 0)): r for r in read_jsonl(self.root / "results.jsonl")}

    def repeat_results(self) -> dict[str, list[dict]]:
        """Trajectory id -> its result lines in repeat order (test–retest), the latest of each repeat."""
        by_id: dict[str, dict[int, dict]] = {}
        for r in read_jsonl(self.root / "results.jsonl"):
            by_id.setdefault(r["id"], {})[int(r.get("repeat", 0))] = r
        return {tid: [reps[k] for k in sorted(reps)] for tid, reps in by_id.items()}

    def pending(self) -> dict[str, str]:
        """result_key -> the id of its accepted assessment."""
        return {r["id"]: r["assessment_id"] for r in read_jsonl(self.root / "pending.jsonl")}

    def pairs(self) -> dict[str, dict]:
        return {r["pair"]: r for r in read_jsonl(self.root / "pairs.jsonl")}

    def pairs_pending(self) -> dict[str, str]:
        return {r["pair"]: r["comparison_id"] for r in read_jsonl(self.root / "pairs_pending.jsonl")}


# --- running ----------------------------------------------------------------------------------


@dataclass
class RunSummary:
    total: int = 0
    already_done: int = 0
    submitted: int = 0  # POST /assess (or /compare) accepted in this invocation
    resumed: int = 0  # accepted in an earlier invocation, polled again by id
    statuses: Counter = field(default_factory=Counter)  # final statuses reached in this invocation
    timed_out: int = 0
    errors: list[str] = field(default_factory=list)
    aborted: str | None = None  # why the run stopped early (auth, unreachable, interrupted)

    def line(self, what: str = "trajectories") -> str:
        parts = [f"{self.total} {what}", f"{self.already_done} already done", f"{self.submitted} submitted"]
        if self.resumed:
            parts.append(f"{self.resumed} resumed")
        parts += [f"{n} {s}" for s, n in sorted(self.statuses.items())]
        if self.timed_out:
            parts.append(f"{self.timed_out} still pending (rerun to resume)")
        return ", ".join(parts)


def _wait_final(
    get: Callable[[float], dict | None], timeout_s: float, stop: threading.Event, poll_s: float
) -> dict | None | str:
    """Poll until final; the final body, None on 404, or 'timeout' / 'stopped'."""
    deadline = time.monotonic() + timeout_s
    while True:
        if stop.is_set():
            return "stopped"
        left = deadline - time.monotonic()
        if left <= 0:
            return "timeout"
        body = get(min(left, poll_s))
        if body is None:
            return None
        if body["status"] in FINAL:
            return body


def _pool_run(items: list, work: Callable[[Any], None], concurrency: int, stop: threading.Event, bar) -> None:
    """Run `work` over items on `concurrency` threads; Ctrl-C stops promptly (in-flight ids are kept)."""
    with cf.ThreadPoolExecutor(max_workers=max(1, concurrency), thread_name_prefix="alva-eval") as pool:
        futures = {pool.submit(work, item) for item in items}
        try:
            while futures:
                done, futures = cf.wait(futures, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    f.result()  # errors are handled inside `work`; this re-raises bugs
                    bar.update(1)
                if stop.is_set():
                    for f in futures:
                        f.cancel()
        except BaseException:
            stop.set()
            for f in futures:
                f.cancel()
            raise


@dataclass(frozen=True)
class _Task:
    """What differs between the two resumable modes of a run: assessments and comparisons."""

    what: str  # "assessment" or "comparison", for messages
    key: Callable[[Any], str]  # an item -> its key in the run folder (trajectory id, pair key)
    post: Callable[[Any, threading.Event], dict]  # submit an item; the 202 body
    get: Callable[[str, float, threading.Event], dict | None]  # (id, wait_s, stop) -> the body, None on 404
    add_pending: Callable[[str, str], None]  # (key, id): note an accepted submission
    record: Callable[..., dict]  # (item, id, body, status, submitted_at, wall_s, extra) -> its result line
    add_record: Callable[[dict], None]  # append a result line
    on_unknown: Callable[[str, str], None]  # (key, id): a pending id the service no longer knows


def _run_resumable(
    task: _Task,
    todo: list,
    pending: dict[str, str],
    redo: set[str],
    summary: RunSummary,
    concurrency: int,
    timeout_s: float,
    poll_s: float,
    bar_args: dict,
) -> None:
    """Bring every item of `todo` to a final status: poll again the ones accepted earlier
    (`pending`: key -> id, except the keys in `redo`, whose earlier result is being retried),
    submit the rest, append each final body as a result line; counts go to `summary`."""
    from tqdm import tqdm

    stop = threading.Event()
    lock = threading.Lock()

    def finish(item, rid: str | None, body: dict | None, submitted_at: str, began: float, **extra) -> None:
        status = body["status"] if body else extra.pop("status")
        wall_s = round(time.monotonic() - began, 3)
        task.add_record(task.record(item, rid, body, status, submitted_at, wall_s, extra))
        with lock:
            summary.statuses[status] += 1

    def wait(rid: str) -> dict | None | str:
        return _wait_final(lambda w: task.get(rid, w, stop), timeout_s, stop, poll_s)

    def resume(key: str, rid: str) -> dict | str | None:
        """The final body of an earlier submission, or None when the service no longer knows it."""
        body = wait(rid)
        if body is None:
            task.on_unknown(key, rid)
        else:
            with lock:
                summary.resumed += 1
        return body

    def work(item) -> None:
        if stop.is_set():
            return
        key = task.key(item)
        began = time.monotonic()
        submitted_at = now()
        rid = None if key in redo else pending.get(key)
        with _guarded(summary, stop, lock, key):
            body = resume(key, rid) if rid else None
            if body is None:
                try:
                    accepted = task.post(item, stop)
                except Refused as exc:
                    finish(
                        item,
                        None,
                        None,
                        submitted_at,
                        began,
                        status="rejected",
                        error=exc.detail,
                        http_status=exc.status,
                    )
                    return
                rid = accepted["id"]
                task.add_pending(key, rid)
                with lock:
                    summary.submitted += 1
                body = wait(rid)
                if body is None:
                    raise Unreachable(f"{task.what} {rid} of {key} vanished right after it was accepted")
            if body == "timeout":
                with lock:
                    summary.timed_out += 1
                return
            if isinstance(body, str):  # the only other str: "stopped"
                return
            finish(item, rid, body, submitted_at, began)

    with tqdm(total=summary.total, initial=summary.already_done, **bar_args) as bar:
        try:
            _pool_run(todo, work, concurrency, stop, bar)
        except KeyboardInterrupt:
            summary.aborted = "interrupted: rerun the same command to resume"


def run_assessments(
    dataset: Dataset,
    out: Path | str,
    client: Client,
    config: RunConfig,
    concurrency: int = 8,
    timeout_s: float = 900.0,
    retry_failed: bool = False,
    progress: bool = True,
    poll_s: float = 5.0,
    log: Callable[[str], None] = lambda s: None,
    extra_options: dict | None = None,
    repeats: int = 1,
) -> RunSummary:
    """Assess every trajectory of `dataset` under `config`, into the run folder `out`.

    `extra_options` go into every request's options beside the configuration's (e.g.
    `{"cache": False}`); they are not part of the run's identity. `repeats` R > 1 (test–retest)
    assesses every trajectory R times, independently: the cache is bypassed (`cache: false`),
    and each result line carries its `repeat` 0 … R−1.
    """
    if repeats < 1:
        raise ValueError("repeats must be at least 1")
    if repeats > 1:
        if (extra_options or {}).get("cache") is True:
            raise ValueError("--repeats needs fresh answers: it bypasses the cache, so leave --cache out")
        extra_options = {**(extra_options or {}), "cache": False}
    store = RunStore(out)
    with store.locked():
        return _run_assessments(
            store,
            dataset,
            client,
            config,
            concurrency,
            timeout_s,
            retry_failed,
            progress,
            poll_s,
            log,
            extra_options,
            repeats,
        )


def _run_assessments(
    store, dataset, client, config, concurrency, timeout_s, retry_failed, progress, poll_s, log, extra_options, repeats
) -> RunSummary:
    info, notices = store.init(dataset, config, client.url, repeats)
    for n in notices:
        log(n)
    results = store.all_results()
    retry = ("failed", "rejected") if retry_failed else ()
    items = [(e, k) for k in range(int(info.get("repeats", repeats))) for e in dataset]
    keys = {id(item): result_key(item[0]["id"], item[1]) for item in items}
    todo = [it for it in items if keys[id(it)] not in results or results[keys[id(it)]]["status"] in retry]
    summary = RunSummary(total=len(items), already_done=len(items) - len(todo))
    options = {**(extra_options or {}), **config.options()}

    def post(item: tuple[dict, int], stop: threading.Event) -> dict:
        entry, repeat = item
        about: dict[str, Any] = {"dataset": dataset.name, "trajectory": entry["id"], "run": config.name}
        if repeat:
            about["repeat"] = repeat
        return client.submit(dataset.path(entry), options={**options, "metadata": {"eval": about}}, stop=stop)

    def record(
        item: tuple[dict, int],
        aid: str | None,
        body: dict | None,
        status: str,
        submitted_at: str,
        wall_s: float,
        extra: dict,
    ) -> dict:
        entry, repeat = item
        return {
            "id": entry["id"],
            **({"repeat": repeat} if repeat else {}),
            "assessment_id": aid,
            "status": status,
            "score": body.get("score") if body else None,
            "label": label_of(entry),
            "submitted_at": submitted_at,
            "wall_s": wall_s,
            **extra,
            "result": body,
        }

    task = _Task(
        what="assessment",
        key=lambda item: result_key(item[0]["id"], item[1]),
        post=post,
        get=client.get,
        add_pending=store.add_pending,
        record=record,
        add_record=store.add_result,
        on_unknown=lambda tid, aid: log(
            f"{tid}: assessment {aid} is unknown to the service (expired?); submitting again"
        ),
    )
    redo = {keys[id(it)] for it in todo if keys[id(it)] in results}
    _run_resumable(
        task,
        todo,
        store.pending(),
        redo,
        summary,
        concurrency,
        timeout_s,
        poll_s,
        dict(unit="traj", desc=config.name, disable=not progress),
    )
    return summary


# --- the pairwise mode ------------------------------------------------------------------------


def has_summaries(record: dict) -> bool:
    body = record.get("result") or {}
    segments = body.get("segments") or []
    return bool(segments) and all(s["status"] == "done" for s in segments)


def pair_key(a: str, b: str) -> str:
    return f"{a}|{b}"


def _hash(*keys) -> bytes:
    return hashlib.sha256("|".join(map(str, keys)).encode()).digest()


def select_pairs(records: Iterable[dict], seed: int = 0, opponents: int | None = None) -> list[tuple[str, str]]:
    """Ordered pairs (shown as A, B) of trajectories with one instruction, chosen without the labels.

    Only trajectories whose assessment has all its Stage-1 summaries take part. Every pair of an
    instruction's trajectories is compared (a round robin), or, with `opponents` K, each
    trajectory meets about K others: the members in an order drawn from (seed, id), each paired
    with the next ceil(K/2) around the circle. The labels play no part (Table 4's per-trajectory
    metrics need the pairs of equal progress too; the pairwise accuracy scores only the pairs of
    different progress). Which of the two is shown as A is decided by a hash of (seed, the two
    ids), so the choice is the same on every resume.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        if not has_summaries(r):
            continue
        label = r["label"]
        instruction = label.get("instruction") or r["result"]["instruction"]
        groups.setdefault((label["workspace"], instruction), []).append(r)
    pairs = []
    for key in sorted(groups):
        ids = sorted(r["id"] for r in groups[key])
        n = len(ids)
        if opponents is None or opponents >= n - 1:
            edges = [(ids[i], ids[j]) for i in range(n) for j in range(i + 1, n)]
        else:
            ring = sorted(ids, key=lambda t: _hash(seed, "ring", t))
            hops = max(1, -(-opponents // 2))
            edges = list(
                dict.fromkeys(tuple(sorted((ring[i], ring[(i + h) % n]))) for i in range(n) for h in range(1, hops + 1))
            )
        for a, b in edges:
            flip = _hash(seed, a, b)[0] & 1
            pairs.append((b, a) if flip else (a, b))
    return pairs


def run_pairs(
    out: Path | str,
    client: Client,
    concurrency: int = 8,
    timeout_s: float = 600.0,
    seed: int = 0,
    opponents: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    poll_s: float = 5.0,
    log: Callable[[str], None] = lambda s: None,
) -> RunSummary:
    """Compare the selected pairs of an evaluative run's trajectories (POST /compare); resumable."""
    store = RunStore(out)
    if not store.exists():
        raise ValueError(f"{out}: no run here; the pairwise mode compares the trajectories of an evaluative run")
    with store.locked():
        return _run_pairs(store, client, concurrency, timeout_s, seed, opponents, retry_failed, progress, poll_s, log)


def _run_pairs(
    store, client, concurrency, timeout_s, seed, opponents, retry_failed, progress, poll_s, log
) -> RunSummary:
    records = store.results()
    pairs = select_pairs(records.values(), seed, opponents)
    done = store.pairs()
    retry = ("failed", "rejected") if retry_failed else ()
    todo = [p for p in pairs if pair_key(*p) not in done or done[pair_key(*p)]["status"] in retry]
    summary = RunSummary(total=len(pairs), already_done=len(pairs) - len(todo))
    name = store.info().get("name")

    def post(pair: tuple[str, str], stop: threading.Event) -> dict:
        a, b = pair
        metadata = {"eval": {"run": name, "a": a, "b": b}}
        return client.compare(records[a]["assessment_id"], records[b]["assessment_id"], metadata, stop=stop)

    def record(
        pair: tuple[str, str],
        cid: str | None,
        body: dict | None,
        status: str,
        submitted_at: str,
        wall_s: float,
        extra: dict,
    ) -> dict:
        a, b = pair
        return {
            "pair": pair_key(a, b),
            "a": a,
            "b": b,
            "a_assessment": records[a]["assessment_id"],
            "b_assessment": records[b]["assessment_id"],
            "comparison_id": cid,
            "status": status,
            "preferred": body.get("preferred") if body else None,
            "label_a": records[a]["label"],
            "label_b": records[b]["label"],
            "wall_s": wall_s,
            **extra,
            "result": body,
        }

    task = _Task(
        what="comparison",
        key=lambda pair: pair_key(*pair),
        post=post,
        get=client.get_compare,
        add_pending=store.add_pair_pending,
        record=record,
        add_record=store.add_pair,
        on_unknown=lambda key, cid: None,  # compared again, silently
    )
    redo = {pair_key(*p) for p in todo if pair_key(*p) in done}
    _run_resumable(
        task,
        todo,
        store.pairs_pending(),
        redo,
        summary,
        concurrency,
        timeout_s,
        poll_s,
        dict(unit="pair", desc=f"{name} pairs", disable=not progress),
    )
    return summary

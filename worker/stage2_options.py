"""Stage 2 with the assessment options beyond the paper: samples, distribution, progress, explain, influence.

`worker/jobs.py` hands Stage 2 here when any of these options is on (`requested`); off, the
paper's single call runs there unchanged. What each option asks, and what it adds to the result:

- `samples: k`: Ψ_C asked for k answers (one request with n = k where the provider takes it).
  Each vote obeys the strict rule (an invalid one is null, never a 0); `score` is the most
  frequent valid vote, ties to the lower; `invalid` only when no vote is valid; `agreement` is
  the share of the k votes equal to `score`.
- `distribution`: the first token's top log-probabilities; the digits 0-3 among them,
  renormalised, and their mean `expected_score`. The sampled answer's strict rule still sets
  `score`. No log-probabilities: `distribution: null` and `distribution_error`, and the
  assessment ends as it would have.
- `progress`: Ψ_C on segments 1..k for every k < K (text only), each prefix stored once in the
  record (alva/records.py: a claim with a lease, then a write-once field); the last entry is the
  full `score`. A stream scores its prefixes as its segments complete (`score_ready_prefixes`,
  called by the Stage-1 job); Stage 2 scores whatever is left and waits for prefixes someone
  else holds, taking over a claim that lapsed (its worker died).
- `explain`: one call asking which segment first went wrong; exactly a number 1..K or `none`.
- `influence`: Ψ_C with each segment's summary left out in turn; `score` minus each.

The calls of one assessment run in parallel threads; each request still takes a slot of the
shared VLM limits (worker/limits.py). Every call goes through the answer cache: the text-only
extras as plain Stage-2 calls (their prompts differ), the k samples as one entry holding all k
answers, under a key that adds k and the log-probability flag to the prompt's, so k samples are
never collapsed into one and a `samples: 3` answer never serves `samples: 5` (one sample without
log-probabilities is the plain call, under its key). As for the plain call, an entry is written
only when every answer in it is valid.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import time
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor

from redis import Redis
from rq import get_current_job

from alva import records
from alva.settings import Settings, get_settings
from alva.shared_metrics import STAGE2_OPTION_CALLS, VLM_CALL_DURATION, SharedMetrics
from alva.store import Keys
from prompts import DEFAULT_SCENE, DEFAULT_VARIANT
from worker.cache import AnswerCache, cached_answer
from worker.prompts import explain_prompt, stage2_prompt
from worker.scoring import VALID_SCORES, parse_score
from worker.vlm import VLM
from worker.vlm.base import Answer

log = logging.getLogger("alva.worker")

DIGITS = tuple(VALID_SCORES)  # "0".."3"
SEGMENT_NUMBER = re.compile(r"[1-9][0-9]*")
MAX_THREADS = 16  # calls of one assessment in flight at once (the shared limiter caps the fleet)
POLL_S = 0.05  # how often Stage 2 looks for a prefix score another job is writing


def requested(options: dict) -> bool:
    """Whether any option of this module is on (records from before the options: none)."""
    return options.get("samples", 1) > 1 or any(
        options.get(name) for name in ("distribution", "progress", "explain", "influence")
    )


# --- the pure rules -------------------------------------------------------------------------------


def majority(votes: list[int | None]) -> int | None:
    """The most frequent valid vote, ties to the lower score; None when no vote is valid."""
    counts = Counter(v for v in votes if v is not None)
    if not counts:
        return None
    top = max(counts.values())
    return min(v for v, c in counts.items() if c == top)


def agreement(votes: list[int | None], score: int | None) -> float | None:
    """The share of all votes (invalid ones included) equal to `score`."""
    if score is None or not votes:
        return None
    return round(sum(v == score for v in votes) / len(votes), 4)


def digit_distribution(top_logprobs: dict[str, float]) -> dict[str, float] | None:
    """The probabilities of the digits 0-3 among the first token's alternatives, renormalised to sum
    to 1 (tokens that strip to the same digit add up); None when no digit is among them. A digit
    missing from the alternatives gets 0."""
    mass = dict.fromkeys(DIGITS, 0.0)
    for token, logprob in top_logprobs.items():
        if token.strip() in mass:
            mass[token.strip()] += math.exp(logprob)
    total = sum(mass.values())
    if total <= 0:
        return None
    return {d: round(p / total, 6) for d, p in mass.items()}


def expected_score(distribution: dict[str, float]) -> float:
    return round(sum(int(d) * p for d, p in distribution.items()), 6)


def parse_segment(response: str, num_segments: int) -> tuple[int | None, bool]:
    """(0-based segment or None, valid) of an explain answer: exactly `1`..`K` or `none`."""
    answer = response.strip()
    if answer == "none":
        return None, True
    if SEGMENT_NUMBER.fullmatch(answer) and int(answer) <= num_segments:
        return int(answer) - 1, True
    return None, False


# --- the calls ------------------------------------------------------------------------------------


class Calls:
    """The cached, counted Stage-2 calls of one assessment."""

    def __init__(self, settings: Settings, redis: Redis, prefix: str, vlm: VLM, use_cache: bool):
        self.settings, self.redis, self.prefix, self.vlm, self.use_cache = settings, redis, prefix, vlm, use_cache
        self.metrics = SharedMetrics(redis, prefix)
        self.cache = AnswerCache(redis, prefix, settings.cache_ttl_s, self.metrics)

    def _key(self, prompt: str, extra: list[bytes]) -> str:
        s = self.settings
        return self.cache.key("stage2", self.vlm, prompt, extra, s.vlm_max_tokens_stage2, s.vlm_temperature)

    def _timed(self, option: str, call):
        began = time.perf_counter()
        try:
            return call()
        finally:
            self.metrics.observe(
                VLM_CALL_DURATION, time.perf_counter() - began, provider=self.vlm.provider, stage="stage2"
            )
            self.metrics.inc(STAGE2_OPTION_CALLS, option=option)

    def text(self, option: str, prompt: str, valid) -> tuple[str, float, bool]:
        """One text-only answer (a plain Stage-2 call, keyed by its prompt); only a valid one is cached."""
        hit = False
        try:
            answer, latency, hit, _ = cached_answer(
                self.redis,
                self.prefix,
                self.vlm,
                "stage2",
                prompt,
                [],
                lambda: [],
                self.settings.vlm_max_tokens_stage2,
                self.use_cache,
                cacheable=valid,
            )
        finally:
            if not hit:  # a VLM call was made (or failed): count it; a cache hit costs none
                self.metrics.inc(STAGE2_OPTION_CALLS, option=option)
        return answer, latency, hit

    def samples(self, option: str, prompt: str, n: int, logprobs: bool) -> tuple[list[Answer], float, bool]:
        """n answers of Ψ_C (with log-probabilities when asked), cached as one entry when every one is valid.

        One answer without log-probabilities is the plain call, under the plain call's key."""
        if n == 1 and not logprobs:
            text, latency, hit = self.text(option, prompt, _valid_score)
            return [Answer(text)], latency, hit
        key = self._key(prompt, [json.dumps({"n": n, "logprobs": logprobs}).encode()])
        cached, _ = self.cache.get("stage2", key, self.use_cache)
        if cached is not None:
            return [Answer(**a) for a in json.loads(cached)], 0.0, True
        began = time.perf_counter()
        max_tokens = self.settings.vlm_max_tokens_stage2
        answers = self._timed(option, lambda: self.vlm.sample(prompt, [], max_tokens, n, logprobs))
        if len(answers) != n:
            raise ValueError(f"the {self.vlm.provider} provider gave {len(answers)} answers for {n} samples")
        if all(parse_score(a.text) is not None for a in answers):
            self.cache.put(key, json.dumps([dataclasses.asdict(a) for a in answers]))
        return answers, round(time.perf_counter() - began, 4), False


def _option_label(n: int, logprobs: bool) -> str:
    parts = (["samples"] if n > 1 else []) + (["distribution"] if logprobs else [])
    return "+".join(parts) or "score"


# --- Stage 2 --------------------------------------------------------------------------------------


def score(
    settings: Settings, redis: Redis, keys: Keys, meta: dict, summaries: list[tuple[int, int, str]], vlm: VLM
) -> tuple[str, dict]:
    """Stage 2 with the options: (final status, the result's fields) for `jobs.finalize`."""
    options = meta["options"]
    aid, instruction, num = meta["id"], meta["instruction"], len(summaries)
    use_timesteps, scene = options["use_timesteps"], options.get("scene", DEFAULT_SCENE)
    variant = options.get("prompt_variant", DEFAULT_VARIANT)
    n, logprobs = options.get("samples", 1), bool(options.get("distribution"))
    calls = Calls(settings, redis, keys.prefix, vlm, options.get("cache", True))

    def psi_c(segments: list[tuple[int, int, str]]) -> str:
        return stage2_prompt(instruction, segments, use_timesteps, scene, variant)

    with ThreadPoolExecutor(max_workers=MAX_THREADS, thread_name_prefix=f"stage2-{aid[:8]}") as pool:
        main = pool.submit(calls.samples, _option_label(n, logprobs), psi_c(summaries), n, logprobs)
        prefixes: list[Future] = []
        if options.get("progress"):
            claim = (_owner(), lease_s(settings))  # read here: the pool's threads are not the job's
            prefixes = [pool.submit(_prefix_score, calls, keys, meta, summaries, k, claim) for k in range(1, num)]
        explained = None
        if options.get("explain"):
            prompt = explain_prompt(instruction, summaries, use_timesteps, scene)
            explained = pool.submit(calls.text, "explain", prompt, lambda a: parse_segment(a, num)[1])
        left_out: list[Future] = []
        if options.get("influence"):
            left_out = [
                pool.submit(calls.text, "influence", psi_c(summaries[:j] + summaries[j + 1 :]), _valid_score)
                for j in range(num)
            ]
        answers, latency, cached = main.result()
        fields: dict = {}
        votes = [parse_score(a.text) for a in answers]
        final = majority(votes)
        fields["stage2"] = {"response": answers[0].text, "latency_s": latency, "cached": cached}
        if n > 1:
            fields["stage2"]["responses"] = [a.text for a in answers]
            fields |= {"votes": votes, "agreement": agreement(votes, final)}
        if logprobs:
            fields |= _distribution(answers)
        if options.get("progress"):
            fields["progress"] = [f.result()["score"] for f in prefixes] + [final]
        if explained is not None:
            response, _, _ = explained.result()
            segment, valid = parse_segment(response, num)
            fields["localisation"] = {"segment": segment, "response": response, "valid": valid}
        if left_out:
            without = [parse_score(f.result()[0]) for f in left_out]
            fields["influence"] = [None if final is None or w is None else final - w for w in without]
    if final is None:
        what = "every one of the Stage-2 votes was" if n > 1 else "Stage 2 answered"
        fields["error"] = f"invalid evaluator output: {what} something other than exactly one of 0, 1, 2, 3"
        return "invalid", fields
    return "done", fields | {"score": final}


def _valid_score(answer: str) -> bool:
    return parse_score(answer) is not None


def _distribution(answers: list[Answer]) -> dict:
    """The distribution of the first answer that has log-probabilities (the first token's
    distribution depends on the prompt alone, so it is the same for every sample)."""
    with_logprobs = [a for a in answers if a.top_logprobs]
    if not with_logprobs:
        why = answers[0].logprobs_error or "the provider returned no log-probabilities"
        return {"distribution": None, "expected_score": None, "distribution_error": why}
    distribution = digit_distribution(with_logprobs[0].top_logprobs or {})
    if distribution is None:
        why = "none of the digits 0-3 is among the first token's top log-probabilities"
        return {"distribution": None, "expected_score": None, "distribution_error": why}
    return {"distribution": distribution, "expected_score": expected_score(distribution), "distribution_error": None}


# --- progress: prefixes scored once ---------------------------------------------------------------


def lease_s(settings: Settings) -> int:
    """How long a claim on a prefix holds: one VLM call with all its attempts, within a job's time."""
    return int(min(settings.job_timeout_s, settings.vlm_timeout_s * settings.vlm_max_attempts + 30))


def _ask_prefix(calls: Calls, keys: Keys, meta: dict, summaries: list[tuple[int, int, str]], k: int) -> dict:
    options = meta["options"]
    prompt = stage2_prompt(
        meta["instruction"],
        summaries[:k],
        options["use_timesteps"],
        options.get("scene", DEFAULT_SCENE),
        options.get("prompt_variant", DEFAULT_VARIANT),
    )
    response, _, _ = calls.text("progress", prompt, _valid_score)
    entry = {"score": parse_score(response), "response": response}
    return records.store_prefix_score(calls.redis, keys, meta["id"], k, entry, calls.settings.data_ttl_s)


def _prefix_score(
    calls: Calls, keys: Keys, meta: dict, summaries: list[tuple[int, int, str]], k: int, claim: tuple[str, int]
) -> dict:
    """Prefix k's stored score; scored here unless another job holds it, then waited for (bounded:
    a claim lapses after `lease`, and is then taken over)."""
    aid, (owner, lease) = meta["id"], claim
    deadline = time.monotonic() + 2 * lease + 5
    while time.monotonic() < deadline:
        stored = records.read_prefix_scores(calls.redis, keys, aid).get(k)
        if stored is not None:
            return stored
        if records.claim_prefix(calls.redis, keys, aid, k, owner, lease):
            return _ask_prefix(calls, keys, meta, summaries, k)
        time.sleep(POLL_S)
    raise TimeoutError(f"assessment {aid}: the score of segments 1..{k} was claimed and never written")


def score_ready_prefixes(settings: Settings, redis: Redis, keys: Keys, aid: str, vlm: VLM) -> int:
    """A stream's prefix scores, as soon as its segments are summarised (called by each Stage-1 job).

    Scores every prefix 1..m of done segments that nobody has claimed, short of the last segment
    once the stream is closed (Stage 2 answers that one). Returns how many it scored."""
    progress = records.read_progress(redis, keys, aid)
    if progress is None:
        return 0
    meta = progress.meta
    done = 0
    while done < len(progress.segments) and progress.segments[done][0] == "done":
        done += 1
    if progress.status != records.OPEN:
        done = min(done, len(meta["segments"]) - 1)
    if done < 1:
        return 0
    lease = lease_s(settings)
    calls = Calls(settings, redis, keys.prefix, vlm, meta["options"].get("cache", True))
    owner = _owner()
    claimed = [k for k in range(1, done + 1) if records.claim_prefix(redis, keys, aid, k, owner, lease)]
    if not claimed:
        return 0
    summaries = records.read_prefix_summaries(redis, keys, meta, max(claimed))

    def ask(k: int) -> bool:
        try:
            _ask_prefix(calls, keys, meta, summaries, k)
            return True
        except Exception as exc:  # an extra: the segment's own job must not fail for it
            log.warning("prefix 1..%d of %s not scored (%s); Stage 2 will score it", k, aid, exc)
            records.release_prefix_claim(redis, keys, aid, k)
            return False

    with ThreadPoolExecutor(max_workers=min(MAX_THREADS, len(claimed))) as pool:
        return sum(pool.map(ask, claimed))


def _owner() -> str:
    """Who holds a claim: the running RQ job (a re-run of it has the same id)."""
    job = get_current_job()
    return job.id if job is not None else "no-job"


def after_segment(redis: Redis, keys: Keys, aid: str, meta: dict, vlm: VLM) -> None:
    """The Stage-1 job's hook: a stream with `progress` scores its newly complete prefixes."""
    if meta.get("stream") and meta["options"].get("progress"):
        score_ready_prefixes(get_settings(), redis, keys, aid, vlm)

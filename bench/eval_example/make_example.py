"""Regenerate the example evaluation report in this folder, against a *simulated* VLM.

    python bench/eval_example/make_example.py            # about six minutes on two cores

What it runs, from a clean checkout (no model, no network):

1. `alva eval collect` three times (36 BabyAI trajectories each: four workspaces x three tasks x
   {success, partial, failure}): `dataset` (clean), `dataset-action-failure`
   (`--action-failure 0.2`) and `dataset-occlusion` (`--occlusion 0.3`). The .npz files are not
   committed, the indexes are: collecting again with the same seed writes the same trajectories;
2. a Redis, `alva serve` and `alva worker -n 2`, the workers on the openai provider pointed at the
   fake OpenAI-compatible server of the tests (alva/testing/fakevlm.py) with the scripted replies below;
3. `alva eval sweep dataset --segment-lengths 5,10,20 --prompt-variants paper,plain,checklist
   --one-stage --repeats 3` (the paper's six configurations, pairwise on the base one, which is
   also assessed three times for test–retest; three prompt paraphrases; the one-stage baseline);
4. `alva eval run dataset --samples 5 --distribution --explain` into the sweep folder;
5. `alva eval run` of F10-both and F10-timesteps (no actions) on each degraded data set;
6. `alva eval run dataset --frame-selection changed` into the sweep folder (what
   `--frame-selections all,changed` adds to a sweep; run last, so it leaves the other runs' draws
   as they were);
7. `alva eval report sweep degraded-action-failure degraded-occlusion --out bench/eval_example`.

Steps 3-6 run with `--no-cache`: every answer is a fresh call, none is read from another run's.

The simulated VLM is NOT a model. It recognises which trajectory a call is about (the instruction
in the prompt, then the image compared with the composites of the candidate trajectories and
segmentations), writes a summary that names it, and answers every other call from the
ground-truth labels with fixed error rates, drawn by a hash of (trajectory, configuration as the
prompt shows it, prompt variant, how many times this question was asked before, vote index):

- Stage 2, each vote: the right score (3 both sub-tasks done, 2 one, 0 none) with probability
  0.75, one off with 0.20, an invalid answer ("Score: 2") with 0.05; a repeated question is a
  fresh draw (so test–retest sees the simulation's own noise, by construction);
- one-stage: the right score with probability 0.55, one off 0.35, invalid 0.10;
- log-probabilities (`distribution`): the right digit gets a per-trajectory confidence drawn
  uniformly in [0.45, 0.95], its neighbours most of the rest; the answer itself is drawn as above;
- explain (scripted from the localisation label, so better than chance by construction): for a
  failed, labelled trajectory the label's segment with probability 0.5, one off 0.25, `none` 0.1,
  another segment 0.1, invalid 0.05; for a success `none` with 0.8, a segment 0.15, invalid 0.05;
- comparisons: the more advanced trajectory with probability 0.80, the other with 0.15, an
  invalid answer ("Neither") with 0.05;
- the degraded data sets are answered by the same rules: the simulation reads labels, not
  pixels, so their rows differ from the clean ones by sampling noise only;
- frame_selection "changed": the composite is matched against the candidates with the frames the
  prompt says are left out left out too; the score is then drawn by the same rules (a fresh draw),
  so the metrics of `all` and `changed` differ by sampling noise only: the simulation reads labels,
  not pixels. The image bytes per trajectory are measured (what the service built and sent);
- latency: Stage 1 0.04 s + 0.008 s per frame shown, Stage 2 0.02 s + 0.004 s per
  segment (+ 0.002 s per extra vote), one-stage 0.06 s + 0.004 s per frame, a comparison
  0.02 s + 0.004 s per segment of both.

So the example shows the harness and the report end to end; its numbers say nothing about any VLM.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import traceback
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent

from alva.segments import split_segments  # noqa: E402
from alva.testing import FakeVLM, image_urls, prompt_text, start_stack  # noqa: E402
from evaluation.dataset import load_dataset, read_trajectory  # noqa: E402
from evaluation.metrics import segment_of_action  # noqa: E402
from worker.composite import build_composite  # noqa: E402

TAG = re.compile(r"\[traj:([^|\]]+)\|([^|\]]*)\|s(\d+)-(\d+)\]")
SEGMENT_LENGTHS = (5, 10, 20)
VARIANTS = ("paper", "plain", "checklist")
DEGRADED = {"action-failure": ["--action-failure", "0.2"], "occlusion": ["--occlusion", "0.3"]}
TITLE = "ALVA reliability report: example (simulated VLM)"
NOTE = (
    "**This example was produced against a simulated VLM, not a model** "
    "(`bench/eval_example/make_example.py`): it recognises the trajectory and answers from the ground-truth "
    "labels with fixed error rates (Stage 2: the right score with probability 0.75, one off 0.20, invalid 0.05, "
    "a fresh draw each time a question is asked again; one-stage: right 0.55, one off 0.35, invalid 0.10; "
    "comparisons: right 0.80, wrong 0.15, invalid 0.05). Its `explain` answers are **scripted from the "
    "localisation labels** (the right segment with probability 0.5, one off 0.25), so the localisation section "
    "is better than chance by construction; its log-probabilities are a per-trajectory confidence on the right "
    "digit; it reads labels, not pixels, so the degraded data sets differ from the clean one by sampling noise "
    "only, the prompt variants differ by their draws only, and so do the frame selections (`all`, `changed`): "
    "their metric change is no model result, only their image bytes are (measured on the composites sent). "
    "It shows the harness and the report end to "
    "end; its numbers say nothing about any VLM (latency apart, which is a fixed sleep per frame and segment)."
)


def draw(*keys) -> float:
    """A uniform number in [0, 1) fixed by the keys."""
    return int.from_bytes(hashlib.sha256("|".join(map(str, keys)).encode()).digest()[:8], "big") / 2**64


def right_score(label: dict) -> int:
    return {2: 3, 1: 2, 0: 0}[label["subtasks_done"]]


def noisy_score(right: int, u: float, direction: float, p_right: float, p_off: float) -> str:
    """The right digit with p_right, one off with p_off, else an invalid answer."""
    if u < p_right:
        return str(right)
    if u < p_right + p_off:
        step = 1 if direction < 0.5 else -1
        return str(right + step if 0 <= right + step <= 3 else right - step)
    return f"Score: {right}"


def variant_of(prompt: str) -> str:
    if "Rate it on this scale" in prompt:
        return "plain"
    if "Question: what level" in prompt:
        return "checklist"
    return "paper"


class SimulatedVLM:
    """Answers the service's calls about the trajectories of the given data sets (module docstring)."""

    def __init__(self, dataset_roots: list[Path], max_side: int = 1536):
        self.labels: dict[str, dict] = {}
        self.frames: dict[str, list[np.ndarray]] = {}
        self.by_instruction: dict[str, list[str]] = {}
        for root in dataset_roots:
            ds = load_dataset(root)
            for e in ds:
                key = f"{ds.name}~{e['id']}"
                self.labels[key] = e
                t = read_trajectory(ds.path(e))
                self.frames[key] = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in t["frames"]]
                self.by_instruction.setdefault(e["instruction"], []).append(key)
        self.max_side = max_side
        self._thumbs: dict = {}
        self._asked: Counter = Counter()
        self._lock = threading.Lock()

    # --- recognising the trajectory ---------------------------------------------------------
    @staticmethod
    def _thumb(image: np.ndarray) -> np.ndarray:
        return cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (64, 64), interpolation=cv2.INTER_AREA).astype(
            np.float32
        )

    def _candidate(self, key: str, start: int, end: int, timesteps: bool, left_out: frozenset[int]) -> np.ndarray:
        cache_key = (key, start, end, timesteps, left_out)
        if cache_key not in self._thumbs:
            kept = [t for t in range(start, end + 1) if t not in left_out]  # frame_selection="changed"
            frames = [self.frames[key][t] for t in kept]
            self._thumbs[cache_key] = self._thumb(build_composite(frames, kept if timesteps else None, self.max_side))
        return self._thumbs[cache_key]

    def _instruction(self, prompt: str) -> str:
        found = [i for i in self.by_instruction if json.dumps(i, ensure_ascii=False) in prompt]
        return max(found, key=len)  # the longest: one instruction may contain another

    def identify(
        self, prompt: str, image_url: str, fits, left_out: frozenset[int] = frozenset()
    ) -> tuple[str, int, int]:
        """(trajectory key, start, end) of the candidate segment closest to the image; `fits(key, F)`
        gives the segment (start, end) a call would show for a segment length F, or None; `left_out`:
        the frames the prompt says its composite leaves out (frame_selection="changed")."""
        raw = base64.b64decode(image_url.split(",", 1)[1])
        seen = self._thumb(cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR))
        timesteps = "each labelled with its timestep" in prompt
        best, best_err = None, float("inf")
        for key in self.by_instruction[self._instruction(prompt)]:
            for f in SEGMENT_LENGTHS:
                span = fits(key, f)
                if span is None:
                    continue
                err = float(np.mean((self._candidate(key, *span, timesteps, left_out) - seen) ** 2))
                if err < best_err:
                    best, best_err = (key, *span), err
        if best is None:
            raise ValueError("no candidate segment fits this call")
        return best

    def _count(self, *keys) -> int:
        """How many times this question was asked before (a fresh draw each time)."""
        with self._lock:
            n = self._asked[keys]
            self._asked[keys] += 1
        return n

    # --- the replies --------------------------------------------------------------------------
    def stage1(self, body: dict) -> str:
        prompt = prompt_text(body)
        k = int(re.search(r"(?:segment|part) (\d+) of the episode", prompt).group(1)) - 1
        # frame_selection="changed": the frame count omits the frames left out, each noted in the action list
        left_out = frozenset(int(t) for t in re.findall(r"frame t=(\d+) is left out", prompt))
        shown = int(re.search(r"(\d+) (?:consecutive )?frames", prompt).group(1))
        n = shown + len(left_out) + prompt.count("its frame is left out")

        def fits(key: str, f: int):
            segs = split_segments(len(self.frames[key]), f)
            if k >= len(segs) or segs[k].frame_end - segs[k].frame_start + 1 != n:
                return None
            return segs[k].frame_start, segs[k].frame_end

        key, start, end = self.identify(prompt, image_urls(body)[0], fits, left_out)
        time.sleep(0.04 + 0.008 * shown)
        sig = f"a{int('actions executed between' in prompt)}-t{int('each labelled with its timestep' in prompt)}"
        tag = f"[traj:{key}|{sig}|s{start}-{end}]"
        return f"{tag} (simulated) Frames {start} to {end}: the view changes as the agent acts."

    def one_stage(self, body: dict) -> str:
        prompt = prompt_text(body)
        images = image_urls(body)

        def fits(key: str, f: int):
            segs = split_segments(len(self.frames[key]), f)
            return (segs[0].frame_start, segs[0].frame_end) if len(segs) == len(images) else None

        key, start, end = self.identify(prompt, images[0], fits)
        time.sleep(0.06 + 0.004 * len(self.frames[key]))
        sig = f"one-stage-a{int('actions executed between' in prompt)}-{variant_of(prompt)}-F{end - start + 1}"
        n = self._count(key, sig)
        return noisy_score(right_score(self.labels[key]), draw(key, sig, n), draw(key, sig, n, "dir"), 0.55, 0.35)

    def stage2(self, body: dict, index: int = 0) -> str:
        prompt = prompt_text(body)
        tags = TAG.findall(prompt)
        if "Agent A (" in prompt:  # a comparison: A's summaries come first
            a = tags[0]
            b = next(t for t in tags if t[0] != a[0])
            na = sum(t[0] == a[0] for t in tags)
            time.sleep(0.02 + 0.004 * len(tags))
            da, db = self.labels[a[0]]["subtasks_done"], self.labels[b[0]]["subtasks_done"]
            right = "A" if da > db else "B"
            u = draw(a[0], b[0], a[1], na, "compare")
            if u < 0.05:
                return "Neither"
            if u < 0.20:
                return "B" if right == "A" else "A"
            return right
        key, sig = tags[0][0], tags[0][1]
        f = int(tags[0][3]) - int(tags[0][2]) + 1
        question = f"{sig}-{variant_of(prompt)}-F{f}-n{len(tags)}"
        n = self._count(key, question) if index == 0 else self._asked[(key, question)] - 1
        time.sleep((0.02 + 0.004 * len(tags)) if index == 0 else 0.002)
        return noisy_score(
            right_score(self.labels[key]),
            draw(key, question, n, index),
            draw(key, question, n, index, "dir"),
            0.75,
            0.2,
        )

    def digit_probs(self, body: dict) -> dict[str, float]:
        tags = TAG.findall(prompt_text(body))
        if not tags:
            return {d: 0.25 for d in "0123"}
        key = tags[0][0]
        right = right_score(self.labels[key])
        confidence = 0.45 + 0.5 * draw(key, "confidence")
        rest = 1 - confidence
        weights = {d: (4.0 if abs(d - right) == 1 else 1.0) for d in range(4) if d != right}
        total = sum(weights.values())
        probs = {str(d): rest * w / total for d, w in weights.items()}
        probs[str(right)] = confidence
        return probs

    def explain(self, body: dict) -> str:
        tags = TAG.findall(prompt_text(body))
        key = tags[0][0]
        label, k = self.labels[key], len(tags)
        f = int(tags[0][3]) - int(tags[0][2]) + 1
        n = self._count(key, "explain", f)
        u, v = draw(key, "explain", f, n), draw(key, "explain", f, n, "which")
        time.sleep(0.02 + 0.004 * k)
        step = label.get("deviation_step")
        if label["success"] or step is None:
            if u < 0.8 and label["success"]:
                return "none"
            if u < 0.95:
                return str(1 + int(v * k))
            return "the second one"
        truth = segment_of_action(int(step), label["num_actions"], f)
        if u < 0.5:
            return str(truth + 1)
        if u < 0.75:
            off = truth + (1 if v < 0.5 else -1)
            return str(min(max(off, 0), k - 1) + 1)
        if u < 0.85:
            return "none"
        if u < 0.95:
            return str(1 + int(v * k))
        return "the second one"

    @staticmethod
    def safe(reply):
        """A reply that never raises (an exception would drop the connection): it prints and answers 'error'."""

        def wrapped(*args):
            try:
                return reply(*args)
            except Exception:  # noqa: BLE001
                traceback.print_exc()
                return "error: the simulation did not recognise this call"

        return wrapped


def sh(*args: str, env: dict) -> None:
    print("$", " ".join(args), flush=True)
    subprocess.run(list(args), check=True, env=env, cwd=ROOT)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="where the data sets, runs and report go")
    parser.add_argument("--resume", action="store_true", help="keep the data sets and runs already there")
    args = parser.parse_args()
    out = args.out.resolve()
    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731 - the commands are printed relative to the repo
    dataset, runs = out / "dataset", out / "sweep"
    degraded = {name: (out / f"dataset-{name}", out / f"degraded-{name}") for name in DEGRADED}
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    env["PYTHONUNBUFFERED"] = "1"
    alva = [sys.executable, "-m", "alva"]
    if not args.resume:
        for folder in [runs] + [r for _, r in degraded.values()]:
            shutil.rmtree(folder, ignore_errors=True)
    collect = ["eval", "collect", "--tasks", "3", "--per-outcome", "1", "--seed", "0", "--force", "--no-progress"]
    for folder, name, extra in [(dataset, "babyai-example", [])] + [
        (d, f"babyai-example-{name}", DEGRADED[name]) for name, (d, _) in degraded.items()
    ]:
        if not (args.resume and (folder / "index.jsonl").exists()):
            sh(*alva, *collect[:2], rel(folder), *collect[2:], "--name", name, *extra, env=env)

    vlm = SimulatedVLM([dataset] + [d for d, _ in degraded.values()])
    fake = FakeVLM(
        stage1_reply=vlm.safe(vlm.stage1),
        stage2_reply=vlm.safe(vlm.stage2),
        sample_reply=vlm.safe(vlm.stage2),  # every Ψ_C call, vote by vote (index)
        one_stage_reply=vlm.safe(vlm.one_stage),
        explain_reply=vlm.safe(vlm.explain),
        digit_probs=vlm.digit_probs,
    ).start()
    service_env = {
        **env,
        "ALVA_KEY_PREFIX": "example",
        "ALVA_VLM_PROVIDER": "openai",
        "ALVA_VLM_BASE_URL": fake.base_url,
        "ALVA_VLM_MODEL": "simulated-vlm",
        "ALVA_VLM_API_KEY": "none",
    }
    stack = None
    quiet = ["-j", "4", "--no-progress", "--no-cache"]  # fresh answers: no run reads another's from the cache
    try:
        stack = start_stack(service_env, workers=2)  # with an embedded Redis of its own
        url = ["--url", stack.url]
        sh(
            *alva, "eval", "sweep", rel(dataset), *url, "--out", rel(runs), "--segment-lengths", "5,10,20",
            "--prompt-variants", ",".join(VARIANTS), "--one-stage", "--repeats", "3", "--no-report", *quiet, env=env,
        )  # fmt: skip
        sh(
            *alva, "eval", "run", rel(dataset), *url, "--out", rel(runs / "F10-both-k5-dist-explain"),
            "--samples", "5", "--distribution", "--explain", *quiet, env=env,
        )  # fmt: skip
        for folder, run_dir in degraded.values():
            sh(*alva, "eval", "run", rel(folder), *url, "--out", rel(run_dir / "F10-both"), *quiet, env=env)
            sh(
                *alva, "eval", "run", rel(folder), *url, "--out", rel(run_dir / "F10-timesteps"), "--no-actions",
                *quiet, env=env,
            )  # fmt: skip
        # last, so the draws of every run above are those of the example before this run was added
        sh(
            *alva, "eval", "run", rel(dataset), *url, "--out", rel(runs / "F10-both-fs-changed"),
            "--frame-selection", "changed", *quiet, env=env,
        )  # fmt: skip
    finally:
        if stack is not None:
            stack.stop()
        fake.stop()
    sh(
        *alva, "eval", "report", rel(runs), *[rel(r) for _, r in degraded.values()], "--out", rel(out),
        "--title", TITLE, "--note", NOTE, env=env,
    )  # fmt: skip


if __name__ == "__main__":
    main()

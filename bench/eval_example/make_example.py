"""Regenerate the example evaluation report in this folder, against a *simulated* VLM.

    python bench/eval_example/make_example.py            # about two minutes on two cores

What it runs, from a clean checkout (no model, no network):

1. `alva eval collect bench/eval_example/dataset --tasks 3 --per-outcome 1` (36 BabyAI trajectories:
   four workspaces x three tasks x {success, partial, failure}; the .npz files are not committed,
   the index is: collecting again with the same seed writes the same trajectories);
2. a Redis, `alva serve` and `alva worker -n 2`, the workers on the openai provider pointed at the
   fake OpenAI-compatible server of the tests (alva/testing/fakevlm.py) with the scripted replies below;
3. `alva eval sweep ... --segment-lengths 5,10,20` (six configurations, pairwise on the base one);
4. `alva eval report bench/eval_example/sweep --out bench/eval_example`.

The simulated VLM is NOT a model. It recognises which trajectory a Stage-1 call is about (the
instruction in the prompt, then the composite image compared with the composites of the
candidate trajectories), writes a summary that names it, and answers Stage 2 and the comparisons
from the ground-truth labels with fixed error rates, drawn by a hash of (trajectory,
configuration), the same for every configuration:

- Stage 2: the right score (3 both sub-tasks done, 2 one, 0 none) with probability 0.75, one off
  with 0.20, an invalid answer ("Score: 2") with 0.05;
- comparisons: the more advanced trajectory with probability 0.80, the other with 0.15, an
  invalid answer ("Neither") with 0.05;
- latency: Stage 1 0.04 s + 0.008 s per frame of the segment, Stage 2 0.02 s + 0.004 s per
  segment, a comparison 0.02 s + 0.004 s per segment of both.

So the example shows the harness and the report end to end; its numbers say nothing about any VLM
(differences between configurations are sampling noise of the simulation, apart from latency).
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import os
import re
import shutil
import subprocess
import sys
import time
import traceback
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent

from alva.testing import FakeVLM, image_urls, prompt_text, start_stack  # noqa: E402
from evaluation.dataset import load_dataset, read_trajectory  # noqa: E402
from worker.composite import build_composite  # noqa: E402

TAG = re.compile(r"\[traj:([\w-]+)\|([^\]]*)\]")


def draw(*keys) -> float:
    """A uniform number in [0, 1) fixed by the keys."""
    return int.from_bytes(hashlib.sha256("|".join(map(str, keys)).encode()).digest()[:8], "big") / 2**64


class SimulatedVLM:
    def __init__(self, dataset_root: Path, max_side: int = 1536):
        self.ds = load_dataset(dataset_root)
        self.labels = self.ds.by_id()
        self.frames = {}
        for e in self.ds:
            t = read_trajectory(self.ds.path(e))
            self.frames[e["id"]] = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in t["frames"]]
        self.max_side = max_side
        self._thumbs: dict = {}

    @staticmethod
    def _thumb(image: np.ndarray) -> np.ndarray:
        return cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (64, 64), interpolation=cv2.INTER_AREA).astype(
            np.float32
        )

    def _candidate(self, tid: str, start: int, end: int, timesteps: bool) -> np.ndarray:
        key = (tid, start, end, timesteps)
        if key not in self._thumbs:
            frames = self.frames[tid][start : end + 1]
            steps = list(range(start, end + 1)) if timesteps else None
            self._thumbs[key] = self._thumb(build_composite(frames, steps, self.max_side))
        return self._thumbs[key]

    def identify(self, instruction: str, start: int, end: int, timesteps: bool, image_url: str) -> str:
        raw = base64.b64decode(image_url.split(",", 1)[1])
        seen = self._thumb(cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR))
        candidates = [e["id"] for e in self.ds if e["instruction"] == instruction and len(self.frames[e["id"]]) > end]
        return min(
            candidates, key=lambda tid: float(np.mean((self._candidate(tid, start, end, timesteps) - seen) ** 2))
        )

    # --- the replies ----------------------------------------------------------------------
    def stage1(self, body: dict) -> str:
        prompt = prompt_text(body)
        instruction = re.search(r'told:\s*"(.*)"', prompt).group(1)
        start, end = map(int, re.search(r"timesteps (\d+) to (\d+)", prompt).groups())
        timesteps = "each labelled with its timestep" in prompt
        actions = "actions executed between" in prompt
        tid = self.identify(instruction, start, end, timesteps, image_urls(body)[0])
        time.sleep(0.04 + 0.008 * (end - start + 1))
        sig = f"a{int(actions)}-t{int(timesteps)}"
        return f"[traj:{tid}|{sig}] (simulated) Frames {start} to {end}: the view changes as the agent acts."

    def _score(self, tid: str, sig: str) -> str:
        label = self.labels[tid]
        right = {2: 3, 1: 2, 0: 0}[label["subtasks_done"]]
        u = draw(tid, sig, "stage2")
        if u < 0.05:
            return f"Score: {right}"
        if u < 0.25:
            step = 1 if draw(tid, sig, "direction") < 0.5 else -1
            wrong = right + step if 0 <= right + step <= 3 else right - step
            return str(wrong)
        return str(right)

    def stage2(self, body: dict) -> str:
        prompt = prompt_text(body)
        tags = TAG.findall(prompt)
        if "Agent A (" in prompt:  # a comparison: A's summaries come first
            a_tag = tags[0]
            b_tag = next(t for t in tags if t[0] != a_tag[0])
            na, nb = prompt.count(f"[traj:{a_tag[0]}|"), prompt.count(f"[traj:{b_tag[0]}|")
            time.sleep(0.02 + 0.004 * (na + nb))
            da, db = self.labels[a_tag[0]]["subtasks_done"], self.labels[b_tag[0]]["subtasks_done"]
            right = "A" if da > db else "B"
            u = draw(a_tag[0], b_tag[0], a_tag[1], "compare")
            if u < 0.05:
                return "Neither"
            if u < 0.20:
                return "B" if right == "A" else "A"
            return right
        tid, sig = tags[0]
        # The configuration, as far as the prompt shows it: the first segment's range, the count, the flags.
        first = re.search(r"Segment 1 \(timesteps (\d+-\d+)\)", prompt).group(1)
        time.sleep(0.02 + 0.004 * len(tags))
        return self._score(tid, f"{sig}-{first}-n{len(tags)}")

    @staticmethod
    def safe(reply):
        """A reply that never raises (an exception would drop the connection): it prints and answers 'error'."""

        def wrapped(body: dict) -> str:
            try:
                return reply(body)
            except Exception:  # noqa: BLE001
                traceback.print_exc()
                return "error: the simulation did not recognise this call"

        return wrapped


def sh(*args: str, env: dict) -> None:
    print("$", " ".join(args), flush=True)
    subprocess.run(list(args), check=True, env=env, cwd=ROOT)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="where the data set, runs and report go")
    parser.add_argument("--resume", action="store_true", help="keep the data set and runs already there")
    args = parser.parse_args()
    out = args.out.resolve()
    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731 - the commands are printed relative to the repo
    dataset, runs = out / "dataset", out / "sweep"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALVA_")}
    env["PYTHONUNBUFFERED"] = "1"
    alva = [sys.executable, "-m", "alva"]
    if not args.resume:
        shutil.rmtree(runs, ignore_errors=True)
    if not (args.resume and (dataset / "index.jsonl").exists()):
        sh(
            *alva,
            "eval",
            "collect",
            rel(dataset),
            "--tasks",
            "3",
            "--per-outcome",
            "1",
            "--seed",
            "0",
            "--name",
            "babyai-example",
            "--force",
            "--no-progress",
            env=env,
        )

    vlm = SimulatedVLM(dataset)
    fake = FakeVLM(stage1_reply=vlm.safe(vlm.stage1), stage2_reply=vlm.safe(vlm.stage2)).start()
    service_env = {
        **env,
        "ALVA_KEY_PREFIX": "example",
        "ALVA_VLM_PROVIDER": "openai",
        "ALVA_VLM_BASE_URL": fake.base_url,
        "ALVA_VLM_MODEL": "simulated-vlm",
        "ALVA_VLM_API_KEY": "none",
    }
    stack = None
    try:
        stack = start_stack(service_env, workers=2)  # with an embedded Redis of its own
        url = stack.url
        sh(
            *alva,
            "eval",
            "sweep",
            rel(dataset),
            "--url",
            url,
            "--out",
            rel(runs),
            "--segment-lengths",
            "5,10,20",
            "-j",
            "4",
            "--no-report",
            "--no-progress",
            env=env,
        )
    finally:
        if stack is not None:
            stack.stop()
        fake.stop()
    sh(
        *alva,
        "eval",
        "report",
        rel(runs),
        "--out",
        rel(out),
        "--title",
        "ALVA reliability report: example (simulated VLM)",
        "--note",
        "**This example was produced against a simulated VLM, not a model** "
        "(`bench/eval_example/make_example.py`): it answers from the ground-truth labels with fixed error rates "
        "(Stage 2: the right score with probability 0.75, one off 0.20, invalid 0.05; comparisons: right 0.80, "
        "wrong 0.15, invalid 0.05), the same for every configuration, and sleeps a fixed time per frame and per "
        "segment. It shows the harness and the report end to end; its numbers say nothing about any VLM, and "
        "differences between configurations are sampling noise of the simulation (latency apart).",
        env=env,
    )


if __name__ == "__main__":
    main()

"""`alva assess` with the Stage-2 option flags, against the real stack and the fake VLM."""

import json
import subprocess
import sys

import pytest
from support import ROOT

from alva.testing.fakevlm import summaries_in

EXAMPLE = ROOT / "examples" / "pickup_ball.npz"


def alva(*args, env=None, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "alva", *args], capture_output=True, text=True, env=env, timeout=timeout
    )


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=2)


def test_assess_flags_reach_the_service_and_the_output(stack, fake_vlm):
    fake_vlm.sample_reply = lambda body, i: "2" if i == 0 else "3"
    fake_vlm.explain_reply = "1"
    flags = ["--samples", "3", "--distribution", "--progress", "--explain", "--influence"]
    run = alva("assess", str(EXAMPLE), "--url", stack.url, "--segment-length", "5", *flags, env=stack.env)
    assert run.returncode == 0, run.stderr
    assert "Score: 3" in run.stdout and "Votes: [2, 3, 3]  (agreement 0.6667)" in run.stdout
    assert "First went wrong: segment 0" in run.stdout and "Progress by prefix: [" in run.stdout
    assert "Influence by segment: [" in run.stdout and "expected score" in run.stdout
    num_segments = run.stdout.count("\nSegment ")
    explain = [c for c in fake_vlm.stage_calls(2) if "first go wrong" in c.prompt]
    assert len(explain) == 1 and len(summaries_in(explain[0].body)) == num_segments

    run = alva("assess", str(EXAMPLE), "--url", stack.url, "--samples", "2", "--json", env=stack.env)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["options"]["samples"] == 2 and len(result["votes"]) == 2 and result["progress"] is None


def test_assess_refuses_samples_out_of_range(stack, fake_vlm):
    run = alva("assess", str(EXAMPLE), "--url", stack.url, "--samples", "17", env=stack.env)
    assert run.returncode == 1 and "options.samples" in run.stderr

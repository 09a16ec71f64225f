"""A misbehaving VLM never leaves an assessment queued or running, and never makes up a score.

Each case scripts the fake VLM (alva/testing/fakevlm.py: a real HTTP server speaking Chat Completions)
with one kind of misbehaviour, submits a two-segment trajectory through the real API and
workers, and checks the final status, the reason, the number of calls and the time it took
against the bound the configuration gives:

- a transient fault (429, 5xx, reset, timeout) is retried up to ALVA_VLM_MAX_ATTEMPTS times,
  each wait at most ALVA_VLM_BACKOFF_MAX_S (a Retry-After included): one call takes at most
  attempts x timeout + (attempts - 1) x backoff_max;
- anything else (malformed answer, 4xx) fails the call at once;
- a server that keeps a call alive forever below the read timeout (a byte at a time) is
  ended by the job timeout, ALVA_JOB_TIMEOUT_S.
"""

from __future__ import annotations

import json
import time

import pytest
from relsupport import start_stack, submit, trajectory, wait_final

TIMEOUT_S, ATTEMPTS, BACKOFF_MAX_S, JOB_TIMEOUT_S = 0.5, 3, 0.5, 4
CALL_BOUND_S = ATTEMPTS * TIMEOUT_S + (ATTEMPTS - 1) * BACKOFF_MAX_S  # 2.5 s
SLACK_S = 6  # queue hops, process scheduling on a loaded 2-core machine
ENV = {
    "ALVA_VLM_TIMEOUT_S": str(TIMEOUT_S),
    "ALVA_VLM_MAX_ATTEMPTS": str(ATTEMPTS),
    "ALVA_VLM_BACKOFF_S": "0.05",
    "ALVA_VLM_BACKOFF_MAX_S": str(BACKOFF_MAX_S),
    "ALVA_JOB_TIMEOUT_S": str(JOB_TIMEOUT_S),
}


@pytest.fixture(scope="module")
def stack(redis_url, fake_vlm_server):
    s = start_stack(redis_url, fake_vlm_server, workers=2, env=ENV)
    yield s
    s.supervisor.stop()


def answer(content) -> bytes:
    return json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]}).encode()


# name: (faults as fail_next kwargs lists, expected status, words in the error, faults served)
CASES = {
    "429 storm with Retry-After (0.3 s)": ([dict(n=3, status=429, retry_after="0.3", stage=1)], "done", [], 3),
    "429 storm without Retry-After": ([dict(n=3, status=429, stage=1)], "done", [], 3),
    "429 that never ends": ([dict(n=100, status=429, stage=1)], "failed", ["Stage 1 failed", "HTTP 429"], 2 * ATTEMPTS),
    "Retry-After of an hour (capped)": ([dict(n=1, status=429, retry_after="3600", stage=1)], "done", [], 1),
    "Retry-After as an HTTP date": (
        [dict(n=1, status=429, retry_after="Wed, 21 Oct 2099 07:28:00 GMT", stage=2)],
        "done",
        [],
        1,
    ),
    "Retry-After unreadable": ([dict(n=1, status=429, retry_after="soon", stage=1)], "done", [], 1),
    "500, 502, 503, 504": (
        [dict(n=1, status=s, stage=1) for s in (500, 502)] + [dict(n=1, status=s, stage=2) for s in (503, 504)],
        "done",
        [],
        4,
    ),
    "5xx with an HTML body": ([dict(n=2, status=502, body=b"<html>Bad gateway</html>", stage=1)], "done", [], 2),
    "Stage 2 keeps answering 503": (
        [dict(n=100, status=503, stage=2)],
        "failed",
        ["Stage 2 failed", "HTTP 503"],
        ATTEMPTS,
    ),
    "connection reset": ([dict(n=2, reset=True, stage=1), dict(n=1, reset=True, stage=2)], "done", [], 3),
    "connection reset every time": (
        [dict(n=100, reset=True, stage=1)],
        "failed",
        ["Stage 1 failed", "unreachable"],
        2 * ATTEMPTS,
    ),
    "hang past the timeout": (
        [dict(n=2, hang_s=TIMEOUT_S + 1, status=200, stage=1), dict(n=1, hang_s=TIMEOUT_S + 1, status=200, stage=2)],
        "done",
        [],
        3,
    ),
    "hang every time": (
        [dict(n=100, hang_s=TIMEOUT_S + 1, status=200, stage=2)],
        "failed",
        ["Stage 2 failed", "timed out"],
        ATTEMPTS,
    ),
    "answer dripped a byte at a time": (
        [dict(n=1, drip_s=0.2, stage=1)],
        "failed",
        ["Stage 1 failed", "JobTimeoutException"],
        1,
    ),
    "malformed JSON": (
        [dict(n=1, status=200, body=b'{"choices": [{"message": {"content": "3"', stage=1)],
        "failed",
        ["malformed", "not JSON"],
        1,
    ),
    "not JSON at all, 200": (
        [dict(n=1, status=200, body=b"OK", stage=2)],
        "failed",
        ["Stage 2 failed", "malformed"],
        1,
    ),
    "empty choices": (
        [dict(n=1, status=200, body=b'{"choices": []}', stage=2)],
        "failed",
        ["Stage 2 failed", "malformed"],
        1,
    ),
    "no choices key": (
        [dict(n=1, status=200, body=b'{"score": 3}', stage=2)],
        "failed",
        ["Stage 2 failed", "malformed"],
        1,
    ),
    "answer in choices[0].text (completions shape)": (
        [dict(n=1, status=200, body=b'{"choices": [{"text": "3"}]}', stage=2)],
        "failed",
        ["malformed"],
        1,
    ),
    "answer in reasoning_content, content null": (
        [
            dict(
                n=1,
                status=200,
                body=b'{"choices": [{"message": {"content": null, "reasoning_content": "3"}}]}',
                stage=2,
            )
        ],
        "failed",
        ["malformed"],
        1,
    ),
    "answer as a number, not text": (
        [dict(n=1, status=200, body=answer(3), stage=2)],
        "failed",
        ["malformed", "no text"],
        1,
    ),
    "answer in a tool call": (
        [
            dict(
                n=1,
                status=200,
                body=b'{"choices": [{"message": {"content": null, "tool_calls": [{"function": {"arguments": "3"}}]}}]}',
                stage=2,
            )
        ],
        "failed",
        ["malformed"],
        1,
    ),
    "answer in content parts (valid)": (
        [dict(n=1, status=200, body=answer([{"type": "text", "text": "2"}]), stage=2)],
        "done",
        [],
        1,
    ),
    "Stage-1 answer in the wrong place": (
        [dict(n=1, status=200, body=b'{"choices": [{"delta": {"content": "a summary"}}]}', stage=1)],
        "failed",
        ["Stage 1 failed", "malformed"],
        1,
    ),
    "4xx from the VLM (401)": ([dict(n=1, status=401, stage=1)], "failed", ["Stage 1 failed", "HTTP 401"], 1),
}


@pytest.mark.parametrize("name", list(CASES))
def test_vlm_misbehaviour_ends_final_within_its_bound(stack, fake_vlm, name):
    faults, expected, words, served = CASES[name]
    for fault in faults:
        fake_vlm.fail_next(**fault)
    bound = (JOB_TIMEOUT_S if "dripped" in name else 2 * CALL_BOUND_S) + SLACK_S
    began = time.monotonic()
    with stack.client() as client:
        aid = submit(client, trajectory(12, instruction=name))  # two segments, in parallel on two workers
        result = wait_final(client, aid, timeout_s=bound)
    took = time.monotonic() - began
    assert result["status"] == expected, result
    assert took < bound, f"{took:.1f} s, over the bound of {bound} s"
    assert fake_vlm.injected() == served
    for word in words:
        assert word in (result["error"] or ""), result["error"]
    if expected == "done":
        assert result["score"] == (2 if "content parts" in name else 3)
    else:
        assert result["score"] is None  # a failure is never a reward
    assert all(s["status"] in ("done", "failed") for s in result["segments"])
    if "Stage 1 failed" in words:
        assert not fake_vlm.stage_calls(2)  # no Stage-2 call for a failed segment


def test_retry_after_is_honoured_and_capped(stack, fake_vlm):
    fake_vlm.fail_next(1, status=429, retry_after="0.4", stage=2)
    fake_vlm.fail_next(1, status=429, retry_after="3600", stage=2)
    with stack.client() as client:
        result = wait_final(client, submit(client, trajectory(3)), timeout_s=20)
    assert result["status"] == "done"
    s2 = sorted(fake_vlm.stage_calls(2), key=lambda c: c.started)
    assert len(s2) == 3
    assert s2[1].started - s2[0].ended >= 0.38  # Retry-After: 0.4 waited
    assert s2[2].started - s2[1].ended <= BACKOFF_MAX_S + 0.5  # an hour asked, the cap waited


LONG = 1_000_000


@pytest.mark.parametrize(
    "reply, expected",
    [
        ("3" * LONG, "invalid"),  # a million 3s is not one integer
        ("3\n" + "because the ball was picked up. " * 30_000, "invalid"),
        ("\n" * LONG + "3" + " " * LONG, "done"),  # the whole stripped answer is "3"
    ],
)
def test_very_long_stage2_answers(stack, fake_vlm, reply, expected):
    fake_vlm.stage2_reply = reply
    with stack.client() as client:
        result = wait_final(client, submit(client, trajectory(3)), timeout_s=30)
    assert result["status"] == expected, {k: result[k] for k in ("status", "error")}
    if expected == "invalid":
        assert result["score"] is None and result["stage2"]["response"] == reply  # kept raw, never a 0
    else:
        assert result["score"] == 3


def test_very_long_stage1_summaries(stack, fake_vlm):
    fake_vlm.stage1_reply = lambda body: "the agent moved. " * 60_000  # about 1 MB per segment
    with stack.client() as client:
        result = wait_final(client, submit(client, trajectory(12)), timeout_s=30)
    assert result["status"] == "done" and result["score"] == 3
    assert [len(s["summary"]) for s in result["segments"]] == [17 * 60_000] * 2
    (stage2,) = fake_vlm.stage_calls(2)
    assert len(stage2.prompt) > 2 * 17 * 60_000  # both summaries reached Stage 2 whole

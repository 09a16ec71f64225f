"""Schemathesis fuzzes every operation of the API's own OpenAPI document (/openapi.json):
whatever it sends, the API answers without a 5xx and within a few seconds.

Bounded for CI: FUZZ_EXAMPLES examples per operation (ALVA_FUZZ_EXAMPLES raises it for a
longer run), derandomized so a failure reproduces. The API runs with an API key (the fuzzer
sends it; another test checks 401s) and one worker, against the fake VLM.
"""

from __future__ import annotations

import os
import time

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from relsupport import start_stack
from schemathesis import GenerationMode

FUZZ_EXAMPLES = int(os.environ.get("ALVA_FUZZ_EXAMPLES", "40"))
RESPONSE_BOUND_S = 10
KEY = "fuzz-key-0123456789"


@pytest.fixture(scope="module")
def fuzz_stack(redis_url, fake_vlm_server):
    env = {"ALVA_API_KEY": KEY, "ALVA_MAX_WAIT_S": "2", "ALVA_MAX_UPLOAD_BYTES": str(8 * 1024 * 1024)}
    s = start_stack(redis_url, fake_vlm_server, workers=1, env=env)
    yield s
    s.supervisor.stop()


def test_no_input_makes_a_5xx_or_a_hang(fuzz_stack):
    # The operations are read from the running API, so the loop is inside the test (schemathesis's
    # own pytest plugin does not work with this pytest); every failure is collected, then reported.
    schema = schemathesis.openapi.from_url(
        f"{fuzz_stack.url}/openapi.json", wait_for_schema=10, headers={"Authorization": f"Bearer {KEY}"}
    )  # behind the key too
    failures, calls, operations = [], [], set()

    def fuzzer(operation, mode):
        """A hypothesis test of `operation` in `mode` (a factory: each gets its own pair)."""

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(
            max_examples=FUZZ_EXAMPLES,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
            phases=[Phase.explicit, Phase.generate],
        )
        def fuzz(case):
            began = time.monotonic()
            try:
                response = case.call(
                    base_url=fuzz_stack.url,
                    headers={"Authorization": f"Bearer {KEY}"},
                    timeout=RESPONSE_BOUND_S + 5,
                )
            except Exception as exc:  # a reset or a timeout: the API hung up or hung
                failures.append(f"{operation.label} ({mode.value}): {type(exc).__name__}: {exc}")
                return
            took = time.monotonic() - began
            calls.append(response.status_code)
            if response.status_code >= 500 or took > RESPONSE_BOUND_S:
                failures.append(
                    f"{operation.label} ({mode.value}): {response.status_code} in {took:.1f} s "
                    f"for {case.as_curl_command()[:500]}"
                )

        return fuzz

    for result in schema.get_all_operations():
        operation = result.ok()
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            try:
                fuzzer(operation, mode)()
            except Unsatisfiable:  # no invalid input exists (e.g. GET /healthz has no parameters)
                assert mode is GenerationMode.NEGATIVE
            operations.add(operation.label)
    assert not failures, "\n".join(failures[:20])
    assert len(operations) >= 11 and len(calls) >= len(operations) * FUZZ_EXAMPLES
    print(f"{len(calls)} fuzzed requests: " + ", ".join(f"{c}: {calls.count(c)}" for c in sorted(set(calls))))

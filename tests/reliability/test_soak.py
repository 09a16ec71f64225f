"""The bounded soak of CI: bench/soak.py with 150 trajectories from 12 concurrent clients, a
fake VLM failing 10% of its calls (503, 500, 429 with and without Retry-After, resets), and a
worker, Redis and the API SIGKILLed and restarted during it. Every assessment is counted.
The full soak (1,000 trajectories, 32 clients) is `python bench/soak.py`; see docs/reliability.md.
"""

from __future__ import annotations

import importlib.util
import json

import pytest
from support import ROOT

# bench/ is scripts, not a package: load bench/soak.py by its path.
_spec = importlib.util.spec_from_file_location("bench_soak", ROOT / "bench" / "soak.py")
soak = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(soak)
run_soak = soak.run_soak


@pytest.mark.timeout(280)
def test_bounded_soak_loses_nothing(tmp_path):
    result = run_soak(trajectories=150, clients=12, workers=3, fail_share=0.1, timeout_s=240)
    (tmp_path / "soak.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    assert [f["fault"] for f in result["faults"]] == ["worker", "redis", "api"]  # all three landed mid-soak
    assert result["vlm_faults_injected"] >= 20
    assert result["given_up"] == 0 and result["accepted"] == 150
    assert result["lost"] == 0 and result["stuck"] == 0 and result["not_final_for_client"] == 0
    records = result["records_in_redis"]
    assert records == result["accepted"] + result["accepted_with_202_lost"]
    assert sum(result["final_statuses_in_redis"].values()) == records  # the final statuses add up
    assert sum(result["final_counter_stats_final"].values()) == records  # each counted exactly once
    assert sum(result["final_seen_by_clients"].values()) == result["accepted"]
    assert set(result["final_statuses_in_redis"]) <= {"done", "failed"}  # the fake never answers invalid

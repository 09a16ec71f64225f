"""Operations: shared metrics moving, limits shared by all workers, JSON logs with the assessment id."""

import json
import re
import time

from support import action_names, make_frames, npz_bytes, wait_until


def metric(text: str, series: str) -> float:
    found = re.search(rf"^{re.escape(series)} (\S+)$", text, flags=re.M)
    return float(found.group(1)) if found else 0.0


def submit(client, num_frames, segment_length=10):
    r = client.post(
        "/assess",
        files={"trajectory": ("t.npz", npz_bytes(make_frames(num_frames), action_names(num_frames - 1)))},
        data={"options": json.dumps({"segment_length": segment_length})},
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def overlap_peak(calls) -> int:
    """Most calls in flight at one moment."""
    events = sorted([(c.started, 1) for c in calls] + [(c.ended, -1) for c in calls])
    peak = current = 0
    for _, step in events:
        current += step
        peak = max(peak, current)
    return peak


SERIES = [
    'alva_stage_duration_seconds_count{stage="stage1"}',
    'alva_stage_duration_seconds_count{stage="stage2"}',
    'alva_vlm_call_duration_seconds_count{provider="openai",stage="stage1"}',
    'alva_vlm_call_duration_seconds_count{provider="openai",stage="stage2"}',
    'alva_vlm_errors_total{kind="http_5xx",provider="openai"}',
    'alva_vlm_retries_total{kind="http_5xx",provider="openai"}',
    'alva_assessments_final_total{status="done"}',
    "alva_assessments_accepted_total",
    'alva_http_requests_total{method="POST",route="/assess",status="202"}',
]


def test_every_named_series_moves_after_an_assessment(alva_stack, fake_vlm):
    stack = alva_stack(workers=1)
    with stack.client() as client:
        before = client.get("/metrics").text
        fake_vlm.fail_next(1, status=500, stage=1)
        aid = submit(client, 12)
        assert client.get(f"/assess/{aid}", params={"wait": 30}).json()["status"] == "done"
        after = client.get("/metrics").text
    for series in SERIES:
        assert metric(after, series) > metric(before, series), series
    assert metric(after, 'alva_stage_duration_seconds_count{stage="stage1"}') == 2
    assert metric(after, 'alva_stage_duration_seconds_bucket{le="+Inf",stage="stage1"}') == 2
    assert metric(after, "alva_workers") == 1
    assert 'alva_queue_depth{stage="stage1"} 0.0' in after


def test_concurrency_cap_is_shared_by_all_workers(alva_stack, fake_vlm):
    stack = alva_stack(workers=4, env={"ALVA_VLM_MAX_CONCURRENCY": "2"})
    fake_vlm.stage1_latency_s = 0.3
    with stack.client() as client:
        aid = submit(client, 17, segment_length=3)  # 8 segments for 4 workers
        result = client.get(f"/assess/{aid}", params={"wait": 60}).json()
        text = client.get("/metrics").text
    assert result["status"] == "done", result
    calls = fake_vlm.stage_calls(1)
    assert len(calls) == 8
    assert overlap_peak(calls) == 2  # never more, and the cap was reached
    assert metric(text, 'alva_vlm_limit_wait_seconds_count{limit="concurrency"}') > 0


def test_requests_per_minute_are_shared_by_all_workers(alva_stack, fake_vlm):
    stack = alva_stack(workers=4, env={"ALVA_VLM_MAX_RPM": "6"})
    with stack.client() as client:
        aid = submit(client, 21, segment_length=3)  # 10 segments: only 6 may go out this minute
        wait_until(lambda: len(fake_vlm.calls) >= 6, 30, what="six calls")
        time.sleep(2)  # the four other workers are waiting for the window, not calling
        segments = client.get(f"/assess/{aid}").json()["segments"]
    assert len(fake_vlm.calls) == 6, f"{len(fake_vlm.calls)} requests in the first minute, limit 6"
    assert [s["status"] for s in segments].count("done") == 6
    assert [s["status"] for s in segments].count("running") == 4


def test_json_logs_carry_the_assessment_id(alva_stack, fake_vlm, tmp_path):
    log_path = tmp_path / "worker.log"
    with open(log_path, "w") as log:
        stack = alva_stack(workers=1, worker_log=log)
        with stack.client() as client:
            aid = submit(client, 12)
            assert client.get(f"/assess/{aid}", params={"wait": 30}).json()["status"] == "done"
    wait_until(lambda: "assessment " + aid + " done" in log_path.read_text(), 10, what="the final log line")
    lines = [json.loads(line) for line in log_path.read_text().splitlines() if line.startswith("{")]
    about = [line for line in lines if aid in line["message"] or line.get("assessment_id") == aid]
    assert len(about) >= 5  # two segments, the score, and RQ's own lines about the jobs
    assert all(line["assessment_id"] == aid for line in about)
    assert {"segment 0 (frames 0-9) summarised", "segment 1 (frames 9-11) summarised"} <= {
        line["message"].split(" in ")[0] for line in about
    }
    assert all(set(line) >= {"time", "level", "logger", "message", "component"} for line in lines)

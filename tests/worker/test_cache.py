"""The VLM answer cache: hit, miss, bypass, shared segments, and a key sensitive to every input."""

import json
import time

import pytest
from support import action_names, make_frames, npz_bytes

from worker.cache import AnswerCache


def post(client, frames, actions, instruction="pick up the ball", **options):
    data = {"options": json.dumps(options)} if options else {}
    r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(frames, actions, instruction))}, data=data)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def final(client, aid):
    return client.get(f"/assess/{aid}", params={"wait": 30}).json()


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=2)


def test_identical_trajectory_makes_no_vlm_call(stack, fake_vlm):
    frames, actions = make_frames(20), action_names(19)
    with stack.client() as client:
        first = final(client, post(client, frames, actions))
        calls = len(fake_vlm.calls)
        assert calls == 4 and first["status"] == "done"  # 3 segments, then the score
        began = time.monotonic()
        second = final(client, post(client, frames, actions))
        elapsed = time.monotonic() - began
        text = client.get("/metrics").text
    assert len(fake_vlm.calls) == calls  # no call at all
    assert second["status"] == "done" and second["score"] == first["score"]
    assert [s["summary"] for s in second["segments"]] == [s["summary"] for s in first["segments"]]
    assert all(s["cached"] for s in second["segments"]) and second["stage2"]["cached"]
    assert not any(s["cached"] for s in first["segments"]) and not first["stage2"]["cached"]
    assert elapsed < 5  # the 50 ms target is measured in bench/perf.py, not here
    assert 'alva_cache_lookups_total{result="hit",stage="stage1"} 3.0' in text
    assert 'alva_cache_lookups_total{result="miss",stage="stage1"} 3.0' in text


def test_bypass_asks_the_vlm_again(stack, fake_vlm):
    frames, actions = make_frames(5), action_names(4)
    with stack.client() as client:
        final(client, post(client, frames, actions))
        fresh = final(client, post(client, frames, actions, cache=False))
    assert len(fake_vlm.stage_calls(1)) == 2 and len(fake_vlm.stage_calls(2)) == 2
    assert fresh["segments"][0]["cached"] is False and fresh["options"]["cache"] is False


def test_trajectories_that_share_a_segment_share_its_call(stack, fake_vlm):
    frames, actions = make_frames(19), action_names(18)
    other = frames.copy()
    other[15] = 255 - other[15]  # only the second segment (frames 9-18) differs
    with stack.client() as client:
        final(client, post(client, frames, actions))
        second = final(client, post(client, other, actions))
    assert [s["cached"] for s in second["segments"]] == [True, False]
    assert len(fake_vlm.stage_calls(1)) == 3


@pytest.mark.parametrize(
    "change", ["frames", "actions", "instruction", "use_actions", "use_timesteps", "segment_length"]
)
def test_any_input_change_misses(stack, fake_vlm, change):
    frames, actions, instruction, options = make_frames(5), action_names(4), "pick up the ball", {}
    with stack.client() as client:
        final(client, post(client, frames, actions, instruction))
        if change == "frames":
            frames = frames.copy()
            frames[2, 30:34, 40:44] = 255 - frames[2, 30:34, 40:44]  # (any pixel: none is under a label)
        elif change == "actions":
            actions = actions[:-1] + ["Done"]
        elif change == "instruction":
            instruction = "pick up the box"
        elif change == "segment_length":
            options = {"segment_length": 3}
        else:
            options = {change: False}
        again = final(client, post(client, frames, actions, instruction, **options))
    assert not any(s["cached"] for s in again["segments"])


class _VLM:
    def __init__(self, provider="openai", model="m"):
        self.provider, self.model = provider, model


def test_cache_key_covers_provider_model_sampling_prompt_and_content():
    cache = AnswerCache(redis=None, prefix="p", ttl_s=60, metrics=None)
    base = dict(stage="stage1", vlm=_VLM(), prompt="describe", content=[b"img"], max_tokens=512, temperature=0.0)
    key = cache.key(**base)
    variants = [
        dict(stage="stage2"),
        dict(vlm=_VLM(provider="hf")),
        dict(vlm=_VLM(model="m2")),
        dict(prompt="describe!"),
        dict(content=[b"img2"]),
        dict(content=[b"im", b"g"]),
        dict(max_tokens=256),
        dict(temperature=0.5),
    ]
    keys = {cache.key(**(base | v)) for v in variants}
    assert key not in keys and len(keys) == len(variants)
    assert cache.key(**base) == key  # and it is stable


def test_prompt_version_is_part_of_every_prompt_key(monkeypatch):
    # The templates are the prompt: editing one changes every prompt built from it, so every key.
    from worker import prompts

    before = prompts.stage1_prompt("x", ["MoveAhead"], 0, 1, 0)
    changed = dict(prompts.templates())
    changed["stage1_summary.txt"] = "Version 2. " + changed["stage1_summary.txt"]
    monkeypatch.setattr(prompts, "templates", lambda: changed)
    assert prompts.stage1_prompt("x", ["MoveAhead"], 0, 1, 0) != before

"""The options beyond the paper that change what one VLM call sees, through the real stack (uvicorn
API, RQ worker processes, Redis, the fake VLM over HTTP):

- `mode: "one-stage"`: one call with every composite, the action log and the instruction;
- `prompt_variant`: paraphrase sets of the templates, each with its own prompt_version;
- `frame_selection: "changed"`: frames with no change from the one before are left out;
- the request layout: the text every segment of an episode shares comes first, the image last.
"""

from __future__ import annotations

import base64
import json
import re

import cv2
import numpy as np
import pytest
from support import action_names, make_frames, npz_bytes, png_bytes

from alva.testing.fakevlm import ONE_STAGE

INSTRUCTION = "pick up the ball, then open the door"


def post(client, frames, actions, **options):
    data = {"options": json.dumps(options)} if options else {}
    r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(frames, actions, INSTRUCTION))}, data=data)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def final(client, aid):
    r = client.get(f"/assess/{aid}", params={"wait": 60})
    assert r.status_code == 200
    return r.json()


def decoded(data_url_or_bytes) -> np.ndarray:
    raw = data_url_or_bytes
    if isinstance(raw, str):
        raw = base64.b64decode(raw.split(",", 1)[1])
    return cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)


def repeated_frames() -> tuple[np.ndarray, list[str]]:
    """12 frames where 3, 4 and 8 repeat the frame before them (blocked moves), and 6 actions."""
    base = make_frames(12)
    for t in (3, 4, 8):
        base[t] = base[t - 1]
    return base, action_names(11)


@pytest.fixture
def stack(alva_stack):
    return alva_stack(workers=2)


# --- one-stage -----------------------------------------------------------------------------------


def test_one_stage_makes_exactly_one_call_with_every_composite(stack, fake_vlm):
    fake_vlm.one_stage_reply = "2"
    frames, actions = make_frames(51), action_names(50)
    with stack.client() as client:
        result = final(client, post(client, frames, actions, mode="one-stage"))
        images = [client.get(f"/assess/{result['id']}/segments/{k}/image") for k in range(6)]
        metrics = client.get("/metrics").text
    assert result["status"] == "done" and result["score"] == 2 and result["error"] is None
    assert result["options"]["mode"] == "one-stage" and result["stage2"]["response"] == "2"
    assert [(s["frame_start"], s["frame_end"], s["status"], s["summary"]) for s in result["segments"]] == [
        (a, b, "done", None) for a, b in [(0, 9), (9, 18), (18, 27), (27, 36), (36, 45), (45, 50)]
    ]
    assert len(fake_vlm.calls) == 1  # no Stage-1 summary, no Stage-2 call
    calls = dict(
        re.findall(r'^alva_vlm_call_duration_seconds_count\{provider="openai",stage="(\w+)"\} (\S+)$', metrics, re.M)
    )
    assert {stage: float(n) for stage, n in calls.items()} == {"one_stage": 1.0}  # what /metrics counts it as
    (call,) = fake_vlm.stage_calls(ONE_STAGE)
    sent = [base64.b64decode(url.split(",", 1)[1]) for url in call.images]
    assert [r.status_code for r in images] == [200] * 6 and [r.content for r in images] == sent  # in order
    assert [(s["image_bytes"], s["frames_shown"]) for s in result["segments"]] == [
        (len(img), s["frame_end"] - s["frame_start"] + 1) for img, s in zip(sent, result["segments"], strict=True)
    ]  # the record measures each composite sent
    assert INSTRUCTION in call.prompt and "6 consecutive segments" in call.prompt
    lines = re.findall(r"^- t=(\d+) -> t=(\d+): (\w+)$", call.prompt, flags=re.M)
    assert lines == [(str(t), str(t + 1), actions[t]) for t in range(50)]  # the whole action log, in order
    headers = re.findall(r"^Segment (\d) \(timesteps (\d+)-(\d+)\), image (\d):$", call.prompt, flags=re.M)
    ranges = [(s["frame_start"], s["frame_end"]) for s in result["segments"]]
    assert headers == [(str(k + 1), str(a), str(b), str(k + 1)) for k, (a, b) in enumerate(ranges)]
    assert call.prompt.rstrip().endswith("Answer with exactly one digit, 0, 1, 2 or 3, and nothing else.")


def test_one_stage_invalid_answer_is_never_a_score(stack, fake_vlm):
    fake_vlm.one_stage_reply = "Score: 2"
    with stack.client() as client:
        result = final(client, post(client, make_frames(5), action_names(4), mode="one-stage"))
    assert result["status"] == "invalid" and result["score"] is None
    assert result["stage2"]["response"] == "Score: 2" and "invalid evaluator output" in result["error"]
    assert "one-stage" in result["error"]


def test_one_stage_from_json_and_a_stream(stack, fake_vlm):
    frames, actions = make_frames(12), action_names(11)
    b64 = [base64.b64encode(png_bytes(f)).decode() for f in frames]
    with stack.client() as client:
        r = client.post(
            "/assess",
            json={
                "instruction": INSTRUCTION,
                "actions": actions,
                "frames": b64,
                "options": {"mode": "one-stage", "cache": False},
            },
        )
        assert r.status_code == 202, r.text
        by_json = final(client, r.json()["id"])
        r = client.post(
            "/assess/stream", json={"instruction": INSTRUCTION, "options": {"mode": "one-stage", "cache": False}}
        )
        sid = r.json()["id"]
        client.post(f"/assess/{sid}/steps", files=[("frames", ("0.png", png_bytes(frames[0]), "image/png"))])
        files = [("frames", (f"{i}.png", png_bytes(frames[i]), "image/png")) for i in range(1, 12)]
        appended = client.post(f"/assess/{sid}/steps", files=files, data={"actions": json.dumps(actions)})
        assert appended.status_code == 200, appended.text
        assert client.post(f"/assess/{sid}/close").status_code == 202
        by_stream = final(client, sid)
        compare = client.post("/compare", json={"a": by_json["id"], "b": by_stream["id"]})
    for result in (by_json, by_stream):
        assert result["status"] == "done" and result["score"] == 3 and len(result["segments"]) == 2
    calls = fake_vlm.stage_calls(ONE_STAGE)
    assert len(fake_vlm.calls) == 2 and len(calls) == 2  # one call each; the stream's is the upload's
    assert calls[0].prompt == calls[1].prompt and calls[0].images == calls[1].images and len(calls[0].images) == 2
    assert compare.status_code == 422 and "options.mode one-stage" in compare.json()["detail"]


# --- prompt variants --------------------------------------------------------------------------------


def test_prompt_variants_change_the_prompts_and_the_version(stack, fake_vlm):
    frames, actions = make_frames(4), action_names(3)
    results, prompts = {}, {}
    with stack.client() as client:
        for variant in ("paper", "plain", "checklist"):
            fake_vlm.reset()
            results[variant] = final(client, post(client, frames, actions, prompt_variant=variant))
            (s1,), (s2,) = fake_vlm.stage_calls(1), fake_vlm.stage_calls(2)  # no cache hit across variants
            prompts[variant] = (s1.prompt, s2.prompt)
        default = final(client, post(client, frames, actions))
        bad = client.post(
            "/assess",
            files={"trajectory": ("t.npz", npz_bytes(frames, actions, INSTRUCTION))},
            data={"options": json.dumps({"prompt_variant": "poetic"})},
        )
    assert all(r["status"] == "done" for r in results.values())
    assert [r["prompt_variant"] for r in results.values()] == ["paper", "plain", "checklist"]
    assert len({r["prompt_version"] for r in results.values()}) == 3
    assert default["prompt_variant"] == "paper" and default["prompt_version"] == results["paper"]["prompt_version"]
    assert len({p[0] for p in prompts.values()}) == 3 and len({p[1] for p in prompts.values()}) == 3
    for stage1, stage2 in prompts.values():  # every variant says what the protocol needs said
        assert INSTRUCTION in stage1 and "- t=0 -> t=1: MoveAhead" in stage1 and "timesteps 0 to 3" in stage1
        assert "SUMMARY[0-3]" in stage2 and "0, 1, 2 or 3" in stage2 and "never" in stage2
    assert bad.status_code == 422
    detail = bad.json()["detail"]
    assert detail.startswith("options.prompt_variant:") and all(n in detail for n in ("paper", "plain", "checklist"))


# --- frame selection ---------------------------------------------------------------------------------


def test_changed_leaves_out_repeated_frames_and_notes_each_merge(stack, fake_vlm):
    frames, actions = repeated_frames()
    with stack.client() as client:
        every = final(client, post(client, frames, actions, segment_length=12))
        every_call = fake_vlm.stage_calls(1)[-1]
        changed = final(client, post(client, frames, actions, segment_length=12, frame_selection="changed"))
        changed_call = fake_vlm.stage_calls(1)[-1]
        bare = final(
            client, post(client, frames, actions, segment_length=12, frame_selection="changed", use_timesteps=False)
        )
        bare_call = fake_vlm.stage_calls(1)[-1]
        stored = client.get(f"/assess/{changed['id']}/segments/0/image").content
    assert every["status"] == changed["status"] == bare["status"] == "done"
    assert changed["options"]["frame_selection"] == "changed" and every["options"]["frame_selection"] == "all"
    # `all`: 12 tiles on a 3x4 grid, no note; `changed`: 9 tiles on a 3x3 grid, labels still true
    assert "12 consecutive frames (timesteps 0 to 11)" in every_call.prompt and "left out" not in every_call.prompt
    assert "9 consecutive frames (timesteps 0 to 11)" in changed_call.prompt
    a, c = decoded(every_call.images[0]), decoded(changed_call.images[0])
    assert c.shape[1] < a.shape[1] and c.size < a.size
    assert (decoded(stored) == c).all()
    # the record says what was sent: the composite's bytes (as stored, as sent) and its frame count
    (seg_all,), (seg_changed,) = every["segments"], changed["segments"]
    assert (seg_all["frames_shown"], seg_changed["frames_shown"]) == (12, 9)

    def sent_bytes(data_url: str) -> int:
        return len(base64.b64decode(data_url.split(",", 1)[1]))

    assert seg_changed["image_bytes"] == len(stored) == sent_bytes(changed_call.images[0])
    assert seg_all["image_bytes"] == sent_bytes(every_call.images[0]) > seg_changed["image_bytes"]
    # every action is still listed, and each merged frame is named where it was left out
    lines = re.findall(r"^- t=(\d+) -> t=(\d+): (\w+)(.*)$", changed_call.prompt, flags=re.M)
    assert [(int(s), int(e), n) for s, e, n, _ in lines] == [(t, t + 1, actions[t]) for t in range(11)]
    notes = {int(e): note for _, e, _, note in lines if note}
    assert notes == {t: f" (no visible change: frame t={t} is left out)" for t in (3, 4, 8)}
    # without timesteps, the note names no frame index: none reaches the VLM in any form
    assert "t=" not in bare_call.prompt and "timestep" not in bare_call.prompt
    assert bare_call.prompt.count("(no visible change: its frame is left out)") == 3
    assert "9 consecutive frames of" in bare_call.prompt


def test_changed_on_distinct_frames_sends_what_all_sends(stack, fake_vlm):
    frames, actions = make_frames(6), action_names(5)
    with stack.client() as client:
        final(client, post(client, frames, actions, cache=False))
        final(client, post(client, frames, actions, cache=False, frame_selection="changed"))
    every, changed = fake_vlm.stage_calls(1)
    assert every.prompt == changed.prompt and every.images == changed.images


# --- the request layout ---------------------------------------------------------------------------------


def test_shared_text_first_and_identical_across_segments_image_last(stack, fake_vlm):
    frames, actions = make_frames(28), action_names(27)
    with stack.client() as client:
        final(client, post(client, frames, actions))
        final(client, post(client, frames, actions, mode="one-stage"))
    stage1 = fake_vlm.stage_calls(1)
    assert len(stage1) == 3
    contents = [c.body["messages"][-1]["content"] for c in stage1]
    for content in contents:
        assert [p["type"] for p in content] == ["text", "text", "image_url"]
    shared = {json.dumps(content[0]) for content in contents}
    assert len(shared) == 1  # byte-identical in every segment's request of the episode
    prefix = contents[0][0]["text"]
    assert INSTRUCTION in prefix and "simulated household" in prefix and "timesteps" not in prefix
    assert len({content[1]["text"] for content in contents}) == 3  # the segment's own part differs
    (one,) = fake_vlm.stage_calls(ONE_STAGE)
    parts = one.body["messages"][-1]["content"]
    assert [p["type"] for p in parts] == ["text", "text", "image_url", "image_url", "image_url"]
    assert parts[0]["text"] == prefix  # the paper's one-stage prompt opens as Ψ_S does


# --- the pieces, without the stack ------------------------------------------------------------------


def test_changed_frames_compares_with_the_last_kept_frame_within_the_tolerance():
    from worker.composite import changed_frames

    grey = [np.full((8, 8, 3), v, np.uint8) for v in (10, 10, 11, 12, 13, 40, 40)]
    assert changed_frames(grey) == [0, 2, 3, 4, 5]  # tolerance 0: only identical frames go
    assert changed_frames(grey, tolerance=1.0) == [0, 3, 5]  # 11 is within 1 of 10; 12 is not (no drift)
    assert changed_frames(grey, tolerance=100) == [0]  # the first frame always stays


def test_every_variant_has_its_folder_and_a_prefix_of_episode_fields_only():
    import string
    from importlib import resources

    from prompts import DEFAULT_VARIANT, PROMPT_VARIANTS
    from worker import prompts

    folders = {p.name for p in (resources.files("prompts") / "variants").iterdir() if p.is_dir()}
    assert folders == set(PROMPT_VARIANTS) - {DEFAULT_VARIANT}
    texts = set()
    for variant in PROMPT_VARIANTS:
        t = prompts.variant_templates(variant)
        for name in ("stage1_summary.txt", "one_stage.txt"):
            shared, rest = prompts.split_shared(t[name])
            fields = {f for _, f, _, _ in string.Formatter().parse(shared) if f}
            assert fields and fields <= {"instruction", "scene_setting", "scene_view"}, (variant, name, fields)
            assert rest and "{instruction}" not in rest
        texts.add(prompts.stage2_prompt("go", [(0, 3, "moved")], variant=variant))
        texts.add(prompts.stage1_prompt("go", ["MoveAhead"], 0, 1, 0, variant=variant))
        texts.add("".join(prompts.one_stage_parts("go", [(0, 1, frozenset())], ["MoveAhead"], variant=variant)))
    assert len(texts) == 3 * len(PROMPT_VARIANTS)
    with pytest.raises(ValueError, match="paper, plain, checklist"):
        prompts.variant_templates("poetic")


def test_the_parts_join_to_the_prompt_and_openai_sends_them_before_the_images():
    from worker import prompts
    from worker.vlm.openai import message_content

    parts = prompts.stage1_parts("go", ["MoveAhead"], 0, 1, 0)
    assert "".join(parts) == prompts.stage1_prompt("go", ["MoveAhead"], 0, 1, 0)
    content = message_content(parts, [png_bytes(make_frames(1)[0])])
    assert [p["type"] for p in content] == ["text", "text", "image_url"]
    assert [p["text"] for p in content[:2]] == list(parts)
    assert message_content("score it", []) == [{"type": "text", "text": "score it"}]


def test_no_frame_index_reaches_a_one_stage_prompt_without_timesteps():
    from worker import prompts

    segments = [(0, 9, frozenset({3, 4})), (9, 18, frozenset({12}))]
    actions = action_names(18)
    for variant in ("paper", "plain", "checklist"):
        text = "".join(prompts.one_stage_parts("go", segments, actions, use_timesteps=False, variant=variant))
        assert "t=" not in text and "timestep" not in text and "18" not in text  # 1. 2. … number actions only
        assert text.count("(no visible change: its frame is left out)") == 3
        assert "Segment 1, image 1:" in text and "Segment 2, image 2:" in text
        with_steps = "".join(prompts.one_stage_parts("go", segments, actions, variant=variant))
        assert "- t=3 -> t=4: RotateRight (no visible change: frame t=4 is left out)" in with_steps

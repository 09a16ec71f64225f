"""The `hf` provider end to end: RQ workers load the tiny random Idefics3 once and assess with it."""

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from support import action_names, make_frames, npz_bytes  # noqa: E402
from tiny_idefics3 import build_tiny_idefics3  # noqa: E402


def test_assessment_through_a_local_model(alva_stack, tmp_path):
    model = build_tiny_idefics3(tmp_path / "tiny-idefics3")
    stack = alva_stack(
        workers=1,
        env={
            "ALVA_VLM_PROVIDER": "hf",
            "ALVA_VLM_MODEL": str(model),
            "ALVA_VLM_MAX_TOKENS_STAGE1": "12",
            "ALVA_VLM_MAX_TOKENS_STAGE2": "3",
            "HF_HUB_OFFLINE": "1",
            "OMP_NUM_THREADS": "1",
        },
        ready_timeout_s=120,
    )
    with stack.client() as client:
        r = client.post("/assess", files={"trajectory": ("t.npz", npz_bytes(make_frames(12), action_names(11)))})
        assert r.status_code == 202, r.text
        result = client.get(f"/assess/{r.json()['id']}", params={"wait": 100}, timeout=120).json()
        assert client.get("/readyz").json()["vlm"] == [f"hf:{model}"]
    # A random model answers gibberish: Stage 2 is then `invalid`, and the raw answer is kept.
    assert result["status"] in ("done", "invalid"), result
    assert result["provider"] == "hf" and result["model"] == str(model)
    assert [s["status"] for s in result["segments"]] == ["done", "done"]
    assert all(isinstance(s["summary"], str) for s in result["segments"])
    assert isinstance(result["stage2"]["response"], str)

"""The `hf` provider on a tiny random Idefics3 (SmolVLM's architecture) built offline in the test."""

from __future__ import annotations

import io

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from PIL import Image  # noqa: E402
from tiny_idefics3 import build_tiny_idefics3  # noqa: E402

from alva.settings import Settings  # noqa: E402
from worker.vlm import VLMError, make_vlm  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return build_tiny_idefics3(tmp_path_factory.mktemp("tiny-idefics3"))


@pytest.fixture(scope="module")
def vlm(model_dir):
    return make_vlm(Settings(vlm_provider="hf", vlm_model=str(model_dir)))


@pytest.fixture
def generated(vlm, monkeypatch):
    """Records how many new tokens every generate() call produced, and the inputs it got."""
    calls = []
    original = vlm._model.generate

    def spy(**inputs):
        out = original(**inputs)
        calls.append({"new_tokens": out.shape[1] - inputs["input_ids"].shape[1], "inputs": inputs})
        return out

    monkeypatch.setattr(vlm._model, "generate", spy)
    return calls


def jpeg(h=224, w=300, seed=0) -> bytes:
    pixels = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "JPEG")
    return buf.getvalue()


def test_records_provider_and_model(vlm, model_dir):
    assert vlm.provider == "hf"
    assert vlm.model == str(model_dir)


def test_image_prompt_returns_text_bounded_by_max_tokens(vlm, generated):
    answer = vlm.complete("Describe what changes between the frames.", [jpeg()], max_tokens=8)
    assert isinstance(answer, str)
    (call,) = generated
    assert 1 <= call["new_tokens"] <= 8
    assert call["inputs"]["pixel_values"].shape[1] == 5  # 2x2 crops of 64 px + the global view

    vlm.complete("Describe what changes between the frames.", [jpeg()], max_tokens=1)
    assert generated[1]["new_tokens"] == 1


def test_several_images_and_png(vlm, generated):
    png = io.BytesIO()
    Image.new("RGB", (64, 48), "red").save(png, "PNG")
    answer = vlm.complete("Compare the images.", [jpeg(seed=1), png.getvalue()], max_tokens=4)
    assert isinstance(answer, str)
    image_token = vlm._processor.tokenizer.convert_tokens_to_ids("<image>")
    ids = generated[0]["inputs"]["input_ids"][0]
    assert (ids == image_token).sum().item() == 2 * 5 * 4  # each image: 5 crops of 4 tokens


def test_text_only_prompt(vlm, generated):
    """Stage 2 sends no image."""
    answer = vlm.complete("Summaries: the agent picked up the ball. Score 0-3?", [], max_tokens=4)
    assert isinstance(answer, str)
    (call,) = generated
    assert 1 <= call["new_tokens"] <= 4
    assert call["inputs"].get("pixel_values") is None


def test_decoding_is_the_models_own_unless_a_temperature_is_set(vlm, generated, monkeypatch):
    assert vlm.temperature is None  # ALVA_VLM_TEMPERATURE unset: the model's generation config decides
    vlm.complete("Score?", [], max_tokens=2)
    assert not {"do_sample", "temperature"} & set(generated[0]["inputs"])
    for temperature, overrides in ((0.0, {"do_sample": False}), (0.7, {"do_sample": True, "temperature": 0.7})):
        monkeypatch.setattr(vlm, "temperature", temperature)
        vlm.complete("Score?", [], max_tokens=2)
        sent = generated[-1]["inputs"]
        assert {k: sent[k] for k in ("do_sample", "temperature") if k in sent} == overrides


def test_sampling_when_temperature_is_set(model_dir):
    vlm = make_vlm(Settings(vlm_provider="hf", vlm_model=str(model_dir), vlm_temperature=0.7))
    assert isinstance(vlm.complete("Score?", [jpeg()], max_tokens=3), str)


def test_undecodable_image_is_a_vlm_error(vlm):
    with pytest.raises(VLMError, match="could not be decoded"):
        vlm.complete("Describe.", [b"not an image"], max_tokens=2)


def test_missing_model_is_a_clear_vlm_error(tmp_path):
    with pytest.raises(VLMError, match="no such folder"):
        make_vlm(Settings(vlm_provider="hf", vlm_model=str(tmp_path / "absent")))
    with pytest.raises(VLMError, match="does not hold a transformers"):
        make_vlm(Settings(vlm_provider="hf", vlm_model=str(tmp_path)))

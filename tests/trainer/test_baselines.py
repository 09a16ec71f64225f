"""The baselines (clip, r3m, roboclip) on tiny random models built offline.

The models are written by `trainer.baselines.write_tiny_models` and loaded back through the
real loading code (`from_pretrained` on the folder, `torch.load` of an R3M-layout model.pt).
Each reward is checked against the paper's definition computed here independently, and the
whole loop runs a few hundred steps with each baseline.
"""

from __future__ import annotations

import json
import re
import threading
import time

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from trainer.baselines import BASELINES, BaselineEvaluator, write_tiny_models
from trainer.baselines.resnet50 import ResNet50
from trainer.baselines.scorers import load_scorer
from trainer.buffer import Episode
from trainer.cli import app

MISSION = "pick up the red ball, then put the red ball next to the blue key"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny_models(tmp_path_factory.mktemp("baselines"))


def frames_of(seed: int, n: int = 12) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(n)]


def episode(uid: int = 0, seed: int = 0, mission: str = MISSION, n: int = 12) -> Episode:
    T = n - 1
    return Episode(
        uid=uid,
        mission=mission,
        feats=np.zeros((n, 7, 7, 3), np.uint8),
        direction=np.zeros(n, np.int8),
        actions=np.zeros(T, np.int64),
        action_names=["MoveAhead"] * T,
        frames=frames_of(seed, n),
        success=False,
    )


def rewards_of(ev, episodes, timeout=60.0) -> dict[int, float]:
    for ep in episodes:
        ev.submit(ep)
    out, deadline = [], time.monotonic() + timeout
    while len(out) < len(episodes) and time.monotonic() < deadline:
        out += ev.poll()
        time.sleep(0.01)
    assert len(out) == len(episodes), f"{len(out)} of {len(episodes)} results in {timeout}s"
    assert all(r.status == "done" for r in out), [(r.status, r.detail) for r in out]
    return {r.episode.uid: r.reward for r in out}


# -- the paper's similarities, computed here from the saved models -------------------------------
def reference_clip(path, mission, frames):
    from transformers import AutoProcessor, CLIPModel

    proc, model = AutoProcessor.from_pretrained(path), CLIPModel.from_pretrained(path).eval()
    inputs = proc(text=[mission], images=[frames[-1]], return_tensors="pt", padding=True)
    with torch.no_grad():
        out = model(**inputs)  # logits_per_image = logit_scale * cos(I_T, l)
    return float(out.logits_per_image[0, 0] / model.logit_scale.exp().detach())


def reference_roboclip(path, mission, frames):
    from transformers import AutoProcessor, XCLIPModel

    proc, model = AutoProcessor.from_pretrained(path), XCLIPModel.from_pretrained(path).eval()
    n = model.config.vision_config.num_frames
    video = [frames[i] for i in np.linspace(0, len(frames) - 1, n).round().astype(int)]
    inputs = proc(text=[mission], videos=[video], return_tensors="pt", padding=True)
    with torch.no_grad():
        out = model(**inputs)
    return float(out.logits_per_video[0, 0] / model.logit_scale.exp().detach())


def to_transformers_resnet(state: dict) -> dict:
    """torchvision ResNet names -> transformers' ResNetModel names (an independent implementation)."""
    out = {}
    for k, v in state.items():
        k = re.sub(r"^conv1\.", "embedder.embedder.convolution.", k)
        k = re.sub(r"^bn1\.", "embedder.embedder.normalization.", k)
        k = re.sub(r"^layer(\d)\.(\d+)\.", lambda m: f"encoder.stages.{int(m[1]) - 1}.layers.{m[2]}.", k)
        k = re.sub(r"\.conv(\d)\.", lambda m: f".layer.{int(m[1]) - 1}.convolution.", k)
        k = re.sub(r"\.bn(\d)\.", lambda m: f".layer.{int(m[1]) - 1}.normalization.", k)
        k = k.replace(".downsample.0.", ".shortcut.convolution.").replace(".downsample.1.", ".shortcut.normalization.")
        out[k] = v
    return out


def transformers_resnet(width: int, convnet_state: dict):
    from transformers import ResNetConfig, ResNetModel

    model = ResNetModel(
        ResNetConfig(
            embedding_size=width,
            hidden_sizes=[4 * width * 2**i for i in range(4)],
            depths=[3, 4, 6, 3],
            layer_type="bottleneck",
        )
    ).eval()
    model.load_state_dict(to_transformers_resnet(convnet_state), strict=True)
    return model


def reference_r3m(path, mission, frames):
    from transformers import AutoModel, AutoTokenizer

    state = {k.removeprefix("module."): v for k, v in torch.load(path / "model.pt", weights_only=True)["r3m"].items()}
    conv = {k.removeprefix("convnet."): v for k, v in state.items() if k.startswith("convnet.")}
    resnet = transformers_resnet(conv["conv1.weight"].shape[0], conv)
    x = torch.from_numpy(np.stack([frames[0], frames[-1]])).permute(0, 3, 1, 2).float() / 255
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    x = (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)
    tok = AutoTokenizer.from_pretrained(path / "language")
    lang = AutoModel.from_pretrained(path / "language").eval()
    with torch.no_grad():
        e = resnet(x).pooler_output.flatten(1)
        le = lang(**tok([mission], return_tensors="pt")).last_hidden_state.mean(1)[0]
        h = torch.cat([e[0], e[1], le])
        for i in (0, 2, 4, 6, 8):  # R3M's LanguageReward.pred, by hand
            h = state[f"lang_rew.pred.{i}.weight"] @ h + state[f"lang_rew.pred.{i}.bias"]
            h = torch.relu(h) if i < 8 else h
    return float(h[0])


REFERENCES = {"clip": reference_clip, "r3m": reference_r3m, "roboclip": reference_roboclip}


def test_resnet50_matches_an_independent_implementation():
    torch.manual_seed(1)
    ours = ResNet50(width=8)
    for m in ours.modules():  # non-trivial batch-norm statistics, so the test can tell layers apart
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
    ours.eval()
    theirs = transformers_resnet(8, ours.state_dict())
    x = torch.randn(2, 3, 96, 96)
    with torch.no_grad():
        a, b = ours(x), theirs(x).pooler_output.flatten(1)
    assert a.shape == (2, 256)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", BASELINES)
def test_reward_is_the_papers_similarity_finite_and_deterministic(tiny, name):
    ev = BaselineEvaluator(load_scorer(name, str(tiny[name])), max_in_flight=8)
    try:
        eps = [
            episode(0, seed=0),
            episode(1, seed=0),
            episode(2, seed=5),
            episode(3, seed=0, mission="go to the grey key"),
        ]
        expected = REFERENCES[name](tiny[name], MISSION, frames_of(0))
        got = rewards_of(ev, eps)
        assert all(np.isfinite(r) for r in got.values())
        assert got[0] == pytest.approx(expected, rel=1e-4, abs=1e-6)  # the paper's definition, computed independently
        assert got[1] == pytest.approx(got[0], rel=1e-5, abs=1e-7)  # the same episode in the same batch
        assert got[2] != pytest.approx(got[0], abs=1e-6)  # other frames, another reward
        assert got[3] != pytest.approx(got[0], abs=1e-6)  # another instruction, another reward
        again = rewards_of(ev, [episode(4, seed=0)])  # the same episode later, alone in its batch
        assert again[4] == pytest.approx(got[0], rel=1e-5, abs=1e-7)
        assert eps[0].frames is None  # only the frames the model reads were kept
    finally:
        ev.close()
    fresh = BaselineEvaluator(load_scorer(name, str(tiny[name])))  # a second load of the same weights
    try:
        assert rewards_of(fresh, [episode(9, seed=0)])[9] == pytest.approx(got[0], rel=1e-5, abs=1e-7)
        assert fresh.stats()["tiny_random"] is True
    finally:
        fresh.close()


class Gated:
    """A scorer held until `gate` is set: shows what is pending and that it survives a checkpoint."""

    def __init__(self, inner):
        self.inner, self.gate = inner, threading.Event()
        self.name, self.tiny_random = inner.name, inner.tiny_random

    def frame_indices(self, n):
        return self.inner.frame_indices(n)

    def score(self, missions, clips):
        self.gate.wait(30)
        return self.inner.score(missions, clips)


def test_bounded_never_blocking_and_state_round_trip(tiny):
    scorer = load_scorer("roboclip", str(tiny["roboclip"]))
    held = BaselineEvaluator(Gated(scorer), max_in_flight=3)
    t0 = time.monotonic()
    for i in range(3):
        assert held.can_submit()
        held.submit(episode(i, seed=i))
    assert time.monotonic() - t0 < 1.0  # submit returns at once while the model is held
    assert not held.can_submit() and held.pending() == 3 and held.poll() == []
    state = held.state()
    held.scorer.gate.set()
    held.close()
    assert len(state["queue"]) == 3 and state["queue"][0][1].shape == (8, 224, 224, 3)

    resumed = BaselineEvaluator(scorer)
    resumed.load_state(state)
    try:
        deadline, out = time.monotonic() + 30, []
        while len(out) < 3 and time.monotonic() < deadline:
            out += resumed.poll()
            time.sleep(0.01)
    finally:
        resumed.close()
    direct = BaselineEvaluator(scorer)
    try:
        want = rewards_of(direct, [episode(i, seed=i) for i in range(3)])
    finally:
        direct.close()
    assert sorted(r.episode.uid for r in out) == [0, 1, 2]
    assert {r.episode.uid: r.reward for r in out} == pytest.approx(want, rel=1e-5, abs=1e-7)


def test_model_errors_are_clear(tiny, tmp_path):
    with pytest.raises(ValueError, match="--evaluator-model .*no-such-model.*clip evaluator"):
        load_scorer("clip", str(tmp_path / "no-such-model"))
    with pytest.raises(ValueError, match="r3m evaluator needs --evaluator-model PATH"):
        load_scorer("r3m", None)
    state = torch.load(tiny["r3m"] / "model.pt", weights_only=True)
    headless = {k: v for k, v in state["r3m"].items() if "lang_rew" not in k}  # what r3m.load_r3m keeps in memory
    bad = tmp_path / "headless"
    bad.mkdir()
    torch.save({"r3m": headless}, bad / "model.pt")
    (bad / "language").symlink_to(tiny["r3m"] / "language")
    with pytest.raises(ValueError, match="no language reward head under module.lang_rew"):
        load_scorer("r3m", str(bad))
    res = CliRunner().invoke(
        app,
        [
            "--evaluator",
            "clip",
            "--evaluator-model",
            str(tmp_path / "nope"),
            "--steps",
            "8",
            "--run-dir",
            str(tmp_path / "run"),
            "--no-progress",
        ],
    )
    assert res.exit_code == 1 and "--evaluator-model" in res.output
    res = CliRunner().invoke(app, ["--evaluator", "s3d", "--no-progress"])
    assert res.exit_code == 2 and "roboclip" in res.output


LOOP = [
    "--set",
    "num_envs=4",
    "--set",
    "demos_per_task=1",
    "--set",
    "learning_starts=50",
    "--set",
    "eval_every_steps=1000",
    "--set",
    "iteration_env_steps=32",
    "--set",
    "update_period=2",
    "--set",
    "batch_size=16",
    "--set",
    'env_kwargs={"max_steps": 24}',
    "--set",
    "demo_reward=evaluator",
    "--no-progress",
]


@pytest.mark.parametrize("name", BASELINES)
def test_full_loop_trains_on_the_baselines_similarity(tiny, tmp_path, name):
    from trainer.loop import Trainer

    run = tmp_path / name
    res = CliRunner().invoke(
        app,
        [
            "--evaluator",
            name,
            "--evaluator-model",
            str(tiny[name]),
            "--workspace",
            "GoToPickup",
            "--steps",
            "300",
            "--run-dir",
            str(run),
            *LOOP,
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["env_steps"] >= 300 and out["updates"] > 0
    assert out["stored"] >= 300 // 24 and out["failed"] == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["evaluator"] == name and cfg["evaluator_model"] == str(tiny[name])

    # the stored terminal rewards, of the demos too, are the model's similarities, not 0/3 labels
    trainer = Trainer(cfg_from(run), run_dir=run, resume=True)
    try:
        n = trainer.buffer.ep_reward.n
        rewards, demo = trainer.buffer.ep_reward.data[:n], trainer.buffer.ep_demo.data[:n]
    finally:
        trainer.close()
    assert demo.sum() >= 5 and (~demo).sum() >= 300 // 24 and np.isfinite(rewards).all()
    for part in (rewards[demo], rewards[~demo]):
        assert not set(np.round(part, 6)) <= {0.0, 3.0} and len(set(np.round(part, 6))) > 1


def cfg_from(run):
    from trainer.config import config_from_dict

    return config_from_dict(json.loads((run / "config.json").read_text()))

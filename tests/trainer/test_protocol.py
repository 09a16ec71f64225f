"""One learning protocol whatever the evaluator (issue 10, part 1).

- the update schedule is counted in env steps: a slow evaluator gets no extra gradient steps;
- demonstrations are labelled by the evaluator under test, which never sees a ground-truth label;
- the target critic runs without dropout;
- `--preset paper` is Table A1 of the paper;
- `--obs rgb`: a frozen ResNet-18 in torchvision's state-dict layout, 512x7x7 features.
"""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from trainer.buffer import Episode
from trainer.cli import app
from trainer.config import TrainConfig, build_config
from trainer.evaluators import OracleEvaluator, Result
from trainer.features import FeatureSpec, MissionTokenizer
from trainer.iql import IQLAgent, IQLConfig
from trainer.loop import Trainer
from trainer.resnet import FrozenResNet18, ResNet18

# A short run: 2 envs, 8-step episodes, 1 demo per task, a training iteration of 8 env steps.
SHORT = [
    "num_envs=2",
    "demos_per_task=1",
    "learning_starts=20",
    "iteration_env_steps=8",
    "update_period=2",
    "batch_size=8",
    "eval_every_steps=100000",
    "checkpoint_every_steps=100000",
    "progress=false",
    'env_kwargs={"max_steps": 8}',
    "final_drain_s=10",
]


def run_with(ev, tmp_path, name, extra=(), **explicit):
    """A short run with the evaluator object `ev` (`explicit`: config fields, e.g. evaluator="alva")."""
    cfg = build_config(None, [*SHORT, *extra], workspace="GoToPickup", **{"total_env_steps": 48, **explicit})
    trainer = Trainer(cfg, run_dir=tmp_path / name, evaluator=ev)
    try:
        out = trainer.run()
    finally:
        trainer.close()
    return trainer, out


# -- the update schedule ------------------------------------------------------------------------
class SlowOracle(OracleEvaluator):
    """The oracle made slow: each poll takes `poll_s`, and a result comes back only on the
    `polls_before_ready`-th poll after its submit, with at most `max_in_flight` pending.

    Latency counted in polls (not wall clock) makes the collector wait deterministically,
    however loaded the machine is.
    """

    name = "slow-oracle"

    def __init__(self, polls_before_ready: int = 4, poll_s: float = 0.01, max_in_flight: int = 1):
        super().__init__()
        self.polls_before_ready, self.poll_s, self.max_in_flight = polls_before_ready, poll_s, max_in_flight
        self._polls: dict[int, int] = {}  # uid -> polls since its submit
        self.training = False  # set by the first online (non-demo) episode
        self.refused_while_training = 0  # times collection found no room for an online episode

    def can_submit(self) -> bool:
        room = self.pending() < self.max_in_flight
        self.refused_while_training += self.training and not room
        return room

    def submit(self, episode: Episode) -> str:
        self.training |= not episode.demo
        self._polls[episode.uid] = 0
        return super().submit(episode)

    def poll(self) -> list[Result]:
        time.sleep(self.poll_s)
        for r in self._done:
            self._polls[r.episode.uid] += 1
        ready = [r for r in self._done if self._polls[r.episode.uid] >= self.polls_before_ready]
        self._done = [r for r in self._done if r not in ready]
        return ready


def test_a_slow_evaluator_gets_the_same_updates_per_env_step_as_the_oracle(tmp_path):
    _, out_fast = run_with(OracleEvaluator(), tmp_path, "oracle")
    slow, out_slow = run_with(SlowOracle(), tmp_path, "slow")
    assert out_fast["env_steps"] == out_slow["env_steps"] == 48
    assert slow.evaluator.refused_while_training >= 3 and out_slow["reward_wait_s"] > 0  # collection waited
    expected = 48 // 8 * 2  # iterations x update_period: the demos fill the buffer past learning_starts
    assert out_fast["updates"] == out_slow["updates"] == expected
    assert out_slow["updates_while_waiting"] == 0
    with (tmp_path / "slow" / "metrics.csv").open() as f:
        assert int(list(csv.DictReader(f))[-1]["updates"]) == expected

    # the opt-in mode does what its name says, and the count above would catch it
    _, out2 = run_with(SlowOracle(), tmp_path, "slow-train", train_while_waiting=True)
    assert out2["updates_while_waiting"] > 0
    assert out2["updates"] == expected + out2["updates_while_waiting"]
    assert json.loads((tmp_path / "slow-train" / "config.json").read_text())["train_while_waiting"] is True
    assert json.loads((tmp_path / "slow" / "config.json").read_text())["train_while_waiting"] is False


# -- demonstrations ------------------------------------------------------------------------------
class DistinctiveEvaluator:
    """A real evaluator object that scores every episode 1.25 and keeps what it was handed."""

    name = "distinctive"
    needs_frames = False

    def __init__(self):
        self.seen: list[Episode] = []
        self._done: list[Result] = []

    def can_submit(self) -> bool:
        return True

    def submit(self, episode: Episode) -> str:
        self.seen.append(episode)
        self._done.append(Result(episode, 1.25, "done"))
        return str(episode.uid)

    def poll(self) -> list[Result]:
        out, self._done = self._done, []
        return out

    def pending(self) -> int:
        return len(self._done)

    def stats(self) -> dict:
        return {}

    def state(self) -> dict:
        return {}

    def load_state(self, state: dict) -> None:
        pass

    def close(self) -> None:
        pass


def test_demos_are_labelled_by_the_evaluator_under_test_and_ground_truth_stays_in_the_metrics(tmp_path):
    ev = DistinctiveEvaluator()
    trainer, _ = run_with(ev, tmp_path, "distinct", evaluator="alva")
    cfg = json.loads((tmp_path / "distinct" / "config.json").read_text())
    assert cfg["demo_reward"] == "evaluator"
    demos = [e for e in ev.seen if e.demo]
    assert len(demos) >= 8  # one bot demo per task (ten tasks; a perturbed one may fail)
    assert all(e.demo for e in ev.seen[: len(demos)])  # every demo went to the evaluator first
    buf = trainer.buffer
    is_demo = buf.ep_demo.view()
    assert is_demo.sum() == len(demos)
    # every stored reward is the evaluator's: 1.25 on the last step, 0 elsewhere; never the oracle's 3
    assert set(buf.ep_reward.view().tolist()) == {1.25}
    for e in range(buf.num_episodes):
        r = buf.episode_rewards(e)
        assert r[-1] == 1.25 and not r[:-1].any()
    # the evaluator never saw a ground-truth label...
    assert all(e.success is None and e.subtasks_done is None for e in ev.seen)
    # ...which the metrics still report
    with (tmp_path / "distinct" / "metrics.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    assert last["success_rate"] != "" and last["train_success_rate"] != ""


def test_the_oracle_alone_gets_ground_truth_and_demo_reward_oracle_is_refused_elsewhere(tmp_path):
    class SeeingOracle(OracleEvaluator):
        def submit(self, episode):
            assert episode.success is not None
            return super().submit(episode)

    trainer, _ = run_with(SeeingOracle(), tmp_path, "oracle")
    assert set(trainer.buffer.ep_reward.view().tolist()) <= {0.0, 3.0}
    with pytest.raises(ValueError, match="demo_reward=evaluator"):
        build_config(None, ["demo_reward=oracle"], evaluator="alva")
    assert build_config(None, ["demo_reward=oracle"], evaluator="oracle").demo_reward == "oracle"
    # `max`: every demo gets score_max, no evaluator asked
    ev = DistinctiveEvaluator()
    trainer, _ = run_with(ev, tmp_path, "max", ["demo_reward=max"], evaluator="alva")
    assert not any(e.demo for e in ev.seen)
    assert set(trainer.buffer.ep_reward.view()[trainer.buffer.ep_demo.view()].tolist()) == {3.0}


# -- the target critic ---------------------------------------------------------------------------
def _batch(B=8, L=8, A=6):
    rng = np.random.default_rng(0)
    tok = MissionTokenizer()
    window = {
        "feats": torch.from_numpy(rng.integers(0, 6, (B, L + 1, 7, 7, 3)).astype(np.uint8)),
        "direction": torch.from_numpy(rng.integers(0, 4, (B, L + 1))),
        "prev_action": torch.from_numpy(rng.integers(0, A + 1, (B, L + 1))),
        "mask": torch.ones(B, L + 1, dtype=torch.bool),
        "mission": torch.from_numpy(np.stack([tok.encode("go to the red ball, then pick up the key")] * B)),
    }
    return {
        "window": window,
        "action": torch.from_numpy(rng.integers(0, A, B)),
        "reward": torch.zeros(B),
        "done": torch.zeros(B),
    }


def test_the_target_critic_runs_without_dropout():
    torch.manual_seed(0)
    agent = IQLAgent(FeatureSpec("grid", (7, 7, 3), True), 6, MissionTokenizer().size, IQLConfig(dropout=0.9))
    agent.train()
    b = _batch()
    agent.update(b)
    agent.train(True)
    assert agent.critic.training and agent.policy.training  # the online nets train with dropout
    assert not any(m.training for m in agent.critic_target.modules())
    obs = {k: (v if k == "mission" else v[:, :8]) for k, v in b["window"].items()}
    with torch.no_grad():
        a, c = agent.critic_target(obs)["q1"], agent.critic_target(obs)["q1"]
        online = [agent.critic(obs)["q1"] for _ in range(2)]
    assert torch.equal(a, c)  # deterministic: with dropout 0.9 in train mode two passes would differ
    assert not torch.equal(*online)  # (as the online critic's do)


# -- presets --------------------------------------------------------------------------------------
def test_paper_preset_is_table_a1_and_quick_is_the_default():
    quick = build_config(None, [], workspace="PickupPutNext")
    assert quick.preset == "quick" and quick.total_env_steps == TrainConfig.total_env_steps == 200_000
    for ws, steps in (
        ("PickupPutNext", 500_000),
        ("OpenPickup", 500_000),
        ("GoToPickup", 500_000),
        ("KeyUnlock", 800_000),
        ("alva/KeyUnlock-v0", 800_000),
    ):
        assert build_config(None, [], preset="paper", workspace=ws).total_env_steps == steps
    p = build_config(None, [], preset="paper", workspace="KeyUnlock")
    table_a1 = {
        "batch_size": 128,
        "lr": 1e-4,
        "dropout": 0.1,
        "weight_decay": 0.1,
        "gamma": 0.97,
        "polyak": 0.005,
        "update_period": 8,
        "adv_clip_min": 0.0,
        "adv_clip_max": 100.0,
        "beta": 5.0,
        "expectile": 0.5,
        "context_len": 8,
    }
    assert {k: getattr(p, k) for k in table_a1} == table_a1
    assert p.demo_reward == "evaluator" and p.train_while_waiting is False
    # anything named explicitly still wins over the preset
    assert build_config(None, ["lr=3e-4"], preset="paper", total_env_steps=1000).total_env_steps == 1000
    assert build_config(None, ["lr=3e-4"], preset="paper").lr == 3e-4
    res = CliRunner().invoke(app, ["--preset", "huge"])
    assert res.exit_code == 2 and "preset must be quick or paper" in res.output


def test_iql_hyperparameters_are_declared_once():
    import dataclasses

    from trainer import config

    assert issubclass(config.TrainConfig, IQLConfig)
    own = set(config.TrainConfig.__dataclass_fields__) - set(IQLConfig.__dataclass_fields__)
    assert not own & {f.name for f in dataclasses.fields(IQLConfig)}
    assert build_config(None, ["beta=3"]).iql() == IQLConfig(beta=3.0)


# -- pixel observations: the frozen ResNet-18 ---------------------------------------------------
def _bn(p):
    return [f"{p}.weight", f"{p}.bias", f"{p}.running_mean", f"{p}.running_var", f"{p}.num_batches_tracked"]


def _block(p, downsample=False):
    keys = [f"{p}.conv1.weight", *_bn(f"{p}.bn1"), f"{p}.conv2.weight", *_bn(f"{p}.bn2")]
    if downsample:
        keys += [f"{p}.downsample.0.weight", *_bn(f"{p}.downsample.1")]
    return keys


# torchvision.models.resnet18().state_dict().keys(), in its order (122 keys)
TORCHVISION_RESNET18_KEYS = [
    "conv1.weight",
    *_bn("bn1"),
    *_block("layer1.0"),
    *_block("layer1.1"),
    *_block("layer2.0", True),
    *_block("layer2.1"),
    *_block("layer3.0", True),
    *_block("layer3.1"),
    *_block("layer4.0", True),
    *_block("layer4.1"),
    "fc.weight",
    "fc.bias",
]


def random_torchvision_weights(path, seed=0):
    """A random ResNet-18 state dict in torchvision's layout (with non-trivial BN statistics)."""
    torch.manual_seed(seed)
    net = ResNet18()
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    torch.save(net.state_dict(), path)
    return net


def test_resnet18_has_torchvision_state_dict_layout():
    sd = ResNet18().state_dict()
    assert len(TORCHVISION_RESNET18_KEYS) == 122
    assert list(sd) == TORCHVISION_RESNET18_KEYS
    assert sd["conv1.weight"].shape == (64, 3, 7, 7)
    assert sd["layer2.0.downsample.0.weight"].shape == (128, 64, 1, 1)
    assert sd["layer4.1.conv2.weight"].shape == (512, 512, 3, 3)
    assert sd["fc.weight"].shape == (1000, 512)


def test_frozen_encoder_loads_a_file_and_gives_512x7x7_features(tmp_path):
    path = tmp_path / "resnet18-random.pth"
    net = random_torchvision_weights(path).eval()
    enc = FrozenResNet18.from_file(path, batch_size=3)
    frames = np.random.default_rng(0).integers(0, 256, (5, 224, 224, 3), dtype=np.uint8)
    feats = enc.encode(frames)
    assert feats.shape == (5, 512, 7, 7) and feats.dtype == np.float16
    # the same function as the unfused network on ImageNet-normalised input
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    x = (x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(
        1, 3, 1, 1
    )
    with torch.no_grad():
        ref = net.features(x).numpy()
    assert np.allclose(feats.astype(np.float32), ref, atol=2e-2 * np.abs(ref).max())
    assert (
        enc.encode(frames[:1].repeat(2, 0)).tolist() == enc.encode(frames[:1]).repeat(2, 0).tolist()
    )  # batch-independent
    assert enc.encode(frames[:, :64, :64]).shape == (5, 512, 7, 7)  # other sizes are resized to 224 first
    assert not any(p.requires_grad for p in enc.parameters())
    # not a torchvision ResNet-18: a clear error
    bad = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match="not a torchvision ResNet-18"):
        FrozenResNet18.from_file(bad)


def test_obs_rgb_refuses_without_weights():
    with pytest.raises(ValueError, match="random frozen encoder is not the paper's"):
        build_config(None, [], obs="rgb")
    res = CliRunner().invoke(app, ["--obs", "rgb", "--no-progress"])
    assert res.exit_code == 2 and "--encoder-weights" in res.output


def test_a_run_on_resnet18_features(tmp_path):
    path = tmp_path / "resnet18-random.pth"
    random_torchvision_weights(path)
    # 2-step episodes: every frame costs a ResNet-18 pass on this CPU (two evaluations of ten tasks too)
    cfg = build_config(
        None,
        [
            "num_envs=2",
            "demos_per_task=0",
            "learning_starts=4",
            "iteration_env_steps=4",
            "update_period=1",
            "batch_size=4",
            "eval_every_steps=100000",
            "progress=false",
            'env_kwargs={"max_steps": 2}',
            "buffer_capacity=1000",
        ],
        workspace="GoToPickup",
        total_env_steps=12,
        obs="rgb",
        encoder_weights=str(path),
    )
    trainer = Trainer(cfg, run_dir=tmp_path / "rgb")
    try:
        assert trainer.spec.encoder == "resnet18" and trainer.spec.shape == (512, 7, 7)
        assert trainer.agent.critic.step.cnn[0].in_channels == 512  # the nets read the 512x7x7 map
        out = trainer.run()
    finally:
        trainer.close()
    assert out["updates"] > 0 and np.isfinite(trainer.last_losses["loss_q"])
    feats = trainer.buffer.feats.view()
    assert feats.dtype == np.float16 and feats.shape[1:] == (512, 7, 7) and np.abs(feats.astype(np.float32)).sum() > 0
    saved = json.loads((tmp_path / "rgb" / "config.json").read_text())
    assert saved["obs"] == "rgb" and saved["encoder_weights"] == str(path)


def test_the_service_labels_the_demos_before_training_starts(alva_stack, fake_vlm, tmp_path):
    """End to end: with `alva`, every demo is posted to the service and scored by the (fake) VLM."""
    stack = alva_stack(workers=2)
    fake_vlm.stage2_reply = "2"  # the bot's demos succeed: ground truth would have given them 3
    cfg = build_config(
        None,
        [
            "num_envs=2",
            "demos_per_task=1",
            "learning_starts=10",
            "iteration_env_steps=8",
            "update_period=1",
            "batch_size=8",
            "eval_every_steps=100000",
            "progress=false",
            'env_kwargs={"max_steps": 8}',
            "max_in_flight=4",
            "poll_wait_s=1",
            "final_drain_s=60",
            "segment_length=6",
            "cache=false",
        ],
        evaluator="alva",
        workspace="GoToPickup",
        total_env_steps=16,
        service_url=stack.url,
    )
    trainer = Trainer(cfg, run_dir=tmp_path / "alva-demos")
    try:
        out = trainer.run()
    finally:
        trainer.close()
    buf = trainer.buffer
    n_demos = int(buf.ep_demo.view().sum())
    assert n_demos >= 8 and out["stored"] == buf.num_episodes == n_demos + trainer.episodes
    assert set(buf.ep_reward.view().tolist()) == {2.0}  # the VLM's score, for the demos too
    assert len(fake_vlm.stage_calls(2)) == n_demos + trainer.episodes
    assert out["demo_label_s"] > 0
    with (tmp_path / "alva-demos" / "metrics.csv").open() as f:
        first = next(iter(csv.DictReader(f)))  # the evaluation point at env step 0, before any online episode
    assert int(first["env_steps"]) == 0 and int(first["buffer_episodes"]) == n_demos and int(first["pending"]) == 0

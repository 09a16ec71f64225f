"""Throughput of the frozen ResNet-18 frame encoder of `--obs rgb` (trainer/resnet.py) on the CPU.

    python bench/trainer/resnet_features.py [--threads 1] [--weights PATH]

Prints ms per 224x224 frame for batch sizes 1, 8 (one vector step of 8 envs) and 32, for the
folded, channels-last encoder the trainer uses and for the plain network (BN unfolded), on the
same frames. Without --weights the weights are random (the speed does not depend on them).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from trainer.resnet import FrozenResNet18, ResNet18, load_torchvision_state


def best_ms_per_frame(fn, n: int, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * min(times) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--weights", default=None, help="a torchvision ResNet-18 state dict (default: random)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    state = load_torchvision_state(args.weights) if args.weights else ResNet18().state_dict()
    enc = FrozenResNet18(state)
    plain = ResNet18()
    plain.load_state_dict(state)
    plain.eval()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {args.threads} thread(s), weights: {args.weights or 'random'}")
    print("| batch | trainer encoder (ms/frame) | plain ResNet-18 (ms/frame) |")
    print("|---|---|---|")
    for n in (1, 8, 32):
        frames = rng.integers(0, 256, (n, 224, 224, 3), dtype=np.uint8)
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div(255)
        enc.encode(frames)  # warm-up
        with torch.inference_mode():
            plain_ms = best_ms_per_frame(lambda x=x: plain.features(x), n)
        print(f"| {n} | {best_ms_per_frame(lambda frames=frames: enc.encode(frames), n):.1f} | {plain_ms:.1f} |")


if __name__ == "__main__":
    main()

"""How fast the baselines score episodes on the CPU, at the real models' sizes (random weights).

No weights can be downloaded here, so each model is built at its released architecture from
the default configs (CLIP ViT-B/32, X-CLIP base-patch32 with 8 frames, R3M's ResNet-50 with
DistilBERT-base and a 1024-wide reward head), with random weights and the tiny offline
tokenizers: the compute is the real models', the rewards are noise. Prints seconds per batch
and per episode for a few batch sizes, on `--threads` torch threads, 224x224 frames.

    python bench/baselines/bench_scorers.py --threads 1 --batches 1 8
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def build(folder: Path) -> dict[str, Path]:
    from transformers import (
        CLIPConfig,
        CLIPModel,
        CLIPProcessor,
        DistilBertConfig,
        DistilBertModel,
        XCLIPConfig,
        XCLIPModel,
        XCLIPProcessor,
    )
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil
    from transformers.models.videomae.image_processing_pil_videomae import (
        VideoMAEImageProcessorPil,
    )

    from trainer.baselines.resnet50 import ResNet50
    from trainer.baselines.scorers import LanguageReward
    from trainer.baselines.tiny import _clip_tokenizer, _tiny_r3m

    tok = _clip_tokenizer(folder / "tok")
    text = dict(
        vocab_size=len(tok), bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id
    )
    paths = {"clip": folder / "clip", "roboclip": folder / "xclip", "r3m": folder / "r3m"}
    CLIPModel(CLIPConfig(text_config=text)).save_pretrained(paths["clip"])  # ViT-B/32 sizes
    CLIPProcessor(image_processor=CLIPImageProcessorPil(), tokenizer=tok).save_pretrained(paths["clip"])
    XCLIPModel(XCLIPConfig(text_config=text)).save_pretrained(paths["roboclip"])  # base-patch32, 8 frames
    XCLIPProcessor(image_processor=VideoMAEImageProcessorPil(), tokenizer=tok).save_pretrained(paths["roboclip"])
    _tiny_r3m(paths["r3m"])  # the tiny tokenizer and layout, then the real sizes over them
    language = DistilBertModel(DistilBertConfig(vocab_size=200))
    language.save_pretrained(paths["r3m"] / "language")
    convnet, head = ResNet50(64), LanguageReward(2 * 2048 + 768, 1024)
    state = {f"module.convnet.{k}": v for k, v in convnet.state_dict().items()}
    state |= {f"module.lang_rew.{k}": v for k, v in head.state_dict().items()}
    torch.save({"r3m": state}, paths["r3m"] / "model.pt")
    return paths


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from trainer.baselines.scorers import load_scorer

    rng = np.random.default_rng(0)
    episode = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(25)]  # T = 24
    with tempfile.TemporaryDirectory() as tmp:
        paths = build(Path(tmp))
        print(
            f"| evaluator | batch | s per batch | s per episode |   (torch threads: {args.threads}; random weights, "
            "released sizes)"
        )
        print("|---|---|---|---|")
        for name, path in paths.items():
            scorer = load_scorer(name, str(path))
            clip = [episode[i] for i in scorer.frame_indices(len(episode))]
            for b in args.batches:
                missions = [f"go to the red ball, then pick up the blue key {i % 10}" for i in range(b)]
                scorer.score(missions, [clip] * b)  # warm-up (and the text cache)
                t0 = time.perf_counter()
                for _ in range(args.repeat):
                    scorer.score(missions, [clip] * b)
                dt = (time.perf_counter() - t0) / args.repeat
                print(f"| {name} | {b} | {dt:.3f} | {dt / b:.3f} |")


if __name__ == "__main__":
    main()

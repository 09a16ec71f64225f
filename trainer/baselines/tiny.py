"""Tiny random baseline models, built offline: for the tests and `alva reproduce --smoke`.

`write_tiny_models(folder)` writes one model per baseline, each loadable as `--evaluator-model`
through the same code as the real weights:

- `tiny-random-clip/`: a 1-layer CLIPModel and its processor (`save_pretrained`);
- `tiny-random-xclip/`: a 1-layer XCLIPModel (8 frames) and its processor;
- `tiny-random-r3m/`: `model.pt` in R3M's checkpoint layout (`{"r3m": state_dict}` with
  `module.convnet.*` a ResNet-50 of width 8 and `module.lang_rew.pred.*`), and `language/`, a
  tiny DistilBERT standing in for `distilbert-base-uncased`.

The tokenizers are built here from tiny vocabularies (CLIP: one token per byte; DistilBERT:
BabyAI's words and letters). The weights are random (fixed seeds): the rewards they give are
noise, which is why every folder is named "tiny-random-*" and holds a TINY_RANDOM.txt that makes
the evaluator log a warning.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from .scorers import TINY_MARKER

MARKER_TEXT = (
    "TINY RANDOM model built offline by trainer.baselines.write_tiny_models: random weights, "
    "its rewards are noise. For tests and the smoke run only, never for results.\n"
)

_WORD_TEXT = (
    "pick up the a an then put next to open go key ball box door red green blue purple yellow grey "
    "of you and behind on in"
)
_WORDS = _WORD_TEXT.split()


def _byte_chars() -> list[str]:
    """GPT-2/CLIP's byte-to-unicode alphabet: one printable character per byte."""
    bs = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    cs = bs[:]
    extra = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + extra)
            extra += 1
    return [chr(c) for c in cs]


def _clip_tokenizer(folder: Path):
    """A CLIP BPE tokenizer with no merges: every byte a token (with and without `</w>`)."""
    from transformers import CLIPTokenizer

    chars = _byte_chars()
    vocab = {t: i for i, t in enumerate([*chars, *(c + "</w>" for c in chars), "<|startoftext|>", "<|endoftext|>"])}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(vocab=str(folder / "vocab.json"), merges=str(folder / "merges.txt"))


def _text_config(tok) -> dict:
    return dict(
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=37,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=77,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
        pad_token_id=tok.pad_token_id,
    )


def _tiny_clip(path: Path, scratch: Path) -> None:
    import torch
    from transformers import CLIPConfig, CLIPModel, CLIPProcessor
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    tok = _clip_tokenizer(scratch / "clip-tokenizer")
    config = CLIPConfig(
        text_config=_text_config(tok),
        projection_dim=16,
        vision_config=dict(
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
        ),
    )
    torch.manual_seed(0)
    CLIPModel(config).eval().save_pretrained(path)
    images = CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    CLIPProcessor(image_processor=images, tokenizer=tok).save_pretrained(path)


def _tiny_xclip(path: Path, scratch: Path) -> None:
    import torch
    from transformers import XCLIPConfig, XCLIPModel, XCLIPProcessor
    from transformers.models.videomae.image_processing_pil_videomae import (
        VideoMAEImageProcessorPil,
    )

    tok = _clip_tokenizer(scratch / "xclip-tokenizer")
    config = XCLIPConfig(
        text_config=_text_config(tok),
        projection_dim=32,
        prompt_layers=1,
        prompt_num_attention_heads=2,
        vision_config=dict(
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
            num_frames=8,
            mit_hidden_size=32,
            mit_intermediate_size=37,
            mit_num_hidden_layers=1,
            mit_num_attention_heads=2,
        ),
    )
    torch.manual_seed(0)
    XCLIPModel(config).eval().save_pretrained(path)
    frames = VideoMAEImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    XCLIPProcessor(image_processor=frames, tokenizer=tok).save_pretrained(path)


def _tiny_r3m(path: Path, width: int = 8, hidden: int = 32) -> None:
    import torch
    from transformers import DistilBertConfig, DistilBertModel, DistilBertTokenizer

    from .resnet50 import ResNet50
    from .scorers import LanguageReward

    words = [
        "[PAD]",
        "[UNK]",
        "[CLS]",
        "[SEP]",
        "[MASK]",
        ",",
        ".",
        *_WORDS,
        *"abcdefghijklmnopqrstuvwxyz",
        *(f"##{c}" for c in "abcdefghijklmnopqrstuvwxyz"),
    ]
    tok = DistilBertTokenizer(vocab={w: i for i, w in enumerate(dict.fromkeys(words))})
    torch.manual_seed(0)
    language = DistilBertModel(
        DistilBertConfig(
            vocab_size=len(tok),
            dim=32,
            hidden_dim=37,
            n_layers=1,
            n_heads=2,
            max_position_embeddings=64,
            pad_token_id=0,
        )
    ).eval()
    convnet = ResNet50(width)
    head = LanguageReward(2 * convnet.out_dim + 32, hidden)
    state = {f"module.convnet.{k}": v for k, v in convnet.state_dict().items()}
    state |= {f"module.lang_rew.{k}": v for k, v in head.state_dict().items()}
    path.mkdir(parents=True, exist_ok=True)
    torch.save({"r3m": state}, path / "model.pt")
    language.save_pretrained(path / "language")
    tok.save_pretrained(path / "language")


def write_tiny_models(folder: Path) -> dict[str, Path]:
    """Build the three tiny random baselines under `folder`; returns {evaluator: --evaluator-model path}."""
    folder = Path(folder)
    paths = {
        "clip": folder / "tiny-random-clip",
        "r3m": folder / "tiny-random-r3m",
        "roboclip": folder / "tiny-random-xclip",
    }
    scratch = folder / ".tokenizers"
    _tiny_clip(paths["clip"], scratch)
    _tiny_r3m(paths["r3m"])
    _tiny_xclip(paths["roboclip"], scratch)
    shutil.rmtree(scratch)  # the tokenizers were saved with their models
    for p in paths.values():
        (p / TINY_MARKER).write_text(MARKER_TEXT)
    return paths

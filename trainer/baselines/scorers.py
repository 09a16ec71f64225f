"""The baselines' models: each turns (instruction, frames of an episode) into the paper's similarity.

| evaluator | model (default `--evaluator-model`) | frames read | terminal reward |
|---|---|---|---|
| `clip` | CLIP (`openai/clip-vit-base-patch32`) | the final frame I_T | cos(image(I_T), text(l)) |
| `r3m` | R3M ResNet-50 + its language reward head (a `model.pt`) | I_0 and I_T | R3M's R(e_0, e_T, l) |
| `roboclip` | X-CLIP (`microsoft/xclip-base-patch32`) for S3D | `num_frames` over τ | cos(video(τ), text(l)) |

Each scorer loads real weights through the real loading code (transformers `from_pretrained`
for CLIP and X-CLIP, `torch.load` of R3M's checkpoint), by hub name or local path. All run on
the CPU in inference mode; see docs/trainer.md ("Baselines") for each choice.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .resnet50 import ResNet50

log = logging.getLogger("alva.trainer")

DEFAULT_MODELS: dict[str, str | None] = {
    "clip": "openai/clip-vit-base-patch32",
    "roboclip": "microsoft/xclip-base-patch32",
    "r3m": None,  # R3M's weights are not on the hub: a file the user gives
}
R3M_LANGUAGE_MODEL = "distilbert-base-uncased"  # R3M's frozen sentence encoder (r3m/models_language.py)
TINY_MARKER = "TINY_RANDOM.txt"  # written by write_tiny_models: the evaluator warns when it loads one
_CACHE_MAX = 4096  # text embeddings kept per scorer (missions repeat: ten tasks a workspace)


def is_tiny_random(source: str | None) -> bool:
    if not source:
        return False
    p = Path(source)
    folder = p if p.is_dir() else p.parent
    return p.exists() and (folder / TINY_MARKER).exists()


def _load_error(evaluator: str, source: str, exc: Exception, what: str) -> ValueError:
    return ValueError(
        f"--evaluator-model {source!r}: the {evaluator} evaluator could not load it ({type(exc).__name__}: {exc}). "
        f"Give {what}."
    )


def _pooled(out) -> torch.Tensor:
    """`get_*_features` return a tensor (transformers 4) or an output with `pooler_output` (5)."""
    return out if isinstance(out, torch.Tensor) else out.pooler_output


class _TextCache:
    def __init__(self, embed):
        self.embed, self.cache = embed, {}

    def __call__(self, missions: list[str]) -> torch.Tensor:
        new = [m for m in dict.fromkeys(missions) if m not in self.cache]
        if new:
            if len(self.cache) + len(new) > _CACHE_MAX:
                self.cache.clear()
            self.cache.update(zip(new, self.embed(new), strict=True))
        return torch.stack([self.cache[m] for m in missions])


class Scorer:
    """What the evaluator needs of a model: which frames it reads, and a batch of rewards."""

    name = ""
    source = ""  # the hub name or path it was loaded from
    tiny_random = False  # loaded from write_tiny_models' output: its rewards are noise

    def __init__(self, source: str | None) -> None:
        """Loads the model from `source`, a hub name or a folder (None only for r3m, which refuses it clearly)."""
        raise NotImplementedError

    def frame_indices(self, n: int) -> list[int]:
        """Of an episode's n frames (I_0 .. I_T), the ones `score` reads, in order."""
        raise NotImplementedError

    def score(self, missions: list[str], clips: list[list[np.ndarray]]) -> list[float]:
        """One similarity per (instruction, picked frames)."""
        raise NotImplementedError


class ClipScorer(Scorer):
    """CLIP: the cosine similarity between the final frame I_T and the instruction (Section 4.2)."""

    name = "clip"

    def __init__(self, source: str):
        from transformers import AutoProcessor, CLIPModel

        try:
            self.processor = AutoProcessor.from_pretrained(source)
            self.model = CLIPModel.from_pretrained(source).eval()
        except Exception as exc:
            raise _load_error(
                "clip",
                source,
                exc,
                "a CLIP hub name (e.g. openai/clip-vit-base-patch32) "
                "or a folder saved with save_pretrained (model and processor)",
            ) from exc
        self.max_len = self.model.config.text_config.max_position_embeddings
        self.text = _TextCache(self._embed_text)

    def frame_indices(self, n: int) -> list[int]:
        return [n - 1]

    def _embed_text(self, texts: list[str]) -> torch.Tensor:
        tok = self.processor.tokenizer(
            texts, padding=True, truncation=True, max_length=self.max_len, return_tensors="pt"
        )
        return F.normalize(_pooled(self.model.get_text_features(**tok)), dim=-1)

    def score(self, missions: list[str], clips: list[list[np.ndarray]]) -> list[float]:
        with torch.inference_mode():
            pixels = self.processor.image_processor([c[-1] for c in clips], return_tensors="pt")["pixel_values"]
            image = F.normalize(_pooled(self.model.get_image_features(pixel_values=pixels)), dim=-1)
            return (image * self.text(missions)).sum(-1).tolist()


class XClipScorer(Scorer):
    """RoboCLIP with X-CLIP: the video-text cosine between the whole trajectory and the instruction.

    The video is `num_frames` frames (the model's; 8 for xclip-base-patch32) taken uniformly over
    the episode, I_0 and I_T included. X-CLIP conditions the text embedding on the video (its
    prompt generator), so the pair is scored in one forward pass: cos(video_embeds[b], text_embeds[b, l_b]),
    i.e. `logits_per_video` without the logit scale.
    """

    name = "roboclip"

    def __init__(self, source: str):
        from transformers import AutoProcessor, XCLIPModel

        try:
            self.processor = AutoProcessor.from_pretrained(source)
            self.model = XCLIPModel.from_pretrained(source).eval()
        except Exception as exc:
            raise _load_error(
                "roboclip",
                source,
                exc,
                "an X-CLIP hub name (e.g. microsoft/xclip-base-patch32) "
                "or a folder saved with save_pretrained (model and processor)",
            ) from exc
        self.num_frames = int(self.model.config.vision_config.num_frames)
        self.max_len = self.model.config.text_config.max_position_embeddings

    def frame_indices(self, n: int) -> list[int]:
        return np.linspace(0, n - 1, self.num_frames).round().astype(int).tolist()

    def score(self, missions: list[str], clips: list[list[np.ndarray]]) -> list[float]:
        texts = list(dict.fromkeys(missions))
        with torch.inference_mode():
            inputs = self.processor(
                text=texts,
                videos=[list(c) for c in clips],
                return_tensors="pt",
                padding=True,
                truncation=True,
                max_length=self.max_len,
            )
            out = self.model(**inputs)
            cos = torch.einsum("bd,bkd->bk", out.video_embeds, out.text_embeds)  # both L2-normalised
            return [float(cos[b, texts.index(m)]) for b, m in enumerate(missions)]


class LanguageReward(nn.Module):
    """R3M's language reward head (r3m/models_language.py): an MLP on [e_0, e_t, l] -> one logit."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        layers: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.ReLU()]
        for _ in range(3):
            layers += [nn.Linear(hidden, hidden), nn.ReLU()]
        self.pred = nn.Sequential(*layers, nn.Linear(hidden, 1))

    def forward(self, e0: torch.Tensor, et: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        return self.pred(torch.cat([e0, et, lang], -1)).squeeze(-1)


def read_r3m_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """R3M's `model.pt` (`{"r3m": state_dict}` of a DataParallel R3M) as one state dict without `module.`."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and isinstance(state.get("r3m"), dict):
        state = state["r3m"]
    if not isinstance(state, dict):
        raise TypeError(f"{path}: not a state dict (R3M's model.pt holds {{'r3m': state_dict}})")
    return {k.removeprefix("module."): v for k, v in state.items()}


IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


class R3MScorer(Scorer):
    """R3M: its language reward R(e_0, e_T, l) between the first and last observation and the task.

    `source` is R3M's checkpoint file (`~/.r3m/r3m_50/model.pt`, as `r3m.load_r3m("resnet50")`
    downloads it) or a folder holding `model.pt`. The sentence encoder is R3M's: DistilBERT
    (`distilbert-base-uncased`, frozen in R3M, so the hub weights are the ones R3M used), the mean
    of its last hidden states over the instruction's tokens; a `language/` folder beside
    `model.pt` (saved with save_pretrained) is used instead of the hub when present.
    """

    name = "r3m"
    layout = (
        "module.convnet.* (torchvision ResNet-50, fc dropped), "
        "module.lang_rew.pred.{0,2,4,6,8}.{weight,bias} (the language reward MLP)"
    )

    def __init__(self, source: str | None):
        if not source:
            raise ValueError(
                "the r3m evaluator needs --evaluator-model PATH: R3M's ResNet-50 checkpoint model.pt "
                "(r3m.load_r3m('resnet50') downloads it to ~/.r3m/r3m_50/model.pt)"
            )
        from transformers import AutoModel, AutoTokenizer

        p = Path(source)
        weights = p / "model.pt" if p.is_dir() else p
        language = str(p / "language") if p.is_dir() and (p / "language").is_dir() else R3M_LANGUAGE_MODEL
        try:
            state = read_r3m_checkpoint(weights)
        except Exception as exc:
            raise _load_error(
                "r3m", source, exc, f"R3M's model.pt, a torch.save of {{'r3m': state_dict}} with {self.layout}"
            ) from exc
        conv = {k.removeprefix("convnet."): v for k, v in state.items() if k.startswith("convnet.")}
        head = {k.removeprefix("lang_rew."): v for k, v in state.items() if k.startswith("lang_rew.")}
        if "conv1.weight" not in conv:
            raise ValueError(
                f"--evaluator-model {source!r}: no ResNet-50 under module.convnet.* (expected {self.layout})"
            )
        if "pred.0.weight" not in head:
            raise ValueError(
                f"--evaluator-model {source!r}: no language reward head under module.lang_rew.* "
                "(a checkpoint with the head removed cannot score an instruction; "
                f"expected {self.layout})"
            )
        try:
            self.convnet = ResNet50(width=int(conv["conv1.weight"].shape[0]))
            self.convnet.load_state_dict(conv, strict=True)
            hidden, in_dim = head["pred.0.weight"].shape
            self.head = LanguageReward(int(in_dim), int(hidden))
            self.head.load_state_dict(head, strict=True)
        except RuntimeError as exc:
            raise ValueError(
                f"--evaluator-model {source!r}: not R3M's ResNet-50 layout ({self.layout}): {exc}"
            ) from exc
        try:
            self.tokenizer = AutoTokenizer.from_pretrained(language)
            self.language = AutoModel.from_pretrained(language).eval()
        except Exception as exc:
            raise _load_error(
                "r3m",
                language,
                exc,
                f"R3M's sentence encoder {R3M_LANGUAGE_MODEL} (hub) or a language/ folder beside model.pt",
            ) from exc
        lang_dim = int(self.language.config.hidden_size)
        if in_dim != 2 * self.convnet.out_dim + lang_dim:
            raise ValueError(
                f"--evaluator-model {source!r}: the reward head takes {in_dim} inputs, but 2 x "
                f"{self.convnet.out_dim} (ResNet) + {lang_dim} (language model {language}) = "
                f"{2 * self.convnet.out_dim + lang_dim}"
            )
        self.convnet.eval()
        self.head.eval()
        self.text = _TextCache(self._embed_text)

    def frame_indices(self, n: int) -> list[int]:
        return [0, n - 1]

    def _embed_text(self, texts: list[str]) -> torch.Tensor:
        # one sentence at a time, as R3M's LangEncoder sees it: mean(1) over every token, unpadded
        out = []
        for t in texts:
            tok = self.tokenizer([t], return_tensors="pt")
            h = self.language(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"]).last_hidden_state
            out.append(h.mean(1)[0])
        return torch.stack(out)

    def _embed_frames(self, frames: np.ndarray) -> torch.Tensor:
        """R3M's forward: [0, 255] -> /255 -> (Resize(256), CenterCrop(224) unless 224x224) -> ImageNet norm."""
        x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-2:] != (224, 224):
            h, w = x.shape[-2:]
            s = 256 / min(h, w)
            x = F.interpolate(
                x, size=(round(h * s), round(w * s)), mode="bilinear", antialias=True, align_corners=False
            )
            top, left = (x.shape[-2] - 224) // 2, (x.shape[-1] - 224) // 2
            x = x[..., top : top + 224, left : left + 224]
        return self.convnet((x - IMAGENET_MEAN) / IMAGENET_STD)

    def score(self, missions: list[str], clips: list[list[np.ndarray]]) -> list[float]:
        with torch.inference_mode():
            e = self._embed_frames(np.stack([f for c in clips for f in (c[0], c[-1])]))
            return self.head(e[0::2], e[1::2], self.text(missions)).tolist()


SCORERS: dict[str, type[Scorer]] = {"clip": ClipScorer, "r3m": R3MScorer, "roboclip": XClipScorer}


def load_scorer(evaluator: str, source: str | None) -> Scorer:
    """The scorer of one baseline, its weights loaded from `source` (default: DEFAULT_MODELS)."""
    source = source or DEFAULT_MODELS[evaluator]
    scorer = SCORERS[evaluator](source)
    scorer.source = source or ""
    scorer.tiny_random = is_tiny_random(source)
    if scorer.tiny_random:
        log.warning(
            "the %s evaluator loaded TINY RANDOM weights from %s: its rewards are noise (for tests "
            "and the smoke run only)",
            evaluator,
            source,
        )
    return scorer

"""Image bytes, pixels and estimated image tokens sent per trajectory: frame selection, composite
size and JPEG quality.

    python bench/image_tokens.py                 # writes bench/results/image_tokens.{json,md}
    python bench/image_tokens.py --random 4      # fewer BabyAI random-policy episodes

No service and no VLM: each trajectory's frames are stored as the API stores them (JPEG 95), and
each segment's composite is built by the workers' own code (worker/segment_view.py), exactly the
image a Stage-1 call or the one-stage call sends. Image tokens are *estimated* from the composite's
size with each backbone's published preprocessing (no model runs here):

- Qwen2-VL / Qwen2.5-VL: `smart_resize` of transformers' Qwen2VLImageProcessor (sides rounded to
  multiples of 28 = 14 px patches merged 2x2, pixels within [3136, 12845056]), one token per 28x28.
- GPT-4o (`detail: high`): fit in 2048x2048, shortest side scaled down to 768, 170 tokens per
  512 px tile plus 85.
- Idefics3 (Idefics3ImageProcessor defaults): longest edge resized to 1456 (up or down), sides
  rounded up to multiples of 364, one 364 px tile each plus a global image, 169 tokens per tile.

Data: examples/*.npz (BabyAI, 3 bot episodes and 1 random), BabyAI random-policy episodes played
here with examples/make_examples.py's renderer (blocked moves and no-op pickups/toggles repeat a
frame), and synthetic trajectories of distinct frames (alva/testing/trajectories.py: nothing to
merge, the control).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from alva.segments import split_segments  # noqa: E402
from alva.settings import Settings  # noqa: E402
from alva.testing.trajectories import make_frames  # noqa: E402
from service.trajectory import encode_frames  # noqa: E402
from worker.segment_view import view_segment  # noqa: E402

RESULTS = ROOT / "bench" / "results"
MAX_SIDES = (512, 768, 1024, 1536, 2048)
QUALITIES = (50, 75, 90, 95)


# --- image tokens per backbone (estimates from the published preprocessing) -------------------------


def qwen2_vl_tokens(h: int, w: int, factor: int = 28, min_pixels: int = 3136, max_pixels: int = 12845056) -> int:
    h_bar, w_bar = round(h / factor) * factor, round(w / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt(h * w / max_pixels)
        h_bar, w_bar = (
            max(factor, math.floor(h / beta / factor) * factor),
            max(factor, math.floor(w / beta / factor) * factor),
        )
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (h * w))
        h_bar, w_bar = math.ceil(h * beta / factor) * factor, math.ceil(w * beta / factor) * factor
    return (h_bar // factor) * (w_bar // factor)


def gpt4o_tokens(h: int, w: int) -> int:
    scale = min(1.0, 2048 / max(h, w))
    h, w = h * scale, w * scale
    scale = min(1.0, 768 / min(h, w))
    h, w = h * scale, w * scale
    return 85 + 170 * math.ceil(h / 512) * math.ceil(w / 512)


def idefics3_tokens(h: int, w: int, longest: int = 1456, tile: int = 364, per_tile: int = 169) -> int:
    if w >= h:
        w2 = longest
        h2 = int(w2 / (w / h))
    else:
        h2 = longest
        w2 = int(h2 * (w / h))
    h2, w2 = math.ceil(h2 / tile) * tile, math.ceil(w2 / tile) * tile
    tiles = (h2 // tile) * (w2 // tile)
    return per_tile * (tiles + 1 if tiles > 1 else 1)  # the tiles and a global image, or the one image


BACKBONES = {"qwen2_vl": qwen2_vl_tokens, "gpt4o_high": gpt4o_tokens, "idefics3": idefics3_tokens}


# --- data -------------------------------------------------------------------------------------------


def examples() -> list[tuple[str, np.ndarray]]:
    out = []
    for path in sorted((ROOT / "examples").glob("*.npz")):
        with np.load(path, allow_pickle=False) as z:
            out.append((f"examples/{path.stem}", z["frames"]))
    return out


def babyai_random(n: int, actions: int = 50) -> list[tuple[str, np.ndarray]]:
    spec = importlib.util.spec_from_file_location("make_examples", ROOT / "examples" / "make_examples.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    envs = ("BabyAI-PickupLoc-v0", "BabyAI-GoToLocal-v0", "BabyAI-OpenDoor-v0")
    out = []
    for seed in range(n):
        env_id = envs[seed % len(envs)]
        frames, *_ = module.play(env_id, 100 + seed, "random", actions)
        out.append((f"babyai-random/{env_id}/{100 + seed}", frames))
    return out


def synthetic(n: int) -> list[tuple[str, np.ndarray]]:
    return [(f"synthetic/{seed}", make_frames(51, (480, 640), seed=seed)) for seed in range(n)]


# --- measuring --------------------------------------------------------------------------------------


def sent(encoded: list[bytes], options: dict, settings: Settings) -> dict:
    """What the VLM is sent for one trajectory: composites' bytes, pixels, frames and tokens."""
    totals = {"segments": 0, "frames_shown": 0, "bytes": 0, "pixels": 0, **{b: 0 for b in BACKBONES}}
    for seg in split_segments(len(encoded), options["segment_length"]):
        view = view_segment(
            encoded[seg.frame_start : seg.frame_end + 1], seg.frame_start, seg.frame_end, options, settings
        )
        image = view.image(settings)
        h, w = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR).shape[:2]
        totals["segments"] += 1
        totals["frames_shown"] += len(view.encoded)
        totals["bytes"] += len(image)
        totals["pixels"] += h * w
        for name, tokens in BACKBONES.items():
            totals[name] += tokens(h, w)
    return totals


def mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=9, help="BabyAI random-policy episodes to play")
    parser.add_argument("--synthetic", type=int, default=3, help="synthetic trajectories (distinct frames)")
    args = parser.parse_args()
    began = time.perf_counter()
    groups = {
        "examples (BabyAI)": examples(),
        "BabyAI random policy": babyai_random(args.random),
        "synthetic, distinct 640x480 frames": synthetic(args.synthetic),
    }
    stored = {
        g: [(name, [f.encoded for f in encode_frames(list(frames), "jpeg")]) for name, frames in items]
        for g, items in groups.items()
    }
    base = {"segment_length": 10, "use_timesteps": True, "use_actions": True}

    selection: dict = {}
    for group, items in stored.items():
        for mode in ("all", "changed"):
            rows = [
                {"trajectory": name, "frames": len(enc), **sent(enc, base | {"frame_selection": mode}, Settings())}
                for name, enc in items
            ]
            selection.setdefault(group, {})[mode] = rows

    sweep: dict = {}
    sweep_sets = {
        "BabyAI, 224x224 frames": [enc for g in ("examples (BabyAI)", "BabyAI random policy") for _, enc in stored[g]],
        "synthetic, 640x480 frames": [enc for _, enc in stored["synthetic, distinct 640x480 frames"]],
    }
    for name, trajectories in sweep_sets.items():
        for side in MAX_SIDES:
            for quality in QUALITIES:
                settings = Settings(composite_max_side=side, composite_jpeg_quality=quality)
                rows = [sent(enc, base | {"frame_selection": "all"}, settings) for enc in trajectories]
                sweep.setdefault(name, {})[f"{side}/{quality}"] = {
                    "max_side": side,
                    "quality": quality,
                    "bytes": mean(rows, "bytes"),
                    "pixels": mean(rows, "pixels"),
                    **{b: mean(rows, b) for b in BACKBONES},
                }
    elapsed = time.perf_counter() - began
    RESULTS.mkdir(exist_ok=True)
    meta = {
        "machine": f"{platform.machine()}, {platform.python_version()}, shared with other jobs",
        "seconds": round(elapsed, 1),
        "defaults": {"composite_max_side": 1536, "composite_jpeg_quality": 90, "segment_length": 10},
    }
    (RESULTS / "image_tokens.json").write_text(
        json.dumps({"meta": meta, "selection": selection, "sweep": sweep}, indent=1) + "\n"
    )
    md = report(selection, sweep, meta)
    (RESULTS / "image_tokens.md").write_text(md)
    print(md)


def report(selection: dict, sweep: dict, meta: dict) -> str:
    lines = [
        "# Image bytes, pixels and tokens sent per trajectory",
        "",
        "Written by `python bench/image_tokens.py` (no VLM: composites built by the workers' code; tokens are",
        "estimates from each backbone's published preprocessing, see the script's docstring).",
        f"Defaults: F = 10, ALVA_COMPOSITE_MAX_SIDE = 1536, ALVA_COMPOSITE_JPEG_QUALITY = 90. {meta['seconds']} s.",
        "",
        "## frame_selection: all vs changed (means per trajectory)",
        "",
        "| data | n | frames | selection | frames shown | KB sent | Mpixels "
        "| Qwen2-VL tokens | GPT-4o tokens | Idefics3 tokens |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for group, modes in selection.items():
        for mode, rows in modes.items():
            lines.append(
                f"| {group} | {len(rows)} | {mean(rows, 'frames'):.1f} | {mode} | {mean(rows, 'frames_shown'):.1f} | "
                f"{mean(rows, 'bytes') / 1000:.1f} | {mean(rows, 'pixels') / 1e6:.2f} | {mean(rows, 'qwen2_vl'):.0f} | "
                f"{mean(rows, 'gpt4o_high'):.0f} | {mean(rows, 'idefics3'):.0f} |"
            )
        a, c = modes["all"], modes["changed"]
        lines.append(
            f"| {group} | | | changed / all | {mean(c, 'frames_shown') / mean(a, 'frames_shown'):.2f} | "
            f"{mean(c, 'bytes') / mean(a, 'bytes'):.2f} | {mean(c, 'pixels') / mean(a, 'pixels'):.2f} | "
            f"{mean(c, 'qwen2_vl') / mean(a, 'qwen2_vl'):.2f} | {mean(c, 'gpt4o_high') / mean(a, 'gpt4o_high'):.2f} | "
            f"{mean(c, 'idefics3') / mean(a, 'idefics3'):.2f} |"
        )
    for name, table in sweep.items():
        lines += [
            "",
            f"## ALVA_COMPOSITE_MAX_SIDE and JPEG quality: {name} (frame_selection all; means per trajectory)",
            "",
            "KB sent by JPEG quality, and the estimated image tokens (they depend on the size, not the quality).",
            "Frames are never scaled up, so a max side above the grid's natural size changes nothing.",
            "",
            "| max side | "
            + " | ".join(f"KB q{q}" for q in QUALITIES)
            + " | Mpixels | Qwen2-VL tokens | GPT-4o tokens | Idefics3 tokens |",
            "|---|" + "---|" * (len(QUALITIES) + 4),
        ]
        for side in MAX_SIDES:
            cells = [f"{table[f'{side}/{q}']['bytes'] / 1000:.1f}" for q in QUALITIES]
            row = table[f"{side}/90"]
            lines.append(
                f"| {side} | " + " | ".join(cells) + f" | {row['pixels'] / 1e6:.2f} | {row['qwen2_vl']:.0f} | "
                f"{row['gpt4o_high']:.0f} | {row['idefics3']:.0f} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

"""The API's peak memory while it decodes hostile or heavy uploads (issue 14, row 9).

    python bench/decode_memory.py                  # 6 concurrent AVIs of 300 frames of 640x480, the zero bomb
    python bench/decode_memory.py --frames 600 --clients 6

Starts, on loopback only, an embedded Redis and `alva serve` (no workers: only the API's decoding
is measured), and reads the API process's peak resident memory (VmHWM in /proc) before and after:

- `avi`: N clients post at once an MJPEG AVI of F frames of 640x480 (the issue's "6 concurrent
  5 MB AVI uploads"); printed: the answers (202, or 503 beyond ALVA_MAX_DECODE_PIXELS) and the
  growth of the peak;
- `bomb`: the 783 kB `.npz` of 805 MB of zero frames with no instruction (the answer is a 422
  for the instruction; the old intake loaded the frames first, 1.1 GB).

Writes bench/results/decode_memory.json (or --out). Stops everything it started.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from alva.testing import action_names, start_stack
from alva.testing.trajectories import zero_bomb

ROOT = Path(__file__).resolve().parent.parent


def peak_rss(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM")


def avi(num_frames: int) -> bytes:
    """An MJPEG AVI of moving squares on a gradient, 640x480."""
    with tempfile.TemporaryDirectory() as folder:
        path = f"{folder}/v.avi"
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
        frame = np.zeros((480, 640, 3), np.uint8)
        frame[..., 0] = np.linspace(0, 200, 640, dtype=np.uint8)[None, :]
        for t in range(num_frames):
            f = frame.copy()
            y, x = (t * 7) % 400, (t * 11) % 560
            f[y : y + 80, x : x + 80] = (0, 255, 255)
            writer.write(f)
        writer.release()
        return open(path, "rb").read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--clients", type=int, default=6)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "decode_memory.json")
    args = parser.parse_args()
    stack = start_stack(workers=0)  # the API alone, on an embedded Redis of its own
    try:
        url = stack.url
        api = stack.supervisor.children[0][1]
        blob = avi(args.frames)
        results: dict = {"avi": {"clients": args.clients, "frames": args.frames, "size": "640x480", "bytes": len(blob)}}
        before = peak_rss(api.pid)
        codes: list[int] = []

        def post():
            with httpx.Client(base_url=url, timeout=300) as c:
                r = c.post(
                    "/assess",
                    files={"video": ("v.avi", blob, "video/x-msvideo")},
                    data={"instruction": "go", "actions": json.dumps(action_names(args.frames - 1))},
                )
                codes.append(r.status_code)

        began = time.monotonic()
        threads = [threading.Thread(target=post) for _ in range(args.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        results["avi"] |= {
            "answers": sorted(codes),
            "wall_s": round(time.monotonic() - began, 1),
            "api_peak_rss_mb_before": round(before / 2**20),
            "api_peak_rss_mb_after": round(peak_rss(api.pid) / 2**20),
        }
        bomb = zero_bomb()
        before = peak_rss(api.pid)
        r = httpx.post(url + "/assess", files={"trajectory": ("t.npz", bomb)}, timeout=300)
        results["bomb"] = {
            "bytes": len(bomb),
            "answer": r.status_code,
            "detail": r.json()["detail"][:80],
            "api_peak_rss_mb_before": round(before / 2**20),
            "api_peak_rss_mb_after": round(peak_rss(api.pid) / 2**20),
        }
    finally:
        stack.stop()
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

"""Per-component timings of seetrek_torch on this machine: features, matching, markers, plots.

    python benchmarks/bench_components.py [--threads 1] [--repeats 7]

Prints median milliseconds per call, and the CPU with the kernels chosen for it. Inputs are frames of the
embedded sample video. Matching is timed with both descriptor-product dtypes; the library uses the one
``seetrek_torch.runtime.cpu.matcher_dtype`` picks for this CPU.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import json

import torch

from seetrek_torch.runtime.cpu import machine_record
from seetrek_torch.video.grey import grey_frames
from seetrek_torch.encoding.colors import trajectory_colors
from seetrek_torch.encoding.markers import draw_markers
from seetrek_torch.geometry.features import BinaryFeatures
from seetrek_torch.geometry.matching import match_features
from seetrek_torch.encoding.plots import render_bev, render_trajectory_3d
from seetrek_torch.video import open_video

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "room.mp4"


def median_ms(function, repeats: int) -> float:
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    with open_video(SAMPLE) as source:
        frames = source.read(list(range(0, 64, 8)))
    rows = []
    for size, keypoints in (((480, 640), 1000), ((360, 480), 700)):
        features = BinaryFeatures(max_keypoints=keypoints)
        with torch.inference_mode():
            grey = grey_frames(frames, size)
            batch = median_ms(lambda: features(grey), args.repeats) / len(frames)
            found = features(grey)
            for dtype in (torch.float32, torch.bfloat16):
                match = median_ms(lambda: match_features(found["descriptors"][0], found["descriptors"][1], 0.95, 0.25,
                                                         dtype=dtype), args.repeats)
                rows.append((f"matching {keypoints} x {keypoints}, {str(dtype).removeprefix('torch.')}", match))
        rows.insert(-2, (f"features {size[1]}x{size[0]}, {keypoints} kp (per frame, batch 8)", batch))
    positions = torch.cumsum(torch.randn(900, 3, generator=torch.Generator().manual_seed(0)) * 0.05, 0)
    chosen = torch.linspace(0, 899, 8).long()
    numbers = list(range(0, 3600, 4))
    rows.append(("markers on 8 keyframes 640x480", median_ms(lambda: draw_markers(frames, chosen.tolist(), trajectory_colors(chosen, 900)), args.repeats)))
    rows.append(("BEV + 3D plots, 900 points, 640x480", median_ms(
        lambda: (render_bev(positions, numbers, chosen, (480, 640)), render_trajectory_3d(positions, numbers, chosen, (480, 640))),
        args.repeats)))
    print(f"machine: {json.dumps(machine_record())}")
    print(f"torch threads: {torch.get_num_threads()}")
    for name, ms in rows:
        print(f"{name:55s} {ms:8.2f} ms")


if __name__ == "__main__":
    main()

"""DataLoader throughput of SeeTrekCollator: videos per minute with 0, 1 and 2 workers, cold and cached.

Run from the repository root with the venv's python::

    python benchmarks/bench_dataloader.py [--video PATH] [--videos N] [--workers 0 1 2] [--questions Q]
                                          [--json PATH]

Every item is a copy of ``--video`` (default the 20-second 640x480 sample ``examples/data/room.mp4``)
under its own name, one item per batch, no processor (the See&Trek work only). ``cold`` analyses every
video (detection and odometry over every 4th frame, then selection, markers, plots); ``cached`` asks
``--questions`` questions per video with the analyses already in an AnalysisCache, as an evaluation over
VSI-Bench's ~17 questions per video does after the first. The collator gives each worker its share of
the cores for onnxruntime; torch keeps one thread per worker. Numbers on a shared machine are indicative.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from seetrek_torch import SeeTrek, SeeTrekCollator
from seetrek_torch.runtime.cpu import machine_record

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "examples" / "data" / "room.mp4"


def _items(videos: list[Path], questions: int) -> list[dict]:
    return [{"video": str(v), "question": f"Question {q} about {v.stem}?"} for v in videos for q in range(questions)]


def _run(seetrek: SeeTrek, items: list[dict], workers: int, cache_dir: Path | None) -> float:
    """Seconds to collate every item through a DataLoader with ``workers`` workers."""
    collate = SeeTrekCollator(seetrek, cache_dir=cache_dir)
    loader = DataLoader(items, batch_size=1, num_workers=workers, collate_fn=collate)
    start = time.perf_counter()
    count = sum(len(batch) for batch in loader)
    assert count == len(items), f"{count} of {len(items)} items came back"
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--video", type=Path, default=SAMPLE)
    parser.add_argument("--videos", type=int, default=4, help="distinct video files (copies of --video)")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--questions", type=int, default=4, help="questions per video in the cached run")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    seetrek = SeeTrek()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        videos = []
        for i in range(args.videos):
            videos.append(Path(folder) / f"video_{i}{args.video.suffix}")
            shutil.copy(args.video, videos[-1])
        # renamed copies share one content hash, so the cached run needs one warm-up analysis
        cache_dir = Path(folder) / "cache"
        _run(seetrek, _items(videos[:1], 1), 0, cache_dir)
        for workers in args.workers:
            cold = _run(seetrek, _items(videos, 1), workers, None)
            cached = _run(seetrek, _items(videos, args.questions), workers, cache_dir)
            rows.append({"workers": workers, "cold_s": cold, "cold_videos_per_min": 60 * len(videos) / cold,
                         "cached_s": cached, "cached_questions_per_min": 60 * len(videos) * args.questions / cached})
            print(f"workers={workers}: cold {rows[-1]['cold_videos_per_min']:.1f} videos/min, "
                  f"cached {rows[-1]['cached_questions_per_min']:.1f} questions/min", flush=True)

    print(f"\n{args.videos} x {args.video.name}, {os.cpu_count()} cores, torch {torch.__version__}")
    print("| workers | cold: videos/min | cached: questions/min |")
    print("|---|---|---|")
    for row in rows:
        print(f"| {row['workers']} | {row['cold_videos_per_min']:.1f} | {row['cached_questions_per_min']:.1f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        settings = {"video": os.path.relpath(args.video, ROOT), "videos": args.videos, "questions": args.questions,
                    "cores": os.cpu_count(), "torch": torch.__version__, "python": platform.python_version()}
        args.json.write_text(json.dumps({"settings": settings, "machine_record": machine_record(), "rows": rows},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()

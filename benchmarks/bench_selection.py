"""How much Balanced-TopK's keyframes move when the detections change (issue 4's keyframe agreement).

    python benchmarks/bench_selection.py [--sizes 640,480,416,320] [--minutes 2] [--json PATH] [--smoke]

Runs our detector at each input size on every 4th frame of the rendered walk that ``bench_pipeline.py`` times
(cached, the same render), one pass over the video with one single-threaded session per size. For every size,
and for the sampling intervals 4 (the paper) and 8 (the fast profile), it selects K = 8 keyframes with our
Balanced-TopK and matches them with those of the detector at 640 on every 4th frame (the paper's settings, whose
class sets equal Ultralytics' on every frame in ``bench_pipeline.py``), within +-4 and within +-N source frames.
It also runs the authors' selection rule (the library's ``selection.authors_balanced_topk``, ``selection="authors"``:
detections counted twice, not classes) on the detections at 640, to show what the rules alone change.

Prints one table and writes the keyframes, class sets and timings to ``--json`` (default
``benchmarks/results/selection.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import torch

from bench_pipeline import SMOKE_SECONDS, SMOKE_SIZE, keyframe_agreement, walk_sequence

HERE = Path(__file__).resolve().parent
DEFAULT_JSON = HERE / "results" / "selection.json"
BASE_SIZE, INTERVALS, KEYFRAMES = 640, (4, 8), 8


def render_walk(minutes: float, size: tuple[int, int], cache: Path | None) -> str:
    """The cached render of the walk ``bench_pipeline.py`` times by default (rendered once if missing)."""
    from sequences import cache_dir, render

    walk = walk_sequence(minutes * 60)
    rendered, _ = render(walk, walk.num_frames, size, root=cache or cache_dir())
    return str(rendered.video)


def detect_all(video: str, sizes: list[int]) -> dict[str, Any]:
    """Every 4th frame's detected class names (one per detection) at each detector size, and the ms per frame."""
    from seetrek_torch import SeeTrekConfig
    from seetrek_torch.semantics.detector import Detector
    from seetrek_torch.video import open_video

    config = SeeTrekConfig()
    detectors = {size: Detector(config.detector, size=size, confidence=config.confidence, iou=config.iou, threads=1)
                 for size in sizes}
    names: dict[int, list[list[str]]] = {size: [] for size in sizes}
    seconds = dict.fromkeys(sizes, 0.0)
    frames: list[int] = []
    with torch.inference_mode(), open_video(video) as source:
        for indices, chunk in source.iter_sampled(min(INTERVALS), config.chunk_size):
            frames += indices.tolist()
            for size, detector in detectors.items():
                began = time.perf_counter()
                found = detector.detect(chunk)
                seconds[size] += time.perf_counter() - began
                names[size] += [[detector.class_name(c) for c in one.classes.tolist()] for one in found]
    return {"frames": frames, "names": names, "ms_per_frame": {s: 1000 * seconds[s] / len(frames) for s in sizes}}


def balanced(frames: list[int], names: list[list[str]], interval: int) -> list[int]:
    """Our Balanced-TopK over the frames that are multiples of ``interval``, as source frame numbers."""
    from seetrek_torch.semantics.selection import balanced_topk

    kept = [i for i, frame in enumerate(frames) if frame % interval == 0]
    chosen = balanced_topk([frozenset(names[i]) for i in kept], KEYFRAMES)
    return [frames[kept[i]] for i in chosen]


def authors(frames: list[int], names: list[list[str]], interval: int) -> list[int]:
    """The authors' rule over the frames that are multiples of ``interval``, as source frame numbers (their
    richest frame twice when they take it twice)."""
    from seetrek_torch.semantics.selection import authors_balanced_topk

    kept = [i for i, frame in enumerate(frames) if frame % interval == 0]
    chosen = authors_balanced_topk([frozenset(names[i]) for i in kept], [len(names[i]) for i in kept], KEYFRAMES)
    return [frames[kept[i]] for i in chosen]


RULES = {"ours": balanced, "authors": authors}
AUTHORS_HEADING = "the authors' rule"


def compare(found: dict[str, Any]) -> dict[str, Any]:
    """Keyframes per size and interval under both rules, each matched with its rule's keyframes at the paper
    settings (the detector at 640 on every 4th frame)."""
    frames, names = found["frames"], found["names"]
    sets = {size: [set(n) for n in per_frame] for size, per_frame in names.items()}
    at = {frame: i for i, frame in enumerate(frames)}

    def covered(keyframes: list[int]) -> set[str]:
        """The classes the detector at 640 finds in the keyframes: what they show an MLLM."""
        return set().union(*(sets[BASE_SIZE][at[frame]] for frame in keyframes))

    def matched(size: int, chosen: list[int], wanted: list[int], interval: int) -> dict[str, Any]:
        """``chosen`` (at ``size``) against ``wanted`` (at 640): frames within +-4 and +-N, classes shown."""
        mine, theirs = covered(chosen), covered(wanted)
        return {"keyframes": chosen, "classes": sorted(mine),
                "classes_jaccard": len(mine & theirs) / max(len(mine | theirs), 1),
                **{f"agreement_pm{tolerance}": keyframe_agreement(
                    chosen, [sorted(sets[size][at[f]]) for f in chosen], wanted,
                    [sorted(sets[BASE_SIZE][at[f]]) for f in wanted], tolerance)
                   for tolerance in sorted({min(INTERVALS), interval})}}

    base = {rule: select(frames, names[BASE_SIZE], min(INTERVALS)) for rule, select in RULES.items()}
    rows = []
    for size in names:
        equal = sum(a == b for a, b in zip(sets[size], sets[BASE_SIZE])) / len(frames)
        for interval in INTERVALS:
            rows.append({"size": size, "interval": interval, "ms_per_frame": found["ms_per_frame"][size],
                         "class_sets_equal_to_base": equal,
                         **{rule: matched(size, select(frames, names[size], interval), base[rule], interval)
                            for rule, select in RULES.items()}})
    return {"base": {"size": BASE_SIZE, "interval": min(INTERVALS), **base}, "rows": rows,
            "authors_against_ours_at_base": matched(BASE_SIZE, base["authors"], base["ours"], min(INTERVALS))}



def table(compared: dict[str, Any]) -> str:
    base = compared["base"]
    lines = [f"base, the detector at {base['size']} on every {base['interval']}th frame: our Balanced-TopK "
             f"{base['ours']}, the authors' rule {base['authors']}",
             "each rule's keyframes matched with its own base's: frames within +-4 and +-N, classes shown",
             f"{'':27}{'ours':-^32}  {AUTHORS_HEADING:-^24}",
             f"{'size':>5} {'N':>2} {'ms/frame':>8} {'sets = base':>11}  {'+-4':>4} {'+-N':>4} {'classes':>7} "
             f"{'J':>4}  {'+-4':>4} {'+-N':>4} {'classes':>7}  our keyframes",
             "-" * 110]

    def cells(found: dict[str, Any], interval: int) -> str:
        within_n = found.get(f"agreement_pm{interval}", found["agreement_pm4"])
        return f"{found['agreement_pm4']['matched']:>2}/8 {within_n['matched']:>2}/8 {len(found['classes']):>7}"

    for row in compared["rows"]:
        ours = row["ours"]
        lines.append(f"{row['size']:>5} {row['interval']:>2} {row['ms_per_frame']:>8.1f} "
                     f"{row['class_sets_equal_to_base']:>10.0%}  {cells(ours, row['interval'])} "
                     f"{ours['classes_jaccard']:>4.2f}  {cells(row['authors'], row['interval'])}  {ours['keyframes']}")
    across = compared["authors_against_ours_at_base"]
    at_base = next(row for row in compared["rows"]
                   if (row["size"], row["interval"]) == (base["size"], base["interval"]))
    lines += [f"\nthe two rules on the same detections at {base['size']}: {across['agreement_pm4']['matched']}/8 "
              f"within +-4; the authors' keyframes show {len(across['classes'])} classes, ours "
              f"{len(at_base['ours']['classes'])} (J {across['classes_jaccard']:.2f})",
              "classes: distinct classes the detector at 640 finds in the 8 keyframes; J: Jaccard index of those "
              "classes with the base's"]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="640,480,416,320", help="detector input sizes, 640 among them")
    parser.add_argument("--minutes", type=float, default=2.0, help="length of the rendered walk (2)")
    parser.add_argument("--cache-dir", type=Path, help="where renders are cached (as bench_pipeline.py)")
    parser.add_argument("--json", type=Path, default=None, help=f"results file (default {DEFAULT_JSON})")
    parser.add_argument("--smoke", action="store_true",
                        help=f"CI mode: {SMOKE_SECONDS:g} s at {SMOKE_SIZE[1]}x{SMOKE_SIZE[0]}, sizes 640 and 320")
    args = parser.parse_args(argv)
    try:
        args.sizes = [int(size) for size in args.sizes.split(",")]
    except ValueError:
        parser.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if BASE_SIZE not in args.sizes or any(size < 32 or size % 32 for size in args.sizes):
        parser.error(f"--sizes must be multiples of 32 and include {BASE_SIZE}, got {args.sizes}")
    args.size = (480, 640)
    if args.smoke:
        args.minutes, args.size, args.sizes = SMOKE_SECONDS / 60, SMOKE_SIZE, [BASE_SIZE, 320]
    if args.json is None:
        args.json = (args.cache_dir or Path(os.environ.get("TMPDIR", "/tmp"))) / "selection-smoke.json" \
            if args.smoke else DEFAULT_JSON
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    video = render_walk(args.minutes, args.size, args.cache_dir)
    found = detect_all(video, args.sizes)
    compared = compare(found)
    print(f"{Path(video).name}: {args.minutes:g} min at {args.size[1]}x{args.size[0]}, {len(found['frames'])} frames "
          f"sampled (every {min(INTERVALS)}th), K = {KEYFRAMES}, one thread per detector")
    print(table(compared))
    from seetrek_torch.runtime.cpu import machine_record

    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"video": video, "minutes": args.minutes, "size": list(args.size),
                                     "sizes": args.sizes, "machine_record": machine_record(), **compared,
                                     "class_sets": {size: [sorted(set(n)) for n in per_frame]
                                                    for size, per_frame in found["names"].items()},
                                     "frames": found["frames"]}))
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

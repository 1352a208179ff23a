"""Odometry benchmark: seetrek_torch against the authors' OpenCV pipeline on rendered rooms with ground truth.

Run from the repository root with the venv's python (needs the ``bench`` extra: evo, OpenCV)::

    python benchmarks/bench_odometry.py [--frames N] [--sequences a,b] [--methods m,n] [--smoke] [--no-reference]
                                        [--jitter N] [--json PATH]

Each sequence (``sequences.py``: two real hand-held TUM RGB-D motions, a smooth walk, a pan, a static
camera, a fast walk) is rendered once to H.264 and cached outside the repository. Every method reads the
compressed video through ``seetrek_torch.video.open_video``, every 4th frame (the paper's N), and is scored
with ``evo`` (``metrics.py``). Methods:

- ``ours``: ``seetrek_torch`` odometry as the pipeline runs it (``analysis.CameraTracker``, the library's
  defaults) with the true intrinsics; then with ``scale="unit"`` (every step of unit length, as the paper),
  and with the focal length 30% too long and 30% too short; with ``--jitter N`` also N times as ``ours
  jitter k``, its grey frames with seeded noise a quarter of a grey level wide, and the spread of the
  ATE over those runs is printed: the poses of a monocular odometry can move far for inputs that differ
  by less than rounding;
- ``reference``: the authors' pipeline (``reference_vo.py``) with the true intrinsics and with the KITTI
  intrinsics their tooling uses for every video. Scored both as they plot it (``cur_t`` the camera centre)
  and inverted; per sequence the reading that wins most of ATE/spread, RPE rotation and direction medians
  is reported (the other is in the JSON).

ms/frame is per sampled frame, odometry only; decoding (with the grey frames) is timed separately. Numbers
on a shared machine are indicative.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import evo
import numpy as np
import torch

from seetrek_torch import PROFILES, SeeTrekConfig
from seetrek_torch.analysis import CameraTracker
from seetrek_torch.grey import odometry_size
from seetrek_torch.synthetic import read_tum_trajectory
from seetrek_torch.video import open_video

from metrics import poses_from, score
from reference_vo import KITTI_INTRINSICS, reference_odometry
from sequences import FPS, SEQUENCES, SMOKE_FRAMES, SMOKE_SEQUENCES, SMOKE_SIZE, cache_dir, render

DEFAULT_JSON = Path(__file__).resolve().parent / "results" / "odometry.json"
CONFIG = SeeTrekConfig()  # the library's defaults, the paper's N = 4


class TimedScan:
    """Every ``interval``-th frame of a video in chunks, with the time spent decoding them."""

    def __init__(self, video: Path, config: SeeTrekConfig) -> None:
        self.video, self.config, self.decode_s = video, config, 0.0

    def chunks(self) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """(indices, RGB, grey at the odometry size), as the analysis reads them."""
        with open_video(self.video, reader=self.config.reader) as source:
            grey_size = odometry_size(source.info.height, source.info.width, self.config.odometry_width)
            yield from self._timed(source.iter_sampled_with_grey(self.config.interval, grey_size, self.config.chunk_size))

    def frames(self) -> Iterator[tuple[int, torch.Tensor]]:
        """(index, RGB) of each sampled frame."""
        with open_video(self.video, reader=self.config.reader) as source:
            for indices, frames in self._timed(source.iter_sampled(self.config.interval, self.config.chunk_size)):
                yield from zip(indices.tolist(), frames, strict=True)

    def _timed(self, scan: Iterator) -> Iterator:
        """The chunks of ``scan``, the time spent producing them added to ``decode_s``."""
        while True:
            start = time.perf_counter()
            chunk = next(scan, None)
            self.decode_s += time.perf_counter() - start
            if chunk is None:
                return
            yield chunk


def run_ours(video: Path, config: SeeTrekConfig, jitter_seed: int | None = None) -> dict[str, Any]:
    """seetrek_torch's odometry over the video: the pipeline's own :class:`CameraTracker`, chunk by chunk.

    ``jitter_seed``: first add seeded uniform noise of width ``JITTER`` to the grey frames (a quarter of a grey
    level), to see how far the poses move for inputs that differ by less than rounding.
    """
    scan = TimedScan(video, config)
    indices, tracker, compute_s = [], None, 0.0
    noise = None if jitter_seed is None else torch.Generator().manual_seed(jitter_seed)
    with torch.inference_mode():
        for chunk_indices, frames, grey in scan.chunks():
            if noise is not None:
                grey = grey + (torch.rand(grey.shape, generator=noise) - 0.5) * JITTER
            start = time.perf_counter()
            if tracker is None:
                tracker = CameraTracker(config, *frames.shape[-2:])
            tracker.update(grey)
            compute_s += time.perf_counter() - start
            indices.extend(chunk_indices.tolist())
    rotations, centers, status = tracker.poses()
    counts = np.bincount(status.long().numpy(), minlength=4)
    return {"indices": indices, "poses": poses_from(rotations.double().numpy(), centers.double().numpy()),
            "sampled": len(indices), "compute_s": compute_s, "decode_s": scan.decode_s, "dropped": None,
            "status_counts": {"essential": int(counts[0]), "rotation_only": int(counts[1]), "held": int(counts[2])}}


def run_reference(video: Path, intrinsics: np.ndarray, config: SeeTrekConfig) -> dict[str, Any]:
    """The authors' pipeline over the video; both readings of its poses."""
    scan = TimedScan(video, config)
    track = reference_odometry(scan.frames(), intrinsics)
    rotations, positions = np.stack(track.rotations), np.stack(track.positions)
    as_plotted = poses_from(rotations, positions)
    return {"indices": track.frame_indices, "poses": as_plotted, "inverse": np.linalg.inv(as_plotted),
            "sampled": track.sampled, "compute_s": track.compute_s, "decode_s": scan.decode_s,
            "dropped": track.error, "skipped_frames": track.sampled - len(track.frame_indices)}


HEADLINE = ("ate_over_spread", "rpe_rot_median_deg", "dir_median_deg")


def _better(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether scores ``a`` beat ``b`` on most of the headline medians that both have (ties: on ATE).

    ATE alone would pick a reading that is as bad as the other on ATE but far worse per step.
    """
    keys = [key for key in HEADLINE if a.get(key) is not None and b.get(key) is not None]
    wins = sum(a[key] < b[key] for key in keys)
    if 2 * wins != len(keys):
        return 2 * wins > len(keys)
    return bool(keys) and a[keys[0]] < b[keys[0]]


def evaluate(run: dict[str, Any], gt_all: np.ndarray, degenerate: bool) -> dict[str, Any]:
    """Scores of one run; for the reference, of its better reading."""
    indices = np.asarray(run["indices"])
    gt, stamps = gt_all[indices], indices / FPS
    row = {key: run[key] for key in ("sampled", "dropped", "status_counts", "skipped_frames") if key in run}
    row["ms_per_frame"] = 1000 * run["compute_s"] / max(run["sampled"], 1)
    row["decode_ms_per_frame"] = 1000 * run["decode_s"] / max(run["sampled"], 1)
    if run["dropped"]:
        return row
    scores, row["reading"] = score(gt, run["poses"], stamps, degenerate), "as plotted"
    if "inverse" in run:
        readings = {"as plotted": scores, "inverse": score(gt, run["inverse"], stamps, degenerate)}
        row["reading"] = "inverse" if _better(readings["inverse"], scores) else "as plotted"
        other = "as plotted" if row["reading"] == "inverse" else "inverse"
        scores, row["other_reading"] = readings[row["reading"]], {"reading": other, **readings[other]}
    return {**row, **scores}


def _ours(intrinsics: torch.Tensor, focal_factor: float = 1.0, **overrides: Any) -> SeeTrekConfig:
    """The paper's settings with the given intrinsics, focal length scaled by ``focal_factor``."""
    k = intrinsics.clone()
    k[0, 0] *= focal_factor
    k[1, 1] *= focal_factor
    return CONFIG.replace(intrinsics=k.tolist(), **overrides)


def methods(intrinsics: torch.Tensor, jitter: int = 0) -> list[tuple[str, Any]]:
    """(name, runner of a video) of every method; ``jitter`` runs of ``ours`` on jittered grey frames."""
    jittered = [(f"ours jitter {seed}", lambda video, seed=seed: run_ours(video, _ours(intrinsics), seed))
                for seed in range(1, jitter + 1)]
    return [
        ("ours", lambda video: run_ours(video, _ours(intrinsics))),
        *jittered,
        ("ours unit-scale", lambda video: run_ours(video, _ours(intrinsics, scale="unit"))),
        ("ours fast profile", lambda video: run_ours(video, _ours(intrinsics, **PROFILES["fast"]))),
        ("ours f+30%", lambda video: run_ours(video, _ours(intrinsics, 1.3))),
        ("ours f-30%", lambda video: run_ours(video, _ours(intrinsics, 0.7))),
        ("reference", lambda video: run_reference(video, intrinsics.numpy(), CONFIG)),
        ("reference KITTI-K", lambda video: run_reference(video, KITTI_INTRINSICS, CONFIG)),
    ]


METHODS = tuple(name for name, _ in methods(torch.eye(3)))
JITTER = 0.001  # width of the grey frames' noise in the jittered runs, in [0, 1] grey units


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _percent(share: float | None) -> float | None:
    return None if share is None else 100 * share


def _still_zero(row: dict[str, Any]) -> str:
    """Steps without a direction score: ground truth still / estimate zero while the camera moved."""
    return "-" if row.get("gt_still_steps") is None else f"{row['gt_still_steps']}/{row['est_zero_steps']}"


COLUMNS = (
    ("sequence", 13, lambda r: r["sequence"]),
    ("method", 18, lambda r: r["method"]),
    ("steps", 5, lambda r: _fmt(r.get("steps"), "d")),
    ("ATE", 6, lambda r: _fmt(r.get("ate_rmse"), ".3f")),
    ("ATE/sprd", 8, lambda r: _fmt(r.get("ate_over_spread"), ".3f")),
    ("RPEr med", 8, lambda r: _fmt(r.get("rpe_rot_median_deg"), ".3f")),
    ("RPEr p90", 8, lambda r: _fmt(r.get("rpe_rot_p90_deg"), ".3f")),
    (">5deg%", 6, lambda r: _fmt(_percent(r.get("rot_over_5deg_share")), ".1f")),
    ("dir med", 7, lambda r: _fmt(r.get("dir_median_deg"), ".1f")),
    ("dir p90", 7, lambda r: _fmt(r.get("dir_p90_deg"), ".1f")),
    ("still/0", 7, _still_zero),
    ("path", 6, lambda r: _fmt(r.get("path_length"), ".1f")),
    ("NaN", 3, lambda r: _fmt(r.get("nan_poses"), "d")),
    ("ms/fr", 6, lambda r: _fmt(r.get("ms_per_frame"), ".1f")),
    ("dec ms", 6, lambda r: _fmt(r.get("decode_ms_per_frame"), ".1f")),
    ("note", 0, lambda r: _note(r)),
)


def _note(row: dict[str, Any]) -> str:
    if row.get("dropped"):
        # OpenCV's messages start with its source path; the assertion at the end is the news
        return f"DROPPED, threw: {row['dropped'].rsplit(' error: ', 1)[-1][:120]}"
    notes = []
    if row.get("reading") == "inverse":
        notes.append("inverse reading")
    if row.get("skipped_frames"):
        notes.append(f"{row['skipped_frames']} frames skipped")
    if "status_counts" in row:
        counts = row["status_counts"]
        notes.append(f"E/R/H {counts['essential']}/{counts['rotation_only']}/{counts['held']}")
    return ", ".join(notes)


def table(rows: list[dict[str, Any]]) -> str:
    """The results as a fixed-width text table."""
    lines = ["  ".join(name.ljust(width) if width else name for name, width, _ in COLUMNS)]
    for row in rows:
        lines.append("  ".join(cell(row).ljust(width) if width else cell(row) for _, width, cell in COLUMNS))
    return "\n".join(line.rstrip() for line in lines)


def _check(ok: bool) -> str:
    return "ok" if ok else "MISS"


def _ratio(ours: dict[str, Any], ref: dict[str, Any] | None, key: str, bound: float) -> str:
    """`` = 0.42x ref (ok <= 0.5x)``, or nothing without a reference value."""
    if ref is None or ours.get(key) is None or not ref.get(key):
        return ""
    return f" = {ours[key] / ref[key]:.2f}x ref ({_check(ours[key] <= bound * ref[key])} <= {bound}x)"


def reach(rows: list[dict[str, Any]], sequences: dict[str, Any]) -> list[str]:
    """Issue 3's targets for ``ours`` against ``reference`` (both with the true intrinsics), per sequence."""
    by_key = {(r["sequence"], r["method"]): r for r in rows}
    lines = []
    for name, info in sequences.items():
        ours, ref = by_key.get((name, "ours")), by_key.get((name, "reference"))
        if not ours:
            continue
        if ref is not None and ref.get("dropped"):
            ref = None
        parts = []
        if info["degenerate"]:
            parts.append(f"path {ours['path_length']:.2f} ({_check(ours['path_length'] < 1.0)} ~0)")
            if ref is not None:
                parts.append(f"reference path {ref['path_length']:.0f}")
        else:
            rpe, p90 = ours["rpe_rot_median_deg"], ours["rpe_rot_p90_deg"]
            parts.append(f"RPE med {rpe:.3f} ({_check(rpe < 0.3)} < 0.3){_ratio(ours, ref, 'rpe_rot_median_deg', 0.5)}")
            parts.append(f"RPE p90 {p90:.2f} ({_check(p90 < 1.0)} < 1)")
            if ours.get("dir_median_deg") is not None:
                parts.append(f"dir med {ours['dir_median_deg']:.1f}{_ratio(ours, ref, 'dir_median_deg', 0.5)}")
                parts.append(f"dir p90 {ours['dir_p90_deg']:.0f} ({_check(ours['dir_p90_deg'] < 60)} < 60)")
            if ours.get("ate_over_spread") is not None:
                parts.append(f"ATE/spread {ours['ate_over_spread']:.3f}{_ratio(ours, ref, 'ate_over_spread', 0.5)}")
        parts.append(f"NaN {ours['nan_poses']} ({_check(ours['nan_poses'] == 0)})")
        parts.append(f"{ours['ms_per_frame']:.0f} ms/frame ({_check(ours['ms_per_frame'] <= 15)} <= 15)")
        lines.append(f"  {name}: " + "; ".join(parts))
    return lines


def spread(rows: list[dict[str, Any]]) -> list[str]:
    """Per sequence, the median and range of ATE/spread over ``ours`` and its jittered runs, and how many
    of them lose the step directions (p90 >= 60 degrees)."""
    lines = []
    for name in dict.fromkeys(row["sequence"] for row in rows):
        runs = [r for r in rows if r["sequence"] == name and (r["method"] == "ours" or r["method"].startswith("ours jitter"))]
        ates = sorted(r["ate_over_spread"] for r in runs if r.get("ate_over_spread") is not None)
        if not ates:
            continue
        lost = sum(r.get("dir_p90_deg") is not None and r["dir_p90_deg"] >= 60 for r in runs)
        lines.append(f"  {name}: ATE/spread median {np.median(ates):.3f} ({ates[0]:.3f}-{ates[-1]:.3f}) over "
                     f"{len(ates)} runs; directions lost (p90 >= 60 deg) in {lost}")
    return lines


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, help="limit every sequence to its first N frames")
    parser.add_argument("--sequences", help=f"comma-separated subset of {','.join(SEQUENCES)}")
    smoke = f"{', '.join(SMOKE_SEQUENCES)} at {SMOKE_FRAMES} frames, {SMOKE_SIZE[1]}x{SMOKE_SIZE[0]}"
    parser.add_argument("--smoke", action="store_true", help=f"CI mode: {smoke}")
    parser.add_argument("--no-reference", action="store_true", help="skip the authors' OpenCV pipeline")
    parser.add_argument("--methods", help="comma-separated subset of " + ",".join(METHODS).replace("%", "%%"))
    parser.add_argument("--threads", type=int,
                        help="torch and OpenCV threads (default: theirs, every core); 1 keeps timings stable on a "
                             "busy machine, where spinning thread pools lose most of their time")
    parser.add_argument("--json", type=Path, help=f"results file (default {DEFAULT_JSON}; smoke: in the cache)")
    parser.add_argument("--jitter", type=int, default=0,
                        help=f"also run ours N times on grey frames with seeded noise of width {JITTER}, and print "
                             "the spread of the results (default 0)")
    args = parser.parse_args(argv)
    names = args.sequences.split(",") if args.sequences else list(SMOKE_SEQUENCES if args.smoke else SEQUENCES)
    unknown = [name for name in names if name not in SEQUENCES]
    if unknown:
        parser.error(f"unknown sequence(s) {unknown}; known: {', '.join(SEQUENCES)}")
    if args.frames is not None and args.frames < 2:
        parser.error("--frames must be >= 2")
    if args.jitter < 0:
        parser.error("--jitter must be >= 0")
    chosen = args.methods.split(",") if args.methods else list(METHODS)
    unknown = [name for name in chosen if name not in METHODS]
    if unknown:
        parser.error(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    args.names = names
    args.chosen = [name for name in chosen if not (args.no_reference and name.startswith("reference"))]
    if args.smoke:
        args.frames = min(args.frames or SMOKE_FRAMES, SMOKE_FRAMES)
    args.size = SMOKE_SIZE if args.smoke else (480, 640)
    if args.json is None:
        args.json = cache_dir() / "odometry-smoke.json" if args.smoke else DEFAULT_JSON
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    started = time.perf_counter()
    rows, sequences = [], {}
    for name in args.names:
        sequence = SEQUENCES[name]
        render_start = time.perf_counter()
        rendered, cached = render(sequence, args.frames, args.size)
        render_s = time.perf_counter() - render_start
        _, gt_rotations, gt_centers = read_tum_trajectory(rendered.groundtruth)
        gt_all = poses_from(gt_rotations.double().numpy(), gt_centers.double().numpy())
        sequences[name] = {"frames": len(gt_all), "size": list(args.size), "video": str(rendered.video),
                           "cached": cached, "render_s": render_s, "degenerate": sequence.degenerate,
                           **{k: v for k, v in rendered.meta.items() if k not in ("sequence",)}}
        print(f"{name}: {len(gt_all)} frames {'(cached)' if cached else f'rendered in {render_s:.1f} s'}",
              file=sys.stderr)
        for method, run in methods(rendered.intrinsics, args.jitter):
            if method not in args.chosen and not method.startswith("ours jitter"):
                continue
            method_start = time.perf_counter()
            row = {"sequence": name, "method": method, **evaluate(run(rendered.video), gt_all, sequence.degenerate)}
            row["wall_s"] = time.perf_counter() - method_start
            rows.append(row)
            print(f"  {method}: {row['wall_s']:.1f} s", file=sys.stderr)
    total_s = time.perf_counter() - started
    print(table(rows))
    lines = reach(rows, sequences)
    if lines:
        print("\n".join(["", "issue 3 targets, ours and reference with the true intrinsics:", *lines]))
    if args.jitter:
        print("\n".join(["", f"spread of ours over the plain run and {args.jitter} jittered ones:", *spread(rows)]))
    print(f"\ntotal {total_s:.0f} s")
    results = {
        "settings": {"interval": CONFIG.interval, "fps": FPS, "size": list(args.size), "frames": args.frames,
                     "smoke": args.smoke, "methods": args.chosen, "jitter": args.jitter, "jitter_width": JITTER},
        "environment": {"python": platform.python_version(), "torch": torch.__version__, "opencv": cv2.__version__,
                        "evo": evo.__version__, "torch_threads": torch.get_num_threads(),
                        "opencv_threads": cv2.getNumThreads(), "machine": platform.machine()},
        "total_s": total_s,
        "sequences": sequences,
        "results": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

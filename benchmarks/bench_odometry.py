"""Odometry benchmark: seetrek_torch against the authors' OpenCV pipeline on rendered rooms with ground truth.

Run from the repository root with the venv's python (needs the ``bench`` extra: evo, OpenCV)::

    python benchmarks/bench_odometry.py [--frames N] [--sequences a,b] [--methods m,n] [--smoke] [--no-reference]
                                        [--jitter N] [--json PATH]
    python benchmarks/bench_odometry.py --real [--clips a,b] [--frames N] [--smoke] [--threads 1]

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

``--real`` runs instead on real camera clips (``real_clips.py``: files of pinned Debian packages, sha256
checked), which have no ground truth, with two tests that need none: a static camera with people or
objects moving in view must stay put (rotation drift, translated steps), and a moving camera's clip run
forwards and reversed must give the same path up to a similarity (Sim(3) residual over the forward path's
spread). Ours against the authors' pipeline as they run it (an OpenCV exception drops the video) and with
such a frame skipped instead. Writes ``results/odometry-real.json`` and the printed report beside it
(``.txt``).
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
from seetrek_torch.pipeline.analysis import CameraTracker
from seetrek_torch.runtime.cpu import machine_record
from seetrek_torch.video.grey import odometry_size
from seetrek_torch.geometry.intrinsics import default_intrinsics
from seetrek_torch.testing import read_tum_trajectory
from seetrek_torch.video import open_video

import real_clips
from run_record import source_state
from metrics import EST_ZERO, poses_from, score
from reference_vo import KITTI_INTRINSICS, ReferenceOdometry, ReferenceTrack, _grey, reference_odometry
from sequences import FPS, SEQUENCES, SMOKE_FRAMES, SMOKE_SEQUENCES, SMOKE_SIZE, cache_dir, render

DEFAULT_JSON = Path(__file__).resolve().parent / "results" / "odometry.json"
DEFAULT_REAL_JSON = DEFAULT_JSON.with_name("odometry-real.json")
CONFIG = SeeTrekConfig()  # the library's defaults, the paper's N = 4


class TimedScan:
    """Every ``interval``-th frame of a video in chunks, with the time spent decoding them."""

    def __init__(self, video: Path | torch.Tensor, config: SeeTrekConfig) -> None:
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


def run_ours(video: Path | torch.Tensor, config: SeeTrekConfig, jitter_seed: int | None = None) -> dict[str, Any]:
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


def reference_skipping_throws(frames: Iterator[tuple[int, torch.Tensor]],
                               intrinsics: np.ndarray) -> tuple[ReferenceTrack, list[int]]:
    """The authors' odometry, a frame on which OpenCV throws skipped like one without an essential matrix
    (not theirs: their ``try/except`` drops the whole video). Returns the track and the frames that threw."""
    odometry, threw = ReferenceOdometry(intrinsics), []
    for index, frame in frames:
        start = time.perf_counter()
        try:
            odometry.update(index, _grey(frame))
        except cv2.error:
            threw.append(index)
        odometry.track.compute_s += time.perf_counter() - start
    return odometry.track, threw


def run_reference(video: Path | torch.Tensor, intrinsics: np.ndarray, config: SeeTrekConfig,
                  skip_throws: bool = False) -> dict[str, Any]:
    """The authors' pipeline over the video; both readings of its poses. ``skip_throws``: see
    :func:`reference_skipping_throws` (the frames that threw are in ``threw``)."""
    scan = TimedScan(video, config)
    threw = None
    if skip_throws:
        track, threw = reference_skipping_throws(scan.frames(), intrinsics)
    else:
        track = reference_odometry(scan.frames(), intrinsics)
    rotations, positions = np.stack(track.rotations), np.stack(track.positions)
    as_plotted = poses_from(rotations, positions)
    run = {"indices": track.frame_indices, "poses": as_plotted, "inverse": np.linalg.inv(as_plotted),
           "sampled": track.sampled, "compute_s": track.compute_s, "decode_s": scan.decode_s,
           "dropped": track.error, "skipped_frames": track.sampled - len(track.frame_indices)}
    if threw is not None:
        run["threw"] = threw
    return run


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


def rendered_report(results: dict[str, Any]) -> str:
    """The printed (and saved) report of the rendered sequences: the table, issue 3's targets, the spread."""
    rows = results["results"]
    lines = [run_line("rendered sequences", results), table(rows)]
    targets = reach(rows, results["sequences"])
    if targets:
        lines += ["", "issue 3 targets, ours and reference with the true intrinsics:", *targets]
    if results["settings"]["jitter"]:
        lines += ["", f"spread of ours over the plain run and {results['settings']['jitter']} jittered ones:",
                  *spread(rows)]
    lines.append(f"\ntotal {results['total_s']:.0f} s")
    return "\n".join(lines)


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


# ---- real footage (--real): no ground truth, two tests that need none ---------------------------------------

REAL_METHODS = ("ours", "reference", "reference skip-throw")
REAL_SMOKE_CLIPS = ("vtest", "visp_cube")
REAL_SMOKE_FRAMES = 40
STATIC_DRIFT_DEG = 1.0  # target for ours on a static camera: rotation drift below this, no translated step
REVERSE_RATIO = 0.5  # target for ours: forward/reverse residual at most this share of the reference's


def clip_intrinsics(clip: real_clips.Clip) -> torch.Tensor:
    """The clip's documented camera matrix, else the library's default (60 degree horizontal FOV)."""
    if clip.intrinsics is None:
        return default_intrinsics(*clip.size)
    fx, fy, cx, cy = clip.intrinsics
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def real_runs(frames: torch.Tensor, intrinsics: torch.Tensor, methods: list[str]) -> dict[str, dict[str, Any]]:
    """Each method over the sampled frames (uint8 RGB, every one used: they are sampled already)."""
    runners = {
        "ours": lambda: run_ours(frames, _ours(intrinsics, interval=1)),
        "reference": lambda: run_reference(frames, intrinsics.numpy(), CONFIG.replace(interval=1)),
        "reference skip-throw": lambda: run_reference(frames, intrinsics.numpy(), CONFIG.replace(interval=1), True),
    }
    return {method: runners[method]() for method in methods}


def _rotation_angles_deg(rotations: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Angle of ``reference^T R`` for each ``R`` of ``(N, 3, 3)``."""
    cosine = (np.einsum("ij,nij->n", reference, rotations) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def _run_facts(run: dict[str, Any]) -> dict[str, Any]:
    row = {"sampled": run["sampled"], "dropped": run["dropped"],
           "ms_per_frame": 1000 * run["compute_s"] / max(run["sampled"], 1)}
    for key in ("status_counts", "skipped_frames", "threw"):
        if key in run:
            row[key] = run[key]
    return row


def static_row(run: dict[str, Any], indices: list[int]) -> dict[str, Any]:
    """A static camera: the largest rotation of any pose from the first, and the steps whose centre moved.

    A dropped run (the authors' ``try/except``) has no trajectory: their tool shows nothing for the video.
    """
    row = _run_facts(run)
    if run["dropped"]:
        row["dropped_at_frame"] = indices[run["sampled"] - 1]
        return row
    poses = run["poses"]
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    row.update(poses=len(poses), drift_deg=float(_rotation_angles_deg(poses[:, :3, :3], poses[0, :3, :3]).max()),
               translated_steps=int((steps > EST_ZERO).sum()), path_length=float(steps.sum()))
    return row


def reverse_row(forward: dict[str, Any], backward: dict[str, Any], count: int) -> dict[str, Any]:
    """A clip forwards against the same frames reversed: ``backward``'s trajectory reversed, aligned to
    ``forward``'s by Sim(3) (Umeyama, evo), on the frames that both gave a pose. The residual is ``score``'s
    ATE with the forward run as the truth: its RMS over the RMS distance of the forward centres from their
    mean (the spread of ATE/spread); ``rpe_rot_median_deg`` compares their per-step rotations. For the
    reference, the better of its two readings."""
    row = {"forward": _run_facts(forward), "backward": _run_facts(backward)}
    if forward["dropped"] or backward["dropped"]:
        row["note"] = "dropped: " + (forward["dropped"] or backward["dropped"])
        return row
    ahead = {index: position for position, index in enumerate(forward["indices"])}
    behind = {count - 1 - index: position for position, index in enumerate(backward["indices"])}
    common = sorted(set(ahead) & set(behind))
    row["common_poses"] = len(common)
    readings = ["poses", "inverse"] if "inverse" in forward else ["poses"]
    best = None
    for reading in readings:
        scores = score(forward[reading][[ahead[i] for i in common]], backward[reading][[behind[i] for i in common]],
                       np.asarray(common, dtype=np.float64), degenerate=False)
        scores["reading"] = "as plotted" if reading == "poses" and len(readings) > 1 else (
            "inverse" if reading == "inverse" else None)
        if best is None or (scores["ate_over_spread"] is not None
                            and (best["ate_over_spread"] is None or scores["ate_over_spread"] < best["ate_over_spread"])):
            best = scores
    row.update({key: best[key] for key in ("ate_over_spread", "ate_rmse", "gt_spread", "rpe_rot_median_deg",
                                           "rpe_rot_p90_deg", "ate_note", "reading")})
    return row


def run_real(args: argparse.Namespace) -> dict[str, Any]:
    """Both tests on every chosen clip; the results as the JSON holds them."""
    clips, static, reverse = {}, [], []
    for name in args.clip_names:
        clip = real_clips.CLIPS[name]
        intrinsics = clip_intrinsics(clip)
        clips[name] = {**clip.describe(), "intrinsics_used": intrinsics.tolist()}
        for interval in clip.intervals if clip.test == "reverse" else clip.intervals[:1]:
            if args.smoke and interval != clip.intervals[0]:
                continue
            started = time.perf_counter()
            indices, frames = real_clips.sampled_frames(clip, interval, args.frames)
            decode_s = time.perf_counter() - started
            print(f"{name}: {len(indices)} frames sampled every {interval} ({decode_s:.1f} s)", file=sys.stderr)
            common = {"clip": name, "interval": interval, "samples": len(indices),
                      "source_frames": [indices[0], indices[-1]]}
            if clip.test == "static":
                for method, run in real_runs(frames, intrinsics, args.real_methods).items():
                    static.append({**common, "method": method, **static_row(run, indices)})
            else:
                forward = real_runs(frames, intrinsics, args.real_methods)
                backward = real_runs(frames.flip(0).contiguous(), intrinsics, args.real_methods)
                for method in args.real_methods:
                    reverse.append({**common, "method": method,
                                    **reverse_row(forward[method], backward[method], len(indices))})
            print(f"  {time.perf_counter() - started:.1f} s", file=sys.stderr)
    return {"clips": clips, "static": static, "reverse": reverse}


def _skips(row: dict[str, Any]) -> list[str]:
    """The reference's frames without a pose: those on which OpenCV threw (skipped), and the others."""
    if row.get("dropped"):
        return []
    threw = len(row.get("threw") or ())
    others = (row.get("skipped_frames") or 0) - threw
    return ([f"threw on {threw} frames (skipped)"] if threw else []) + (
        [f"{others} frames without a pose"] if others else [])


def _static_note(row: dict[str, Any]) -> str:
    notes = []
    if row.get("dropped"):
        notes.append(f"DROPPED at frame {row['dropped_at_frame']}, threw: {row['dropped'].rsplit(' error: ', 1)[-1][:60]}")
    notes += _skips(row)
    if "status_counts" in row:
        counts = row["status_counts"]
        notes.append(f"E/R/H {counts['essential']}/{counts['rotation_only']}/{counts['held']}")
    return ", ".join(notes)


STATIC_COLUMNS = (
    ("clip", 13, lambda r: r["clip"]),
    ("method", 20, lambda r: r["method"]),
    ("N", 2, lambda r: str(r["interval"])),
    ("poses", 5, lambda r: _fmt(r.get("poses"), "d")),
    ("drift deg", 9, lambda r: _fmt(r.get("drift_deg"), ".3f")),
    ("translated", 10, lambda r: _fmt(r.get("translated_steps"), "d")),
    ("path", 6, lambda r: _fmt(r.get("path_length"), ".1f")),
    ("ms/fr", 6, lambda r: _fmt(r.get("ms_per_frame"), ".1f")),
    ("note", 0, _static_note),
)


def _reverse_note(row: dict[str, Any]) -> str:
    notes = [row["note"][:100]] if row.get("note") else []
    if row.get("reading") == "inverse":
        notes.append("inverse reading")
    for direction in ("forward", "backward"):
        facts = row[direction]
        notes += [f"{direction}: {note}" for note in _skips(facts)]
        if "status_counts" in facts:
            counts = facts["status_counts"]
            notes.append(f"{direction} E/R/H {counts['essential']}/{counts['rotation_only']}/{counts['held']}")
    if row.get("ate_note") and row.get("ate_over_spread") is None:
        notes.append(row["ate_note"])
    return ", ".join(notes)


REVERSE_COLUMNS = (
    ("clip", 13, lambda r: r["clip"]),
    ("method", 20, lambda r: r["method"]),
    ("N", 2, lambda r: str(r["interval"])),
    ("poses", 5, lambda r: _fmt(r.get("common_poses"), "d")),
    ("resid/sprd", 10, lambda r: _fmt(r.get("ate_over_spread"), ".3f")),
    ("RPEr med", 8, lambda r: _fmt(r.get("rpe_rot_median_deg"), ".3f")),
    ("RPEr p90", 8, lambda r: _fmt(r.get("rpe_rot_p90_deg"), ".3f")),
    ("note", 0, _reverse_note),
)


def _table(columns, rows: list[dict[str, Any]]) -> list[str]:
    lines = ["  ".join(name.ljust(width) if width else name for name, width, _ in columns)]
    for row in rows:
        lines.append("  ".join(cell(row).ljust(width) if width else cell(row) for _, width, cell in columns))
    return [line.rstrip() for line in lines]


def real_targets(results: dict[str, Any]) -> list[str]:
    """The two targets for ours, per clip (and interval)."""
    lines = []
    for row in results["static"]:
        if row["method"] == "ours":
            ok = row["drift_deg"] < STATIC_DRIFT_DEG and row["translated_steps"] == 0
            lines.append(f"  static {row['clip']}: drift {row['drift_deg']:.3f} deg, {row['translated_steps']} "
                         f"translated steps ({_check(ok)}: < {STATIC_DRIFT_DEG:g} deg and none)")
    by_key = {(r["clip"], r["interval"], r["method"]): r for r in results["reverse"]}
    for row in results["reverse"]:
        if row["method"] != "ours":
            continue
        ours = row.get("ate_over_spread")
        against = [(method, by_key.get((row["clip"], row["interval"], method)))
                   for method in ("reference", "reference skip-throw")]
        against = [(method, ref) for method, ref in against if ref and ref.get("ate_over_spread")]
        text = f"  reverse {row['clip']} N={row['interval']}: ours {_fmt(ours, '.3f')}"
        if ours is not None and against:
            method, ref = against[0]
            ratio = ours / ref["ate_over_spread"]
            text += (f" = {ratio:.2f}x {method} {ref['ate_over_spread']:.3f} "
                     f"({_check(ratio <= REVERSE_RATIO)} <= {REVERSE_RATIO}x)")
        else:
            text += " (no reference figure to compare)"
        lines.append(text)
    return lines


def real_report(results: dict[str, Any]) -> str:
    """The printed (and saved) real-footage report."""
    lines = [run_line("real footage (benchmarks/real_clips.py)", results),
             "intrinsics: the clip's documented ones where it has them, else the library's default (60 degree "
             "horizontal FOV), the same for every method"]
    for name, clip in results["clips"].items():
        intrinsics = clip["intrinsics_source"]
        lines.append(f"  {name}: {clip['package']} {clip['version']} /{clip['member']} sha256 {clip['sha256'][:16]}..., "
                     f"{clip['frames']} frames {clip['size'][1]}x{clip['size'][0]} at "
                     f"{_fmt(clip['fps'], '.2f') if clip['fps'] else 'undocumented'} fps, intrinsics: {intrinsics}")
    if results["static"]:
        lines += ["", "static camera, people or objects moving: drift = largest rotation of any pose from the first; "
                      "translated = steps whose centre moved", *_table(STATIC_COLUMNS, results["static"])]
    if results["reverse"]:
        lines += ["", "forwards vs the same frames reversed: Sim(3)-aligned residual RMS / RMS spread of the forward "
                      "centres (poses: frames with a pose in both runs)", *_table(REVERSE_COLUMNS, results["reverse"])]
    targets = real_targets(results)
    if targets:
        lines += ["", "targets for ours:", *targets]
    lines.append(f"\ntotal {results['total_s']:.0f} s")
    return "\n".join(lines)


def environment() -> dict[str, Any]:
    """Versions, threads, the CPU and the kernels chosen for it, as every results file records them."""
    return {"python": platform.python_version(), "torch": torch.__version__, "opencv": cv2.__version__,
            "evo": evo.__version__, "torch_threads": torch.get_num_threads(),
            "opencv_threads": cv2.getNumThreads(), "machine": platform.machine(), "machine_record": machine_record(),
            "source": source_state()}


def run_line(what: str, results: dict[str, Any]) -> str:
    """The report's first line: what ran, the command, the CPU (name, family/model, vector flags), the threads
    and the commit."""
    env = results["environment"]
    cpu, source = env["machine_record"]["cpu"], env["source"]
    numbers = f" family {cpu['family']} model {cpu['model_number']}" if cpu.get("family") is not None else ""
    changed = " with uncommitted changes" if source["uncommitted_changes"] else ""
    return (f"{what} (python benchmarks/bench_odometry.py {' '.join(results['settings']['argv'])}), {cpu['model']}"
            f"{numbers}, flags {' '.join(cpu['flags'])}, {cpu['cores']} cores, torch threads {env['torch_threads']}, "
            f"OpenCV threads {env['opencv_threads']}, commit {source['commit']}{changed}")


def write_results(path: Path, results: dict[str, Any], report: str) -> None:
    """The JSON at ``path`` and the printed report beside it (``.txt``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=1) + "\n")
    path.with_suffix(".txt").write_text(report + "\n")
    print(f"wrote {path} and {path.with_suffix('.txt').name}", file=sys.stderr)


def main_real(args: argparse.Namespace) -> int:
    """``--real``: both tests on the real clips; the report printed and saved beside the JSON."""
    started = time.perf_counter()
    try:
        for name in args.clip_names:
            real_clips.locate(real_clips.CLIPS[name])
    except (real_clips.ClipMissing, real_clips.ClipMismatch) as exc:
        print(f"bench_odometry --real: {exc}", file=sys.stderr)
        return 2
    results = run_real(args)
    results = {"settings": {"argv": args.argv, "real": True, "clips": args.clip_names, "frames": args.frames,
                            "smoke": args.smoke,
                            "methods": args.real_methods, "static_drift_deg": STATIC_DRIFT_DEG,
                            "reverse_ratio": REVERSE_RATIO, "est_zero": EST_ZERO},
               "environment": environment(),
               "total_s": time.perf_counter() - started, **results}
    report = real_report(results)
    print(report)
    write_results(args.json, results, report)
    return 0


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
    parser.add_argument("--json", type=Path,
                        help=f"results file, the report beside it as .txt (default {DEFAULT_JSON.name} or, with "
                             f"--real, {DEFAULT_REAL_JSON.name} in results/ for a full run; a smoke run or one of a "
                             "subset (--sequences, --clips, --methods, --frames, --no-reference) writes to the cache "
                             "instead, so it never replaces a full run's results)")
    parser.add_argument("--jitter", type=int, default=0,
                        help=f"also run ours N times on grey frames with seeded noise of width {JITTER}, and print "
                             "the spread of the results (default 0)")
    parser.add_argument("--real", action="store_true",
                        help="instead of the rendered sequences, the real clips of real_clips.py: a static camera "
                             "must stay put, forwards and reversed must agree (results: "
                             f"{DEFAULT_REAL_JSON.name} and .txt; --smoke: {', '.join(REAL_SMOKE_CLIPS)} at "
                             f"{REAL_SMOKE_FRAMES} frames)")
    parser.add_argument("--clips", help=f"with --real: comma-separated subset of {','.join(real_clips.CLIPS)}")
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.real:
        return _real_args(parser, args)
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
        partial = args.smoke or args.sequences or args.methods or args.frames or args.no_reference
        args.json = cache_dir() / ("odometry-smoke.json" if args.smoke else "odometry-partial.json") if partial \
            else DEFAULT_JSON
    return args


def _real_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    names = args.clips.split(",") if args.clips else list(REAL_SMOKE_CLIPS if args.smoke else real_clips.CLIPS)
    unknown = [name for name in names if name not in real_clips.CLIPS]
    if unknown:
        parser.error(f"unknown clip(s) {unknown}; known: {', '.join(real_clips.CLIPS)}")
    if args.frames is not None and args.frames < 2:
        parser.error("--frames must be >= 2")
    if args.smoke:
        args.frames = min(args.frames or REAL_SMOKE_FRAMES, REAL_SMOKE_FRAMES)
    args.clip_names = names
    args.real_methods = ["ours"] if args.no_reference else list(REAL_METHODS)
    if args.json is None:
        partial = args.smoke or args.clips or args.frames or args.no_reference
        args.json = cache_dir() / ("odometry-real-smoke.json" if args.smoke else "odometry-real-partial.json") \
            if partial else DEFAULT_REAL_JSON
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    if args.real:
        return main_real(args)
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
    results = {
        "settings": {"argv": args.argv, "interval": CONFIG.interval, "fps": FPS, "size": list(args.size),
                     "frames": args.frames, "smoke": args.smoke, "methods": args.chosen, "jitter": args.jitter,
                     "jitter_width": JITTER},
        "environment": environment(),
        "total_s": time.perf_counter() - started,
        "sequences": sequences,
        "results": rows,
    }
    report = rendered_report(results)
    print(report)
    write_results(args.json, results, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

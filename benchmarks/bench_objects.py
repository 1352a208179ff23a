"""Objects in 3D (issue 21): where the objects are and how many, on rendered scenes with known answers.

Run from the repository root with the venv's python (needs the built detector and Ultralytics' assets, the
``test`` extra)::

    python benchmarks/bench_objects.py [--scenes gallery,divider,walk] [--runs R] [--frames T] [--size WxH]
                                       [--no-rates] [--wait-load L] [--cache-dir DIR] [--json PATH] [--smoke]

Scenes (:data:`seetrek_torch.testing.scenes.OBJECT_SCENES`): the rendered room with COCO-class photos (cats,
persons, cups, a motorcycle) on posters and free-standing boards at known positions, several instances of a
class in each, and a camera walk that sees each from several places. Each is rendered once to an mp4 with its
TUM ground truth and cached like the other benchmarks' sequences (``$SEETREK_CACHE_DIR/bench``, else
``~/.cache/seetrek_torch/bench``, keyed by a hash of the scene, the render settings and the renderer's source).

For each scene: ``SeeTrek()`` (the paper's settings), ``SeeTrek(objects=True)`` and the same with the true poses
given (``poses=`` the TUM file), each ``seetrek(video)`` timed whole, runs interleaved (run 1 of every scene and
mode, then run 2, ...) after one untimed warm-up per module; wall times are medians over ``--runs``. Scores come
from the first run (every run's are kept in the JSON and checked equal):

- localisation: the analysis's camera path aligned to the true centres of its sampled frames (Umeyama: Sim(3)
  for the odometry's relative scale, SE(3) with known poses, which are metres already), the instances mapped
  through it and matched to the true ones class by class (Hungarian on distance); the error of each match as a
  share of the room's diagonal (8.37 m); median and p90 over the matched instances (targets 5% and 15%).
- counts per class, exact on (video, class) pairs over the scene's classes (target 90%), against two naive
  counts from ``analysis.boxes``: the most boxes of the class in one frame, and its boxes summed over frames.
  Instances of other classes are listed apart: ``incidental`` (classes the photos really show besides the
  counted one, as the table under a cup) and ``spurious``.
- extra wall time of ``objects=True`` over the paper's settings (target 10%).
- detection rates (unless ``--no-rates``): the detector at the paper's settings on the sampled frames of each
  video (every 4th, decoded from the mp4 as the pipeline reads them): per photo, the share of the views that show
  it whole and at most 45 degrees off square in which a box of its class is centred on it, and the same for views
  that show 30-99% of it; other classes' boxes centred on a photo are counted against it.

Results go to ``benchmarks/results/objects-<cpu kind>.json`` and ``.txt`` (the printed report), the CPU kind
from its model name and widest vector unit (``AMD EPYC`` with AVX2 only -> ``amd-epyc-avx2``); ``--smoke`` (CI:
the first 120 frames of one scene at 320x240, one run, well under a minute) writes them to the cache directory
instead and asserts nothing.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import statistics
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from sequences import CRF, FPS, Render, cache_dir  # noqa: E402  (benchmarks/ is not a package)

from seetrek_torch import testing as synthetic  # noqa: E402
from seetrek_torch.geometry.alignment import similarity_alignment  # noqa: E402
from seetrek_torch.geometry.intrinsics import default_intrinsics  # noqa: E402
from seetrek_torch.testing.scenes import OBJECT_SCENES, ObjectScene, project_objects, room_diagonal  # noqa: E402
from run_record import cpu_kind, parse_size, source_state, versions, wait_for_load  # noqa: E402

RESULTS = HERE / "results"
MODES = ("paper", "objects", "objects+poses")
SCORED = ("objects", "objects+poses")
SMOKE_SCENES, SMOKE_FRAMES, SMOKE_SIZE = ("gallery",), 120, (240, 320)
TARGETS = {"median": 0.05, "p90": 0.15, "counts_exact": 0.90, "extra_wall": 0.10}
FOUND_WITHIN = 0.15  # a true instance counts as found with a match this close (share of the diagonal)
# an object is in a video when some sampled frame shows at least this share of it, at most this many degrees off square
SEEN_SHARE, SEEN_OBLIQUITY, SEEN_FRAMES = 0.5, 60.0, 2
RATE_OBLIQUITY, PARTIAL_SHARE = 45.0, 0.3  # detection rates: views square enough, views showing part of a photo


# ---------------------------------------------------------------------------------------------------------------
# Renders

PACKAGES = ("torch", "onnxruntime", "av", "kornia", "scikit-image", "ultralytics")  # whose versions the results record


def _renderer_hash() -> str:
    """Of the code that makes a scene's render: the room, the camera paths, the scenes and the video writer."""
    modules = (synthetic.room, synthetic.camera_paths, synthetic.scenes, synthetic.files)
    return hashlib.sha256("".join(inspect.getsource(module) for module in modules).encode()).hexdigest()[:16]


def render_scene(scene: ObjectScene, num_frames: int, size: tuple[int, int], root: Path) -> tuple[Render, bool]:
    """The cached render of the first ``num_frames`` frames of ``scene`` at ``size``, rendering it if missing.

    The folder holds ``video.mp4``, ``groundtruth.txt`` (TUM, camera-to-world), ``truth.json`` (the objects'
    classes and centres) and ``meta.json``. Returns the render and whether it came from the cache.
    """
    definition = {"scene": scene.definition(), "num_frames": num_frames, "size": list(size), "fps": FPS, "crf": CRF,
                  "renderer": _renderer_hash()}
    key = hashlib.sha256(json.dumps(definition, sort_keys=True).encode()).hexdigest()[:16]
    folder = root / f"objects-{scene.name}-{key}"
    video, groundtruth, meta_path = folder / "video.mp4", folder / "groundtruth.txt", folder / "meta.json"
    if meta_path.exists() and video.exists() and groundtruth.exists():
        return Render(video, groundtruth, json.loads(meta_path.read_text())), True
    folder.mkdir(parents=True, exist_ok=True)
    rotations, centers = scene.camera_path(num_frames)
    intrinsics = default_intrinsics(*size)
    chunks = (scene.render(rotations[i:i + FPS], centers[i:i + FPS], intrinsics.float(), size)
              for i in range(0, num_frames, FPS))  # a second at a time, so raw frames never pile up
    partial = folder / "video.partial.mp4"
    synthetic.write_video(chunks, partial, fps=FPS, crf=CRF)
    synthetic.write_tum_trajectory(groundtruth, torch.arange(num_frames, dtype=torch.float64) / FPS, rotations, centers)
    truth = [{"label": o.label, "center": o.center.tolist(), "image": o.item.image} for o in scene.objects]
    (folder / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    meta = {"scene": scene.name, "definition": definition, "intrinsics": intrinsics.tolist()}
    partial.replace(video)
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    return Render(video, groundtruth, meta), False


def seen_objects(scene: ObjectScene, rotations: torch.Tensor, centers: torch.Tensor, size: tuple[int, int],
                 interval: int) -> torch.Tensor:
    """``(N,)`` bool: the objects a video shows (enough of, square enough, in enough sampled frames).

    Every object of a whole scene passes; a shortened video (``--frames``, the smoke run) is scored against
    the objects it shows.
    """
    intrinsics = default_intrinsics(*size).float()
    picked = torch.arange(0, rotations.shape[0], interval)
    _, visible, obliquity = project_objects(scene, rotations[picked], centers[picked], intrinsics, size)
    return ((visible >= SEEN_SHARE) & (obliquity <= SEEN_OBLIQUITY)).sum(0) >= SEEN_FRAMES


# ---------------------------------------------------------------------------------------------------------------
# Detection rates


def detection_rates(scene: ObjectScene, render: Render, num_frames: int, size: tuple[int, int],
                    interval: int, detector) -> list[dict[str, Any]]:
    """Per photo of the scene: how often the detector finds its class on it in the sampled frames of the video."""
    from seetrek_torch.video import open_video

    rotations, centers = scene.camera_path(num_frames)
    picked = torch.arange(0, num_frames, interval)
    with open_video(render.video) as source:
        frames = source.read(picked.tolist())
    found = detector.detect(frames)
    intrinsics = default_intrinsics(*size).float()
    boxes, visible, obliquity = project_objects(scene, rotations[picked], centers[picked], intrinsics, size)
    whole = (visible >= 0.999) & (obliquity <= RATE_OBLIQUITY)
    partly = (visible >= PARTIAL_SHARE) & (visible < 0.999) & (obliquity <= RATE_OBLIQUITY)
    rows = [{"object": f"{o.label} {scene.labels()[:i + 1].count(o.label)}", "label": o.label,
             "photo": _photo_name(o.item), "width_m": o.item.width, "where": _where(o.item),
             "whole_views": int(whole[:, i].sum()), "whole_detected": 0,
             "partial_views": int(partly[:, i].sum()), "partial_detected": 0, "others": Counter()}
            for i, o in enumerate(scene.objects)]
    for t, detections in enumerate(found):
        names = [detector.class_name(c) for c in detections.classes.tolist()]
        middles = ((detections.boxes[:, :2] + detections.boxes[:, 2:]) / 2).tolist()
        hit = [False] * len(rows)
        for name, (x, y) in zip(names, middles):
            # the photo the box is centred on: the nearest one whose visible part holds the box's centre
            on = [i for i in range(len(rows)) if visible[t, i] > 0 and boxes[t, i, 0] <= x <= boxes[t, i, 2]
                  and boxes[t, i, 1] <= y <= boxes[t, i, 3]]
            if not on:
                continue
            i = min(on, key=lambda j: float((scene.objects[j].center - centers[picked[t]]).norm()))
            if name == rows[i]["label"]:
                hit[i] = True
            else:
                rows[i]["others"][name] += 1
        for i, row in enumerate(rows):
            row["whole_detected"] += int(hit[i] and bool(whole[t, i]))
            row["partial_detected"] += int(hit[i] and bool(partly[t, i]))
    for row in rows:
        row["whole_rate"] = row["whole_detected"] / row["whole_views"] if row["whole_views"] else None
        row["partial_rate"] = row["partial_detected"] / row["partial_views"] if row["partial_views"] else None
        row["others"] = dict(row["others"].most_common())
    return rows


def _photo_name(item) -> str:
    extras = [name for name, on in (("crop", item.crop is not None), ("mirror", item.mirror)) if on]
    return item.image + (f" ({', '.join(extras)})" if extras else "")


def _where(item) -> str:
    if isinstance(item, synthetic.Poster):
        return f"poster, {item.face} wall"
    return "board " + "({:.1f}, {:.1f}, {:.1f})".format(*item.center)


# ---------------------------------------------------------------------------------------------------------------
# Scores


@dataclass
class Truth:
    """The objects a video shows: their classes and world centres (metres)."""

    labels: list[str]
    centers: np.ndarray

    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(self.labels).items()))


def score_analysis(analysis, truth: Truth, true_centers: np.ndarray, mode: str, incidental: set[str]) -> dict[str, Any]:
    """Localisation and counts of one analysis against the truth (see the module's docstring)."""
    diagonal = room_diagonal()
    frames = analysis.frame_indices.numpy()
    ok = analysis.step_ok.numpy()
    estimated = analysis.positions.double().numpy()
    scale, rotation, shift = similarity_alignment(torch.from_numpy(estimated[ok]),
                                                  torch.from_numpy(true_centers[frames][ok]),
                                                  with_scale=mode != "objects+poses")
    rotation, shift = rotation.numpy(), shift.numpy()
    aligned_path = (scale * estimated @ rotation.T + shift)[ok]
    ate = float(np.sqrt(((aligned_path - true_centers[frames][ok]) ** 2).sum(1).mean()))
    objects = analysis.objects or []
    mapped = [scale * rotation @ o.position.double().numpy() + shift for o in objects]
    errors, matches, unmatched, missed = [], [], [], []
    found_close = 0
    for label in sorted(set(truth.labels)):
        ours = [i for i, o in enumerate(objects) if o.label == label]
        true = [j for j, name in enumerate(truth.labels) if name == label]
        cost = np.array([[np.linalg.norm(mapped[i] - truth.centers[j]) for j in true] for i in ours]).reshape(
            len(ours), len(true))
        rows, cols = linear_sum_assignment(cost)
        for r in sorted(set(range(len(ours))) - set(rows.tolist())):  # more instances than objects
            unmatched.append({"label": label, "ours": ours[r], "nearest_true_m": round(float(cost[r].min()), 3),
                              "position": [round(float(x), 3) for x in mapped[ours[r]]],
                              "frames": len(objects[ours[r]].frames)})
        for c in sorted(set(range(len(true))) - set(cols.tolist())):  # fewer
            missed.append({"label": label, "truth": true[c], "true": [round(float(x), 3) for x in truth.centers[true[c]]]})
        for r, c in zip(rows, cols):
            error = float(cost[r, c] / diagonal)
            errors.append(error)
            found_close += error <= FOUND_WITHIN
            matches.append({"label": label, "ours": ours[r], "truth": true[c], "error": error,
                            "position": [round(float(x), 3) for x in mapped[ours[r]]],
                            "true": [round(float(x), 3) for x in truth.centers[true[c]]],
                            "frames": len(objects[ours[r]].frames)})
    counts_true = truth.counts()
    ours_counts = analysis.object_counts()
    boxes = analysis.boxes
    per_frame: dict[str, Counter] = {}
    for frame, label in zip(boxes.frame.tolist(), boxes.label):
        per_frame.setdefault(label, Counter())[frame] += 1
    naive_max = {label: max(per_frame[label].values()) if label in per_frame else 0 for label in counts_true}
    naive_sum = {label: sum(per_frame[label].values()) if label in per_frame else 0 for label in counts_true}
    classes = {label: {"true": n, "ours": ours_counts.get(label, 0), "naive_max": naive_max[label],
                       "naive_sum": naive_sum[label]} for label, n in counts_true.items()}
    extra = {label: n for label, n in sorted(ours_counts.items()) if label not in counts_true}
    return {
        "alignment": {"scale": scale, "ate_m": ate, "ate_share": ate / diagonal, "frames": int(ok.sum()), "of": len(ok)},
        "instances": len(objects), "true_instances": len(truth.labels),
        "errors": errors, "matches": matches, "unmatched": unmatched, "missed": missed, "found_within": found_close,
        "classes": classes,
        "incidental": {k: v for k, v in extra.items() if k in incidental},
        "spurious": {k: v for k, v in extra.items() if k not in incidental},
        "units": getattr(analysis, "units", None),
    }


def _quantiles(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return float(np.median(values)), float(np.percentile(values, 90))


def _exact(scores: list[dict[str, Any]], key: str) -> tuple[int, int]:
    pairs = [row for score in scores for row in score["classes"].values()]
    return sum(row[key] == row["true"] for row in pairs), len(pairs)


# ---------------------------------------------------------------------------------------------------------------
# Report


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def _fmt_table(header: list[str], rows: list[list[Any]]) -> str:
    cells = [header] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells)


def report(document: dict[str, Any]) -> list[str]:
    """The printed report (also written as the .txt)."""
    lines: list[str] = []
    settings, env = document["settings"], document["environment"]
    cpu = env["machine"]["cpu"]
    lines.append(f"objects benchmark: scenes {', '.join(settings['scenes'])}; {settings['frames'] or 'all'} frames at "
                 f"{settings['size'][1]}x{settings['size'][0]}, {FPS} fps; N={settings['interval']}; "
                 f"{settings['runs']} run(s); room diagonal {room_diagonal():.2f} m")
    lines.append(f"CPU: {cpu['model']}, {cpu['cores']} cores, flags {' '.join(cpu['flags'])}; "
                 f"kernels {json.dumps(env['machine']['kernels'])}; commit {env['source_start']['commit']}")
    scenes = document["scenes"]
    if any(s.get("rates") for s in scenes.values()):
        lines.append("\ndetection rates (detector at the paper's settings, sampled frames of the mp4): views showing "
                     f"the photo whole at <= {RATE_OBLIQUITY:g} deg off square, views showing {100 * PARTIAL_SHARE:g}-99% of it")
        rows = []
        for name, s in scenes.items():
            for r in s.get("rates") or []:
                rows.append([name, r["object"], r["photo"], f"{r['width_m']:g}", r["where"],
                             f"{r['whole_detected']}/{r['whole_views']}", _pct(r["whole_rate"]),
                             f"{r['partial_detected']}/{r['partial_views']}", _pct(r["partial_rate"]),
                             ", ".join(f"{k} {v}" for k, v in r["others"].items()) or "-"])
        lines.append(_fmt_table(["scene", "object", "photo", "width m", "where", "whole", "rate", "partial", "rate",
                                 "other classes on it"], rows))
    if not any("scores" in s for s in scenes.values()):
        return lines
    lines.append("\nlocalisation (share of the room's diagonal, after aligning the camera path to the truth) and counts "
                 "(exact (video, class) pairs)")
    rows = []
    for mode in SCORED:
        for name, s in scenes.items():
            sc = s["scores"][mode]
            med, p90 = _quantiles(sc["errors"])
            exact, pairs = _exact([sc], "ours")
            rows.append([name, mode, f"{sc['instances']}/{sc['true_instances']}", _pct(med), _pct(p90),
                         f"{sc['found_within']}/{sc['true_instances']}", f"{exact}/{pairs}",
                         "{}/{}".format(*_exact([sc], "naive_max")), "{}/{}".format(*_exact([sc], "naive_sum")),
                         _pct(sc["alignment"]["ate_share"]), f"{sc['alignment']['scale']:.3f}",
                         ", ".join(f"{k} {v}" for k, v in {**sc["spurious"]}.items()) or "-",
                         ", ".join(f"{k} {v}" for k, v in sc["incidental"].items()) or "-"])
        all_scores = [s["scores"][mode] for s in scenes.values()]
        errors = [e for sc in all_scores for e in sc["errors"]]
        med, p90 = _quantiles(errors)
        rows.append(["all", mode, f"{sum(sc['instances'] for sc in all_scores)}/{sum(sc['true_instances'] for sc in all_scores)}",
                     _pct(med), _pct(p90),
                     f"{sum(sc['found_within'] for sc in all_scores)}/{sum(sc['true_instances'] for sc in all_scores)}",
                     "{}/{}".format(*_exact(all_scores, "ours")), "{}/{}".format(*_exact(all_scores, "naive_max")),
                     "{}/{}".format(*_exact(all_scores, "naive_sum")), "", "", "", ""])
    lines.append(_fmt_table(["scene", "mode", "instances", "loc med", "loc p90", f"<= {100 * FOUND_WITHIN:g}%",
                             "counts exact", "naive max", "naive sum", "path ATE", "scale", "spurious classes",
                             "incidental classes"], rows))
    lines.append("\nwhere the counts go wrong (objects=True): instances beyond the true count of their class, with the "
                 "distance to the nearest true object of the class and the frames they were seen in; true objects "
                 "left without an instance")
    for name, s in scenes.items():
        sc = s["scores"]["objects"]
        extra = ", ".join(f"{u['label']} {u['nearest_true_m']:.2f} m ({u['frames']} fr)" for u in sc["unmatched"])
        lost = ", ".join(f"{m['label']} at ({', '.join(f'{x:.1f}' for x in m['true'])})" for m in sc["missed"])
        lines.append(f"  {name}: extra {extra or '-'}; missed {lost or '-'}")
    lines.append("\ncounts per class (true; ours; ours with the true poses; naive: most boxes in a frame, boxes summed)")
    rows = []
    for name, s in scenes.items():
        ours, posed = s["scores"]["objects"]["classes"], s["scores"]["objects+poses"]["classes"]
        for label, row in ours.items():
            rows.append([name, label, row["true"], row["ours"], posed[label]["ours"], row["naive_max"], row["naive_sum"]])
    lines.append(_fmt_table(["scene", "class", "true", "ours", "ours+poses", "naive max", "naive sum"], rows))
    all_loads = [x for s in scenes.values() for mode in MODES for x in s["wall_s"][mode]["load_before"]]
    lines.append(f"\nwall time of seetrek(video), median of {settings['runs']} run(s), seconds (1-minute load average "
                 f"before the runs {min(all_loads):.1f}-{max(all_loads):.1f} on {cpu['cores']} cores)")
    rows, totals = [], {mode: 0.0 for mode in MODES}
    for name, s in scenes.items():
        walls = {mode: s["wall_s"][mode]["median"] for mode in MODES}
        for mode in MODES:
            totals[mode] += walls[mode]
        rows.append([name, f"{walls['paper']:.2f}", f"{walls['objects']:.2f}", f"{walls['objects+poses']:.2f}",
                     _signed(walls["objects"] / walls["paper"] - 1)])
    rows.append(["all", f"{totals['paper']:.2f}", f"{totals['objects']:.2f}", f"{totals['objects+poses']:.2f}",
                 _signed(totals["objects"] / totals["paper"] - 1)])
    lines.append(_fmt_table(["scene", "paper", "objects", "objects+poses", "objects extra"], rows))
    lines.append("\nissue 21 targets:")
    for mode in SCORED:
        errors = [e for s in scenes.values() for e in s["scores"][mode]["errors"]]
        med, p90 = _quantiles(errors)
        exact, pairs = _exact([s["scores"][mode] for s in scenes.values()], "ours")
        share = exact / pairs if pairs else None
        lines.append(f"  {mode}: localisation median {_pct(med)} (<= {_pct(TARGETS['median'])}: {_met(med, TARGETS['median'])}), "
                     f"p90 {_pct(p90)} (<= {_pct(TARGETS['p90'])}: {_met(p90, TARGETS['p90'])}); counts exact "
                     f"{exact}/{pairs} = {_pct(share)} (>= {_pct(TARGETS['counts_exact'])}: "
                     f"{_met(TARGETS['counts_exact'], share)})")
    extra = totals["objects"] / totals["paper"] - 1
    lines.append(f"  extra wall time of objects=True: {_signed(extra)} (<= {_pct(TARGETS['extra_wall'])}: "
                 f"{_met(extra, TARGETS['extra_wall'])})")
    if document.get("runs_differ"):
        lines.append(f"\nnote: the runs' scores differ ({', '.join(document['runs_differ'])}); the tables show run 1's")
    return lines


def _signed(value: float) -> str:
    return f"{100 * value:+.1f}%"


def _met(value: float | None, limit: float | None) -> str:
    if value is None or limit is None:
        return "n/a"
    return "met" if value <= limit else "missed"


# ---------------------------------------------------------------------------------------------------------------
# Main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default=",".join(OBJECT_SCENES), help=f"comma-separated subset of "
                        f"{','.join(OBJECT_SCENES)}")
    parser.add_argument("--runs", type=int, default=3, help="timed runs of every scene and mode (3)")
    parser.add_argument("--frames", type=int, default=None, help="the first T frames of each scene (all)")
    parser.add_argument("--size", type=parse_size, default=(480, 640), help="WxH of the renders (640x480)")
    parser.add_argument("--no-rates", dest="rates", action="store_false", help="skip the detection rates")
    parser.add_argument("--wait-load", type=float, default=None, metavar="L",
                        help="before each round of runs, wait up to 5 minutes for a 1-minute load average <= L")
    parser.add_argument("--cache-dir", type=Path, help="where renders are cached (default $SEETREK_CACHE_DIR/bench, "
                        "else ~/.cache/seetrek_torch/bench)")
    parser.add_argument("--json", type=Path, help="results file (default benchmarks/results/objects-<cpu>.json, the "
                        "report next to it as .txt; smoke: in the cache dir)")
    parser.add_argument("--smoke", action="store_true", help=f"CI mode: the first {SMOKE_FRAMES} frames of "
                        f"{','.join(SMOKE_SCENES)} at {SMOKE_SIZE[1]}x{SMOKE_SIZE[0]}, one run")
    args = parser.parse_args(argv)
    args.scenes = args.scenes.split(",")
    unknown = sorted(set(args.scenes) - set(OBJECT_SCENES))
    if unknown:
        parser.error(f"unknown scene(s) {unknown}; known: {', '.join(OBJECT_SCENES)}")
    if args.runs < 1 or (args.frames is not None and args.frames < 8):
        parser.error("--runs must be >= 1 and --frames >= 8")
    if args.smoke:
        args.scenes, args.frames, args.size, args.runs = list(SMOKE_SCENES), SMOKE_FRAMES, SMOKE_SIZE, 1
    args.cache_dir = args.cache_dir or cache_dir()
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from seetrek_torch import SeeTrek
    from seetrek_torch.runtime.cpu import machine_record
    from seetrek_torch.semantics.detector import Detector

    started, load_start, source_start = time.perf_counter(), os.getloadavg(), source_state()
    modules = {"paper": SeeTrek(), "objects": SeeTrek(objects=True)}
    interval = modules["paper"].config.interval
    scenes: dict[str, dict[str, Any]] = {}
    renders: dict[str, Render] = {}
    for name in args.scenes:
        scene = OBJECT_SCENES[name]
        frames = min(args.frames or scene.num_frames, scene.num_frames)
        began = time.perf_counter()
        render, cached = render_scene(scene, frames, args.size, args.cache_dir)
        print(f"{name}: {frames} frames {'from the cache' if cached else f'rendered in {time.perf_counter() - began:.0f} s'}"
              f" ({render.video.parent})", file=sys.stderr)
        renders[name] = render
        rotations, centers = scene.camera_path(frames)
        seen = seen_objects(scene, rotations, centers, args.size, interval)
        scenes[name] = {"frames": frames, "render": str(render.video.parent), "note": scene.note,
                        "objects": [{"label": o.label, "photo": _photo_name(o.item), "where": _where(o.item),
                                     "center": [round(float(x), 4) for x in o.center], "in_video": bool(s)}
                                    for o, s in zip(scene.objects, seen)],
                        "truth": Truth([o.label for o, s in zip(scene.objects, seen) if s],
                                       np.array([o.center.tolist() for o, s in zip(scene.objects, seen) if s]).reshape(-1, 3)),
                        "incidental": sorted({c for o in scene.objects for c in o.incidental}),
                        "true_path": synthetic.read_tum_trajectory(render.groundtruth)[2].double().numpy()}
    if args.rates:
        config = modules["paper"].config
        detector = Detector(config.detector, size=config.detector_size, confidence=config.confidence, iou=config.iou)
        for name in args.scenes:
            began = time.perf_counter()
            scenes[name]["rates"] = detection_rates(OBJECT_SCENES[name], renders[name], scenes[name]["frames"],
                                                    args.size, interval, detector)
            print(f"{name}: detection rates in {time.perf_counter() - began:.1f} s", file=sys.stderr)
    # one untimed call per module first: sessions, threads and caches warm (not in the smoke run, which times nothing
    # that matters)
    first = renders[args.scenes[0]]
    for mode in () if args.smoke else ("paper", "objects"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            modules[mode](first.video)
    analyses: dict[str, dict[str, list]] = {name: {mode: [] for mode in MODES} for name in args.scenes}
    walls: dict[str, dict[str, list[float]]] = {name: {mode: [] for mode in MODES} for name in args.scenes}
    loads: dict[str, dict[str, list[float]]] = {name: {mode: [] for mode in MODES} for name in args.scenes}
    caught: dict[str, list[str]] = {}
    for run in range(args.runs):
        if args.wait_load is not None:
            wait_for_load(args.wait_load)
        for name in args.scenes:
            for mode in MODES:
                module = modules["paper" if mode == "paper" else "objects"]
                poses = renders[name].groundtruth if mode == "objects+poses" else None
                loads[name][mode].append(os.getloadavg()[0])
                with warnings.catch_warnings(record=True) as found:
                    warnings.simplefilter("always")
                    began = time.perf_counter()
                    result = module(renders[name].video, poses=poses)
                    wall = time.perf_counter() - began
                caught.setdefault(f"{name} {mode}", []).extend(sorted({str(w.message) for w in found}))
                walls[name][mode].append(wall)
                analyses[name][mode].append(result.analysis)
                print(f"  run {run + 1}/{args.runs} {name} {mode}: {wall:.2f} s, load {loads[name][mode][-1]:.1f}, "
                      f"{len(result.analysis.objects or [])} objects", file=sys.stderr)
    runs_differ = []
    for name in args.scenes:
        s = scenes[name]
        s["wall_s"] = {mode: {"median": statistics.median(walls[name][mode]), "runs": walls[name][mode],
                              "load_before": loads[name][mode]} for mode in MODES}
        s["scores"], s["scores_per_run"] = {}, {}
        for mode in SCORED:
            per_run = [score_analysis(a, s["truth"], s["true_path"], mode, set(s["incidental"]))
                       for a in analyses[name][mode]]
            s["scores"][mode], s["scores_per_run"][mode] = per_run[0], per_run[1:]
            if any(json.dumps(p, sort_keys=True) != json.dumps(per_run[0], sort_keys=True) for p in per_run[1:]):
                runs_differ.append(f"{name} {mode}")
        s["timings"] = {mode: analyses[name][mode][0].timings for mode in MODES}
        s["truth"] = {"labels": s["truth"].labels, "centers": s["truth"].centers.round(4).tolist()}
        del s["true_path"]
    machine = machine_record()
    document = {
        "settings": {"scenes": args.scenes, "frames": args.frames, "size": list(args.size), "runs": args.runs,
                     "smoke": args.smoke, "interval": interval, "keyframes": modules["paper"].config.keyframes,
                     "targets": TARGETS, "found_within": FOUND_WITHIN, "rate_obliquity_deg": RATE_OBLIQUITY},
        "environment": {**versions(PACKAGES), "machine": machine, "load_average_start": list(load_start),
                        "load_average_end": list(os.getloadavg()), "source_start": source_start,
                        "source_end": source_state()},
        "scenes": scenes,
        "warnings": {k: sorted(set(v)) for k, v in caught.items() if v},
        "runs_differ": runs_differ,
        "total_s": time.perf_counter() - started,
    }
    lines = report(document)
    if document["environment"]["source_end"]["sources_sha256"] != source_start["sources_sha256"]:
        lines.append("\nWARNING: seetrek_torch/ changed during the run: runs measured different code")
    lines.append(f"\ntotal {document['total_s']:.0f} s")
    print("\n".join(lines))
    path = args.json or ((args.cache_dir / "objects-smoke.json") if args.smoke
                         else RESULTS / f"objects-{cpu_kind(machine['cpu'])}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=1, default=_json_default) + "\n")
    path.with_suffix(".txt").write_text("\n".join(lines) + "\n")
    print(f"wrote {path} and {path.with_suffix('.txt').name}", file=sys.stderr)
    return 0


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, torch.Tensor):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


if __name__ == "__main__":
    sys.exit(main())

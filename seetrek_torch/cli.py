"""Command line: ``seetrek VIDEO... --out DIR``, ``seetrek batch MANIFEST --out DIR`` and ``seetrek build-detector``."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Optional, Sequence

import torch
import torch.nn.functional as F

from .config import PROFILES, SELECTION_METHODS, SeeTrekConfig
from .errors import SeeTrekError
from .encoding.png import write_png

__all__ = ["main", "write_outputs", "contact_sheet"]

_GAP = 4  # white pixels between and around the contact sheet's images


def contact_sheet(images: list[torch.Tensor], columns: int = 5) -> torch.Tensor:
    """All K + 2 images in one grid (resized to the first image's size): (3, H', W') uint8."""
    size = images[0].shape[-2:]
    same = [img if img.shape[-2:] == size else F.interpolate(img[None].float(), size=tuple(size))[0].byte() for img in images]
    columns = min(columns, len(same))
    rows = -(-len(same) // columns)
    height, width = int(size[0]), int(size[1])
    sheet = torch.full((3, rows * (height + _GAP) + _GAP, columns * (width + _GAP) + _GAP), 255, dtype=torch.uint8)
    for i, image in enumerate(same):
        top, left = _GAP + (i // columns) * (height + _GAP), _GAP + (i % columns) * (width + _GAP)
        sheet[:, top : top + height, left : left + width] = image
    return sheet


def write_outputs(result, out_dir: Path) -> None:
    """Keyframe PNGs, bev.png, trajectory_3d.png, prompt.txt, analysis.json and contact_sheet.png."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, (frame, number) in enumerate(zip(result.keyframes, result.keyframe_indices.tolist())):
        write_png(frame, out_dir / f"keyframe_{i:02d}_frame{number:06d}.png")
    write_png(result.bev, out_dir / "bev.png")
    write_png(result.trajectory_3d, out_dir / "trajectory_3d.png")
    (out_dir / "prompt.txt").write_text(result.prompt + "\n", encoding="utf-8")
    (out_dir / "analysis.json").write_text(json.dumps(result.analysis.to_dict()), encoding="utf-8")
    write_png(contact_sheet(result.images()), out_dir / "contact_sheet.png")


def _output_name(video: str, taken: set[str]) -> str:
    """The folder of a video's outputs, not one in ``taken`` (which it joins): a file's stem; an image sequence's
    name with ``_`` for ``/`` and without glob characters or an image suffix (ScanNet's ``scene0000_00/color`` as
    ``scene0000_00_color``); ``_2``, ``_3``, ... after a name given already."""
    from .video.frame_names import IMAGE_SUFFIXES, is_frame_sequence, sequence_name

    if is_frame_sequence(video):
        name = sequence_name(video)
        name = name[: -len(Path(name).suffix)] if name.lower().endswith(IMAGE_SUFFIXES) else name
        name = re.sub(r"_+", "_", re.sub(r"[*?\[\]/]", "_", name)).strip("_-. ") or "frames"
    else:
        name = Path(video).stem or "video"
    unique, number = name, 1
    while unique in taken:
        number += 1
        unique = f"{name}_{number}"
    taken.add(unique)
    return unique


def _intrinsics(value: Optional[str]):
    """``fx,fy,cx,cy`` or a JSON file holding a 3x3 matrix, a 4-list or an {fx, fy, cx, cy} object."""
    if value is None:
        return None
    if Path(value).is_file():
        return json.loads(Path(value).read_text(encoding="utf-8"))
    try:
        return [float(v) for v in value.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--intrinsics: expected fx,fy,cx,cy or a JSON file, got {value!r}") from exc


def _add_settings(parser: argparse.ArgumentParser) -> None:
    """The SeeTrekConfig options both ``seetrek`` and ``seetrek batch`` take.

    Options left out keep the profile's value (the paper's defaults for ``--profile paper``).
    """
    defaults = SeeTrekConfig()
    parser.add_argument("--interval", type=int, default=None,
                        help=f"sample every N-th frame (paper: {defaults.interval}; the fast profile: "
                             f"{PROFILES['fast'].get('interval', defaults.interval)})")
    parser.add_argument("--keyframes", type=int, default=None, help=f"number of keyframes K ({defaults.keyframes})")
    parser.add_argument("--selection", choices=SELECTION_METHODS, default=None,
                        help=f"({defaults.selection}); 'authors': the rule of the authors' released code, not the paper's")
    parser.add_argument("--intrinsics", type=_intrinsics, default=None, help="fx,fy,cx,cy or a JSON file")
    parser.add_argument("--detector", default=None, help=f"'yolo26n' or a YOLO .onnx path ({defaults.detector})")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="paper",
                        help="'paper' (the paper's settings) or 'fast' (see seetrek_torch.config.PROFILES)")
    parser.add_argument("--frame-rate", type=float, default=None,
                        help="frames a second of a folder of images named by frame number (30, ScanNet's)")
    parser.add_argument("--objects", action="store_true", default=None,
                        help="beyond the paper: place the detected objects in 3D, on the plots and in the prompt")


def _settings(args: argparse.Namespace) -> dict:
    given = {name: getattr(args, name)
             for name in ("interval", "keyframes", "selection", "intrinsics", "detector", "objects", "frame_rate")}
    return {**PROFILES[args.profile], **{name: value for name, value in given.items() if value is not None}}


def _run(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="seetrek", description="See&Trek spatial prompts from videos.",
        epilog="other commands: 'seetrek batch MANIFEST --out DIR' analyses a dataset into one record per video; "
               "'seetrek build-detector' exports the default detector to ONNX once. Each takes --help.")
    parser.add_argument("videos", nargs="+", metavar="VIDEO",
                        help="a video file, a folder of frame images (ScanNet's color/) or a quoted glob pattern of them")
    parser.add_argument("--out", required=True, type=Path, help="output directory (one folder per video)")
    _add_settings(parser)
    parser.add_argument("--question", default=None, help="question appended to the prompt")
    parser.add_argument("--poses", type=Path, default=None,
                        help="known camera poses in metres for the one VIDEO: a TUM or ARKitScenes (.traj) trajectory "
                             "(seconds from the video's start, or on the clock of images named by their seconds) or a "
                             "folder of per-frame 4x4 camera-to-world text files (ScanNet's pose/)")
    args = parser.parse_args(argv)
    if args.poses is not None and len(args.videos) != 1:
        parser.error(f"--poses belongs to one video, got {len(args.videos)}")

    from .pipeline.module import SeeTrek

    try:
        model = SeeTrek(**_settings(args), show_progress=True)
    except SeeTrekError as exc:
        print(f"seetrek: error: {exc}", file=sys.stderr)
        return 2
    failures, taken = 0, set()
    for video in args.videos:
        out_dir = args.out / _output_name(video, taken)
        try:
            write_outputs(model(video, question=args.question, poses=args.poses), out_dir)
        except SeeTrekError as exc:
            failures += 1
            print(f"seetrek: error: {video}: {exc}", file=sys.stderr)
            continue
        print(f"{video}: outputs in {out_dir}")
    if failures:
        print(f"seetrek: {failures} of {len(args.videos)} video(s) failed", file=sys.stderr)
    return 1 if failures else 0


def _batch(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="seetrek batch", description="Analyse every video of a manifest, resumably, into one record per video.")
    parser.add_argument("manifest", metavar="MANIFEST", help=".jsonl of {video, id?, intrinsics?, bounds?} or a list of paths")
    parser.add_argument("--out", required=True, type=Path, help="output directory (records, images, summary.json)")
    parser.add_argument("--engine", choices=("local", "ray"), default="local")
    parser.add_argument("--workers", type=int, default=1, help="worker processes or Ray actors")
    parser.add_argument("--threads", type=int, default=None, help="threads per worker (default: cores / workers)")
    parser.add_argument("--format", choices=("jsonl", "parquet"), default="jsonl")
    parser.add_argument("--images", action="store_true", help="also write the K + 2 images of each video")
    parser.add_argument("--cache-dir", type=Path, default=None, help="share analyses with this AnalysisCache")
    parser.add_argument("--retry-errors", action="store_true",
                        help="process items that failed before again (items lost with their worker always are)")
    parser.add_argument("--ray-address", default=None, help="Ray cluster to connect to (default: $RAY_ADDRESS or local)")
    _add_settings(parser)
    args = parser.parse_args(argv)
    from .distributed import preprocess

    try:
        summary = preprocess(args.manifest, args.out, engine=args.engine, workers=args.workers, threads=args.threads,
                             images=args.images, cache_dir=args.cache_dir, format=args.format,
                             retry_errors=args.retry_errors, ray_address=args.ray_address, progress=True,
                             **_settings(args))
    except SeeTrekError as exc:
        print(f"seetrek batch: error: {exc}", file=sys.stderr)
        return 2
    for kind, errors in (("failed", summary.failed), ("lost", summary.lost)):
        for key, error in errors.items():
            print(f"seetrek batch: {kind}: {key}: {error}", file=sys.stderr)
    print(summary)
    return 1 if summary.failed or summary.lost else 0


def _build_detector(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="seetrek build-detector", description="Export the default YOLO26n to ONNX once.")
    parser.add_argument("--force", action="store_true", help="rebuild even if the model exists")
    args = parser.parse_args(argv)
    from .semantics.detector_build import build_detector

    try:
        path = build_detector(force=args.force)
    except SeeTrekError as exc:
        print(f"seetrek build-detector: error: {exc}", file=sys.stderr)
        return 1
    print(f"detector: {path}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["build-detector"]:
        return _build_detector(argv[1:])
    if argv[:1] == ["batch"]:
        return _batch(argv[1:])
    return _run(argv)


if __name__ == "__main__":
    sys.exit(main())

"""End-to-end speed and memory (issue 4): seetrek_torch against the authors' tooling and the decode + detector floor.

Run from the repository root with the venv's python (needs OpenCV and Ultralytics, the ``test`` extra)::

    python benchmarks/bench_pipeline.py [--video PATH] [--size WxH] [--minutes M] [--runs R] [--json PATH]
                                        [--fast-overrides JSON] [--methods reference,paper,fast,floor,images]
                                        [--cache-dir DIR] [--kernels auto|avx2] [--smoke]

The default input is a rendered 2-minute walk of several laps through the textured room (``smooth_path``, two laps
a minute), 640x480 at 30 fps, rendered a second at a time straight into the encoder and cached outside the
repository by ``sequences.render`` (``$SEETREK_CACHE_DIR/bench``, else ``~/.cache/seetrek_torch/bench``). The
1-minute video (``--minutes 1``) is the first minute of the 2-minute one.

Every measurement is a job run in a fresh subprocess, so its peak RSS (the process's ``VmHWM``) is its own; the
runs are interleaved (run 1 of every job, then run 2, ...) so that a change in the machine's load spreads over all
methods. Wall times are medians over ``--runs``; imports are outside the timed region, model loading inside.

- ``reference``: the authors' tooling (``tools/multi-proc-video-skip.py`` of their repository): ``cv2.VideoCapture``
  reading every frame, their odometry on every N-th frame (``reference_vo.ReferenceOdometry``, KITTI intrinsics
  as their tool), Ultralytics ``YOLO(yolo26n.pt)`` with its default settings on each frame that got a pose,
  then their Balanced-TopK (:func:`authors_selection`, the library's ``selection="authors"`` rule, run and timed
  in the parent on the job's detections).
- ``ours paper``: ``SeeTrek()`` (N = 4, K = 8, detector at 640), ``seetrek(video)``: keyframes with markers, both
  plots and the prompt.
- ``ours fast``: ``SeeTrek(**fast_overrides)``, by default the library's ``PROFILES["fast"]``.
- floor, each measured alone: ``decode`` (PyAV threaded decoding of every frame, only every N-th converted to an
  RGB array), ``scan`` (our ``open_video(...).iter_sampled_with_grey(N, ...)``, what the analysis reads) and ``detector`` (our
  ``Detector.class_sets`` on chunks of sampled frames decoded ahead, outside the timer) at each detector setting.
  The floor of a configuration is ``decode`` + its ``detector``.
- ``ours paper images`` (``--methods ...,images``; not run by default, run by ``--smoke``): ``ours paper`` on the
  same frames as a folder of JPEG images (quality 95, written once beside the video), as ScanNet hands out its
  scans; the report gives its wall time over the video's.

Keyframe agreement with the reference: our K keyframes are matched one to one with the reference's (closest pairs
first) when they lie within +-N source frames; for matched pairs the Jaccard index of the class sets (ours from
the analysis, theirs from Ultralytics' detections) is averaged. Numbers on a shared machine are indicative; the
JSON keeps every run and the load average around it, the CPU (model, cores, vector flags) and the kernels each of
our jobs chose for it.

``--kernels avx2`` runs every job with the kernels an AVX2-only CPU gets: ``SEETREK_CPU_KERNELS=avx2`` (our
choices, :mod:`seetrek_torch.runtime.cpu`), ``ATEN_CPU_CAPABILITY=avx2`` (torch's) and ``ONEDNN_MAX_CPU_ISA=AVX2``
(oneDNN's), so that on a CPU with AVX-512 or AMX both paths are measured. onnxruntime has no such switch.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from run_record import cpu_kind, parse_size, source_state, versions

HERE = Path(__file__).resolve().parent
LAPS_PER_MINUTE = 2.0
SMOKE_SECONDS, SMOKE_SIZE = 3.0, (240, 320)
METHODS = ("reference", "paper", "fast", "floor", "images")
DEFAULT_METHODS = METHODS[:4]  # images: only when asked for, and in --smoke
JPEG_QUALITY = 95
READ_AHEAD = 64  # sampled frames decoded before the detector floor times them
PER_FRAME = ("detections", "class_sets")  # per-frame results: only for explain_agreement, not in the JSON
# the environment of every job per --kernels: auto leaves the choices to each library
KERNEL_ENVIRONMENTS = {"auto": {},
                       "avx2": {"SEETREK_CPU_KERNELS": "avx2", "ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}}


# ---------------------------------------------------------------------------------------------------------------
# The authors' keyframe selection

PACKAGES = ("torch", "onnxruntime", "opencv-python", "ultralytics", "av", "kornia")  # whose versions the results record


def authors_selection(counts: list[tuple[int, list[str]]], fps: float, max_frame: int,
                      num_segments: int = 8) -> list[int]:
    """Their Balanced-TopK as their tool calls it: the library's ``authors_balanced_topk`` on their detections.

    Args:
        counts: ``(source frame, detected class names, one per detection)`` of every detected frame, in order.
        fps: frame rate (their time bounds are unset, so it only scales the open interval).
        max_frame: frames numbered above it are out of range. The function documents it as the video's last
            frame; their call site passes the number of detected frames (see the benchmark's notes).
        num_segments: keyframes wanted (K).

    Returns:
        Sorted source frame numbers, the richest frame twice when its segment takes it again; with fewer than K
        frames in range, K frames evenly spaced over all detected frames.
    """
    from seetrek_torch.semantics.selection import authors_balanced_topk

    end = min(round(1e9 * fps), max_frame)
    chosen = authors_balanced_topk([frozenset(names) for _, names in counts], [len(names) for _, names in counts],
                                   num_segments, [0 <= frame <= end for frame, _ in counts])
    return [counts[i][0] for i in chosen]


def keyframe_agreement(ours: list[int], ours_classes: list[list[str]], ref: list[int], ref_classes: list[list[str]],
                       tolerance: int) -> dict[str, Any]:
    """How many of ``ours`` lie within ``tolerance`` frames of a distinct reference keyframe, and the mean Jaccard
    index of the class sets of those pairs (two empty sets count as equal)."""
    ref_sets = {frame: set(names) for frame, names in zip(ref, ref_classes, strict=True)}
    distinct = sorted(ref_sets)
    pairs = sorted((abs(o - r), i, j) for i, o in enumerate(ours) for j, r in enumerate(distinct)
                   if abs(o - r) <= tolerance)
    used_ours, used_ref, matched = set(), set(), []
    for _, i, j in pairs:
        if i in used_ours or j in used_ref:
            continue
        used_ours.add(i)
        used_ref.add(j)
        a, b = set(ours_classes[i]), ref_sets[distinct[j]]
        matched.append({"ours": ours[i], "reference": distinct[j],
                        "jaccard": len(a & b) / len(a | b) if a | b else 1.0})
    jaccards = [pair["jaccard"] for pair in matched]
    return {"matched": len(matched), "of": len(ours), "reference_distinct": len(distinct), "tolerance": tolerance,
            "mean_jaccard": statistics.fmean(jaccards) if jaccards else None,
            "pairs": sorted(matched, key=lambda pair: pair["ours"])}


# ---------------------------------------------------------------------------------------------------------------
# Jobs, each run in its own process. Each imports only what it measures, so that its peak RSS is its own.


class Clock:
    """Wall and process CPU seconds since creation (after a job's imports), named stage totals, and the resident
    memory at creation (what the imports cost)."""

    def __init__(self) -> None:
        self.rss_start_mb = _status_mb("VmRSS")
        self.start, self.cpu_start = time.perf_counter(), time.process_time()
        self.stages: dict[str, float] = {}

    def add(self, stage: str, seconds: float) -> None:
        self.stages[stage] = self.stages.get(stage, 0.0) + seconds

    def timed(self, stage: str, function: Callable, *args, **kwargs):
        began = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            self.add(stage, time.perf_counter() - began)

    def result(self, **extra: Any) -> dict[str, Any]:
        return {"wall_s": time.perf_counter() - self.start, "cpu_s": time.process_time() - self.cpu_start,
                "stages": self.stages, "rss_imports_mb": self.rss_start_mb, **extra}


def job_reference(spec: dict[str, Any]) -> dict[str, Any]:
    """The authors' tooling over the video (Ultralytics is configured offline by the parent's environment)."""
    import cv2
    from ultralytics import YOLO

    from reference_vo import KITTI_INTRINSICS, ReferenceOdometry

    interval, weights = spec["interval"], spec["weights"]
    clock = Clock()
    model = clock.timed("setup", lambda: YOLO(weights).to("cpu"))
    capture = cv2.VideoCapture(spec["video"])
    fps = capture.get(cv2.CAP_PROP_FPS)
    odometry = ReferenceOdometry(KITTI_INTRINSICS)
    counts, frames, error = [], 0, None
    try:
        while True:
            ok, frame = clock.timed("decode", capture.read)
            if not ok:
                break
            index, frames = frames, frames + 1
            if index % interval:
                continue
            began = time.perf_counter()
            stepped = odometry.update(index, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
            clock.add("odometry", time.perf_counter() - began)
            if stepped:
                found = clock.timed("yolo", model, frame, verbose=False)[0]
                counts.append((index, [model.names[int(c)] for c in found.boxes.cls.tolist()]))
    except Exception as exc:  # their try/except around the whole video
        error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    finally:
        capture.release()
    # their timers sit inside the odometry step; what remains of it is the grey conversion and the loop
    track = odometry.track
    clock.add("orb_matching", clock.stages.pop("odometry", 0.0) - track.pose_s)
    clock.add("essential_pose", track.pose_s)
    # their selection runs in the parent, on these detections (reference_keyframes)
    return clock.result(frames=frames, sampled=track.sampled, detected=len(counts), error=error, fps=fps,
                        detections=counts)


def reference_keyframes(result: dict[str, Any], keyframes: int) -> None:
    """Their selection on a reference job's detections, timed as the job's ``selection`` stage. It runs here, not
    in the job: its home is seetrek_torch.semantics.selection, and importing seetrek_torch there would add ~2 s and ~40 MB
    that their tool does not spend."""
    counts = [(frame, names) for frame, names in result["detections"]]
    began = time.perf_counter()
    chosen = authors_selection(counts, result["fps"], result["frames"], keyframes)
    result["stages"]["selection"] = time.perf_counter() - began
    as_called = authors_selection(counts, result["fps"], len(counts), keyframes)
    names = dict(counts)
    result.update(keyframes=chosen, keyframe_classes=[sorted(set(names[f])) for f in chosen],
                  keyframes_as_called=as_called, keyframe_classes_as_called=[sorted(set(names[f])) for f in as_called])


def job_ours(spec: dict[str, Any]) -> dict[str, Any]:
    """``seetrek(video)`` with the given overrides; analyze and encode timed on the way."""
    import dataclasses

    from seetrek_torch import SeeTrek

    clock = Clock()
    seetrek = clock.timed("setup", SeeTrek, **spec["overrides"])
    # forward calls self.analyze and self.encode: timing them on the instance keeps the product path intact
    for stage in ("analyze", "encode"):
        method = getattr(seetrek, stage)
        setattr(seetrek, stage, lambda *a, _m=method, _s=stage, **k: clock.timed(_s, _m, *a, **k))
    result = seetrek(spec["video"])
    analysis = result.analysis
    position = {frame: i for i, frame in enumerate(analysis.frame_indices.tolist())}
    chosen = result.keyframe_indices.tolist()
    outputs = {"keyframes": list(result.keyframes.shape), "bev": list(result.bev.shape),
               "trajectory_3d": list(result.trajectory_3d.shape), "prompt_chars": len(result.prompt)}
    done = clock.result(frames=analysis.num_frames, sampled=len(analysis), keyframes=chosen,
                        keyframe_classes=[sorted(analysis.class_sets[position[f]]) for f in chosen],
                        class_sets={frame: sorted(analysis.class_sets[i]) for frame, i in position.items()
                                    if analysis.detected[i]},
                        outputs=outputs, config={f.name: getattr(seetrek.config, f.name)
                                                 for f in dataclasses.fields(seetrek.config)})
    # the analysis' own stage timings, where the library records them
    done["stages"].update({f"analyze.{k}": float(v) for k, v in getattr(analysis, "timings", {}).items()})
    return done


def job_decode(spec: dict[str, Any]) -> dict[str, Any]:
    """PyAV threaded decoding of every frame, every ``interval``-th converted to an RGB array."""
    import av

    from seetrek_torch.video.streams import shown_stream

    clock = Clock()
    frames = sampled = 0
    with av.open(spec["video"]) as container:
        stream = shown_stream(container)  # the stream the library reads
        stream.thread_type = "AUTO"
        for index, frame in enumerate(container.decode(stream)):
            if index % spec["interval"] == 0:
                frame.to_ndarray(format="rgb24")
                sampled += 1
            frames = index + 1
    return clock.result(frames=frames, sampled=sampled)


def job_scan(spec: dict[str, Any]) -> dict[str, Any]:
    """Our streaming scan, as the analysis reads the video: RGB, and grey at the odometry size."""
    from seetrek_torch import SeeTrekConfig
    from seetrek_torch.video.grey import odometry_size
    from seetrek_torch.video import open_video

    config = SeeTrekConfig().replace(**spec["overrides"])
    clock = Clock()
    sampled = 0
    with open_video(spec["video"], reader=config.reader, decoder_threads=config.decoder_threads) as source:
        grey_size = odometry_size(source.info.height, source.info.width, config.odometry_width)
        for indices, _, _ in source.iter_sampled_with_grey(config.interval, grey_size, config.chunk_size):
            sampled += len(indices)
        frames = source.info.num_frames
    return clock.result(frames=frames, sampled=sampled)


def job_detector(spec: dict[str, Any]) -> dict[str, Any]:
    """Our detector alone on the sampled frames it runs on (every ``detection_stride``-th), in the
    analysis' chunks and thread layout (one single-threaded call per core at once, the fastest layout
    here); decoding is not timed."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from seetrek_torch import SeeTrekConfig
    from seetrek_torch.semantics.detector import Detector
    from seetrek_torch.runtime.threads import available_cores
    from seetrek_torch.video import open_video

    config = SeeTrekConfig().replace(**spec["overrides"])
    clock = Clock()
    workers = config.detector_threads or available_cores()
    detector = clock.timed("setup", Detector, config.detector, size=config.detector_size,
                           confidence=config.confidence, iou=config.iou, threads=1)
    pool = ThreadPoolExecutor(workers)
    clock.timed("setup", lambda: list(pool.map(lambda _: detector.session, range(workers))))
    decode_s, sampled, detected, held = 0.0, 0, 0, []

    def detect() -> None:
        clock.timed("detect", lambda: list(pool.map(detector.class_sets, held)))
        held.clear()

    with torch.inference_mode(), open_video(spec["video"], reader=config.reader) as source:
        chunks = source.iter_sampled(config.interval, config.chunk_size)
        while True:
            began = time.perf_counter()
            chunk = next(chunks, None)
            decode_s += time.perf_counter() - began
            if chunk is None:
                break
            held.append(chunk[1][-sampled % config.detection_stride::config.detection_stride])  # as the analysis
            sampled += len(chunk[0])
            detected += len(held[-1])
            if len(held) * config.chunk_size >= READ_AHEAD:
                detect()
        detect()
    pool.shutdown()
    done = clock.result(sampled=sampled, detected=detected,
                        ms_per_frame=1000 * clock.stages.get("detect", 0.0) / max(detected, 1))
    done["wall_s"] -= decode_s
    done["untimed_decode_s"] = decode_s
    return done


JOBS = {"reference": job_reference, "ours": job_ours, "decode": job_decode, "scan": job_scan,
        "detector": job_detector}


def _status_mb(field: str) -> float | None:
    """A memory field of ``/proc/self/status`` in MB (Linux), else None."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _peak_rss_mb() -> float:
    """This process's peak resident set: ``VmHWM``, which exec resets, whereas ``ru_maxrss`` can carry the
    parent's peak over a vfork; ``ru_maxrss`` where there is no ``/proc``."""
    peak = _status_mb("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker(kind: str, spec: dict[str, Any], out: Path) -> int:
    load = os.getloadavg()[0]
    result = JOBS[kind](spec)
    result.update(peak_rss_mb=_peak_rss_mb(), load_before=load, load_after=os.getloadavg()[0])
    if "seetrek_torch" in sys.modules:  # the reference's job does not import the library (2 s, 43 MB)
        from seetrek_torch.runtime.cpu import kernel_choices

        result["kernels"] = kernel_choices()
    out.write_text(json.dumps(result))
    return 0


# ---------------------------------------------------------------------------------------------------------------
# The parent: video, jobs, runs, summary


def walk_sequence(seconds: float) -> "sequences.Sequence":
    """The rendered walk: ``smooth_path`` at two laps a minute, ``seconds`` long at the renders' frame rate."""
    from sequences import FPS, Sequence

    return Sequence("walk", "smooth", round(seconds * FPS), {"laps": LAPS_PER_MINUTE * seconds / 60})


def prepare_video(args: argparse.Namespace) -> dict[str, Any]:
    """The input video: ``--video``, or the cached render of the walk."""
    if args.video is not None:
        import av

        from seetrek_torch.video.streams import shown_stream

        with av.open(str(args.video)) as container:
            stream = shown_stream(container)
            return {"path": str(args.video), "rendered": False, "frames": stream.frames,
                    "fps": float(stream.average_rate or 0), "size": [stream.height, stream.width]}
    from sequences import FPS, render

    walk = walk_sequence(args.seconds)
    frames = walk.num_frames
    print(f"video: {frames} frames at {args.size[1]}x{args.size[0]} (rendered once, then cached in {args.cache_dir})",
          file=sys.stderr)
    began = time.perf_counter()
    rendered, cached = render(walk, frames, args.size, root=args.cache_dir)
    return {"path": str(rendered.video), "rendered": True, "cached": cached, "render_s": time.perf_counter() - began,
            "frames": frames, "fps": FPS, "size": list(args.size), "laps": walk.params["laps"]}


def build_jobs(args: argparse.Namespace, video: str) -> dict[str, tuple[str, dict[str, Any]]]:
    """Job name -> (kind, spec)."""
    from seetrek_torch import SeeTrekConfig
    from seetrek_torch.semantics.detector_build import _source_weights

    paper, fast = SeeTrekConfig(), SeeTrekConfig().replace(**args.fast_overrides)
    jobs: dict[str, tuple[str, dict[str, Any]]] = {}
    if "reference" in args.methods:
        jobs["reference"] = ("reference", {"video": video, "interval": paper.interval, "keyframes": paper.keyframes,
                                           "weights": str(_source_weights())})
    if "paper" in args.methods:
        jobs["ours paper"] = ("ours", {"video": video, "overrides": {}})
    if "fast" in args.methods:
        jobs["ours fast"] = ("ours", {"video": video, "overrides": args.fast_overrides})
    if "images" in args.methods:
        jobs["ours paper images"] = ("ours", {"video": str(frames_folder(Path(video), args.cache_dir)), "overrides": {}})
    if "floor" in args.methods:
        for config, overrides in ((paper, {}), (fast, args.fast_overrides)):
            jobs.setdefault(f"decode N={config.interval}", ("decode", {"video": video, "interval": config.interval}))
            jobs.setdefault(f"scan N={config.interval}", ("scan", {"video": video, "overrides": overrides}))
            jobs.setdefault(detector_job(config), ("detector", {"video": video, "overrides": overrides}))
    return jobs


def frames_folder(video: Path, cache_dir: Path) -> Path:
    """The frames of ``video`` as JPEG images ``000000.jpg``, ``000001.jpg``, ... in ``cache_dir``, written once
    (a folder per video path, size and modification time; complete once its ``done`` file is there)."""
    import hashlib

    import av
    from PIL import Image

    from seetrek_torch.video.streams import shown_stream

    stat = video.stat()
    key = hashlib.sha256(f"{video.resolve()} {stat.st_size} {stat.st_mtime_ns} {JPEG_QUALITY}".encode()).hexdigest()[:16]
    folder = cache_dir / f"frames-{key}"
    if (folder / "done").exists():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    began = time.perf_counter()
    with av.open(str(video)) as container:
        for number, frame in enumerate(container.decode(shown_stream(container))):
            Image.fromarray(frame.to_ndarray(format="rgb24")).save(folder / f"{number:06d}.jpg", quality=JPEG_QUALITY)
    (folder / "done").write_text(f"{number + 1} frames of {video}, written in {time.perf_counter() - began:.0f} s\n")
    return folder


def detector_job(config) -> str:
    """Name of the detector-floor job of a configuration: its input size, interval and detection stride."""
    stride = f" every {config.detection_stride}" if config.detection_stride > 1 else ""
    return f"detector {config.detector_size} N={config.interval}{stride}"


PROBE_STEPS = 2_000_000  # ~0.1-0.2 s of one core on these machines
SLOW_PROBE = 1.3  # a job whose probe took this many times the median probe ran in a slow stretch


def speed_probe_ms() -> float:
    """Milliseconds of a fixed pure-Python loop on one core. Run just before each job, it shows the stretches
    in which the machine runs slower at the same load (other guests on its host): NOTES.md entry 44."""
    start, total = time.perf_counter(), 0
    for step in range(PROBE_STEPS):
        total += step * step
    return 1000 * (time.perf_counter() - start)


def slow_stretches(runs: dict[str, list[dict[str, Any]]]) -> list[str]:
    """The report's lines on the speed probe: its spread, and the runs that met a slow stretch."""
    probes = [run["probe_ms"] for found in runs.values() for run in found]
    median = statistics.median(probes)
    slow = [f"{name} run {number + 1} ({run['probe_ms'] / median:.2f}x)" for name, found in runs.items()
            for number, run in enumerate(found) if run["probe_ms"] > SLOW_PROBE * median]
    return [f"speed probe before each job (a fixed pure-Python loop on one core): median {median:.0f} ms, "
            f"{min(probes):.0f}-{max(probes):.0f} ms; over {SLOW_PROBE}x the median: {', '.join(slow) or 'none'}"]


def run_job(kind: str, spec: dict[str, Any], env: dict[str, str], folder: Path) -> dict[str, Any]:
    out = folder / "job.json"
    out.unlink(missing_ok=True)
    probe = speed_probe_ms()
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, "--spec", json.dumps(spec),
               "--worker-out", str(out)]
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        raise RuntimeError(f"{kind} job failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    result = json.loads(out.read_text())
    result["probe_ms"] = probe
    if kind == "reference":
        reference_keyframes(result, spec["keyframes"])
    return result


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over runs (peak RSS: the largest); the keyframes of the first run, and whether all runs agree."""
    first = runs[0]
    stages = {key: statistics.median(run["stages"].get(key, 0.0) for run in runs) for key in first["stages"]}
    summary = {"wall_s": statistics.median(run["wall_s"] for run in runs),
               "cpu_s": statistics.median(run["cpu_s"] for run in runs),
               "peak_rss_mb": max(run["peak_rss_mb"] for run in runs), "stages": stages,
               "wall_runs": [run["wall_s"] for run in runs], "peak_rss_runs": [run["peak_rss_mb"] for run in runs],
               "probe_ms_runs": [run["probe_ms"] for run in runs]}
    for key in ("frames", "sampled", "detected", "error", "keyframes", "keyframe_classes", "keyframes_as_called",
                "keyframe_classes_as_called", "outputs", "config", "untimed_decode_s", "rss_imports_mb",
                *PER_FRAME):
        if key in first:
            summary[key] = first[key]
    if "ms_per_frame" in first:
        summary["ms_per_frame"] = statistics.median(run["ms_per_frame"] for run in runs)
    if "keyframes" in first:
        summary["keyframes_stable"] = all(run["keyframes"] == first["keyframes"] for run in runs)
    return summary


def explain_agreement(results: dict[str, Any], tolerance: int, keyframes: int) -> dict[str, Any]:
    """Where keyframe disagreement comes from: the detectors (class sets frame by frame) or the selection rules
    (our Balanced-TopK run on the reference's detections)."""
    from seetrek_torch.semantics.selection import balanced_topk

    ref = results["reference"]
    theirs = {frame: set(names) for frame, names in ref["detections"]}
    frames = sorted(theirs)
    ours_on_theirs = [frames[i] for i in balanced_topk([frozenset(theirs[f]) for f in frames], keyframes)]
    found = {"our_selection_on_reference_detections": ours_on_theirs,
             "vs_reference_keyframes": keyframe_agreement(ours_on_theirs, [sorted(theirs[f]) for f in ours_on_theirs],
                                                          ref["keyframes"], ref["keyframe_classes"], tolerance)}
    for name in ("ours paper", "ours fast"):
        if name not in results:
            continue
        ours = {int(frame): set(names) for frame, names in results[name]["class_sets"].items()}
        common = sorted(set(ours) & set(theirs))
        jaccards = [len(ours[f] & theirs[f]) / len(ours[f] | theirs[f]) if ours[f] | theirs[f] else 1.0
                    for f in common]
        found[name] = {
            "frames_compared": len(common),
            "class_sets_equal_share": sum(ours[f] == theirs[f] for f in common) / max(len(common), 1),
            "mean_frame_jaccard": statistics.fmean(jaccards) if jaccards else None,
            "vs_our_selection_on_reference_detections": keyframe_agreement(
                results[name]["keyframes"], results[name]["keyframe_classes"], ours_on_theirs,
                [sorted(theirs[f]) for f in ours_on_theirs], tolerance)}
    return found


def floors(results: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Floor of each configuration: decode + its detector, each measured alone."""
    from seetrek_torch import SeeTrekConfig

    found = {}
    for name, overrides in (("paper", {}), ("fast", args.fast_overrides)):
        config = SeeTrekConfig().replace(**overrides)
        decode, detector = results.get(f"decode N={config.interval}"), results.get(detector_job(config))
        if decode and detector:
            found[name] = {"wall_s": decode["wall_s"] + detector["wall_s"], "decode_s": decode["wall_s"],
                           "detector_s": detector["wall_s"], "detector": detector_job(config)}
    return found


def _ratio(numerator: dict | None, denominator: dict | None) -> float | None:
    if not numerator or not denominator or not denominator["wall_s"]:
        return None
    return numerator["wall_s"] / denominator["wall_s"]


def ratios(results: dict[str, Any], floor: dict[str, Any], interval: int) -> dict[str, float | None]:
    ref, paper, fast = results.get("reference"), results.get("ours paper"), results.get("ours fast")
    return {"reference / ours paper": _ratio(ref, paper), "reference / ours fast": _ratio(ref, fast),
            "ours paper / floor paper": _ratio(paper, floor.get("paper")),
            "ours fast / floor fast": _ratio(fast, floor.get("fast")),
            "ours paper images / ours paper": _ratio(results.get("ours paper images"), paper),
            "our scan / raw decode": _ratio(results.get(f"scan N={interval}"), results.get(f"decode N={interval}"))}


STAGE_NAMES = {"orb_matching": "orb+match", "essential_pose": "E+pose", "analyze.wait_detector": "analyze.wait_det",
               "analyze.wait_reader": "analyze.wait_read"}


def _stages(row: dict[str, Any]) -> str:
    return ", ".join(f"{STAGE_NAMES.get(k, k)} {v:.1f}" for k, v in row["stages"].items())


def table(results: dict[str, Any], floor: dict[str, Any], agreement: dict[str, Any], runs: int) -> str:
    header = (f"{'method':<18}{'wall s':>8}{'cpu s':>8}{'RSS MB':>8}{'import':>8}{'kf +-N':>8}{'Jacc.':>7}"
              f"  per-stage s (median of {runs})")
    lines = [header, "-" * len(header)]
    for name, row in results.items():
        agree = agreement.get(name)
        kf = f"{agree['matched']}/{agree['of']}" if agree else ""
        jaccard = f"{agree['mean_jaccard']:.2f}" if agree and agree["mean_jaccard"] is not None else ""
        note = _stages(row)
        if "ms_per_frame" in row:
            note += f"  ({row['ms_per_frame']:.1f} ms/frame)"
        if row.get("error"):
            note += f"  ERROR {row['error'][:80]}"
        imports = f"{row['rss_imports_mb']:.0f}" if row.get("rss_imports_mb") is not None else ""
        lines.append(f"{name:<18}{row['wall_s']:>8.1f}{row['cpu_s']:>8.1f}{row['peak_rss_mb']:>8.0f}{imports:>8}"
                     f"{kf:>8}{jaccard:>7}  {note}")
    for name, row in floor.items():
        lines.append(f"{'floor ' + name:<18}{row['wall_s']:>8.1f}{'':>8}{'':>8}{'':>8}{'':>8}{'':>7}  decode "
                     f"{row['decode_s']:.1f} + {row['detector']} {row['detector_s']:.1f}")
    return "\n".join(lines)


def _check(ok: bool) -> str:
    return "ok" if ok else "MISS"


def targets(results: dict[str, Any], ratio: dict[str, Any], agreement: dict[str, Any], size: tuple[int, int]) -> list[str]:
    """The speed and memory targets (issue 18's, on every CPU kind), where this run measured them. Keyframe
    agreement with the reference is reported, not a target: bench_selection.py's comparison with our own paper
    settings is the measure."""
    lines = []
    for key, bound, better in (("reference / ours paper", 4.5, "higher"), ("reference / ours fast", 10.0, "higher"),
                               ("ours paper / floor paper", 1.25, "lower"), ("ours fast / floor fast", None, None),
                               ("ours paper images / ours paper", None, None),
                               ("our scan / raw decode", None, None)):
        value = ratio.get(key)
        if value is None:
            continue
        verdict = "" if bound is None else (f"  ({_check(value >= bound)} >= {bound:g}x)" if better == "higher"
                                            else f"  ({_check(value <= bound)} <= {bound:g}x)")
        lines.append(f"  {key}: {value:.2f}x{verdict}")
    fast = agreement.get("ours fast")
    if fast:
        lines.append(f"  ours fast keyframe agreement: {fast['matched']}/{fast['of']} (reported, not a target)")
    limit = 2500 if max(size) > 640 else 1500
    for name in ("ours paper", "ours fast"):
        if name in results:
            rss = results[name]["peak_rss_mb"]
            lines.append(f"  {name} peak RSS: {rss:.0f} MB  ({_check(rss <= limit)} <= {limit})")
    return lines


def _machine(kernels: str) -> dict[str, Any]:
    """The CPU and the kernel choices of our library under ``--kernels`` (as the jobs saw them)."""
    from seetrek_torch.runtime.cpu import cpu_info

    return {"cpu": cpu_info().to_dict(), "kernels_requested": kernels, "environment": KERNEL_ENVIRONMENTS[kernels]}


def default_json(kernels: str, methods: list[str]) -> Path:
    """``results/pipeline-<cpu kind>[-kernels-avx2][-<methods>].json``: named by the CPU and the kernels it ran with,
    and by the methods where they are not the default ones (a partial run never overwrites the full one)."""
    from seetrek_torch.runtime.cpu import cpu_info

    forced = "" if kernels == "auto" else f"-kernels-{kernels}"
    subset = "" if sorted(methods) == sorted(DEFAULT_METHODS) else "-" + "-".join(methods)
    return HERE / "results" / f"pipeline-{cpu_kind(cpu_info().to_dict())}{forced}{subset}.json"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--video", type=Path, help="a video file instead of the rendered walk")
    parser.add_argument("--size", type=parse_size, default=(480, 640), help="WxH of the rendered walk (640x480)")
    parser.add_argument("--minutes", type=float, default=2.0, help="length of the rendered walk (2)")
    parser.add_argument("--runs", type=int, default=3, help="runs of every job; wall times are medians (3)")
    parser.add_argument("--fast-overrides", type=json.loads, default=None,
                        help="SeeTrekConfig overrides of the fast profile, as JSON (default: the library's "
                             "PROFILES['fast'])")
    parser.add_argument("--methods", help=f"comma-separated subset of {','.join(METHODS)} (default "
                                          f"{','.join(DEFAULT_METHODS)}; --smoke: all)")
    parser.add_argument("--cache-dir", type=Path,
                        help="where renders are cached (default $SEETREK_CACHE_DIR/bench, else "
                             "~/.cache/seetrek_torch/bench); the detector is found as usual")
    parser.add_argument("--kernels", choices=sorted(KERNEL_ENVIRONMENTS), default="auto",
                        help="auto: the kernels each library picks for this CPU; avx2: those of an AVX2-only CPU")
    parser.add_argument("--smoke", action="store_true",
                        help=f"CI mode: {SMOKE_SECONDS:g} s at {SMOKE_SIZE[1]}x{SMOKE_SIZE[0]}, 1 run, every method")
    parser.add_argument("--json", type=Path,
                        help="results file (default results/pipeline-<cpu kind>.json, with -kernels-avx2 before the "
                             "suffix under --kernels avx2: a run on one CPU never overwrites another's; smoke: in the "
                             "cache dir)")
    parser.add_argument("--worker", choices=sorted(JOBS), help=argparse.SUPPRESS)
    parser.add_argument("--spec", type=json.loads, help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.fast_overrides is None and not args.worker:
        # The fast profile (every 8th frame, the detector at 320, a quarter of the odometry's pixels); what
        # it costs in class sets and keyframes is what the agreement columns report. Imported here so
        # that the jobs' processes import only what they measure.
        from seetrek_torch.config import PROFILES

        args.fast_overrides = PROFILES["fast"]
    if args.worker:
        return args
    args.methods = args.methods.split(",") if args.methods else list(METHODS if args.smoke else DEFAULT_METHODS)
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    if not isinstance(args.fast_overrides, dict):
        parser.error("--fast-overrides must be a JSON object of SeeTrekConfig fields")
    if args.runs < 1 or args.minutes <= 0:
        parser.error("--runs must be >= 1 and --minutes > 0")
    if args.video is not None and not args.video.is_file():
        parser.error(f"--video {args.video}: no such file")
    args.seconds = args.minutes * 60
    if args.cache_dir is None:
        from sequences import cache_dir

        args.cache_dir = cache_dir()
    if args.smoke:
        args.seconds, args.size, args.runs = SMOKE_SECONDS, SMOKE_SIZE, 1
    if args.json is None:
        args.json = args.cache_dir / "pipeline-smoke.json" if args.smoke else default_json(args.kernels, args.methods)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        return worker(args.worker, args.spec, args.worker_out)
    from seetrek_torch import SeeTrekConfig

    paper = SeeTrekConfig()
    fast = paper.replace(**args.fast_overrides)  # fails early on an unknown or invalid override
    print(f"fast profile: {json.dumps(args.fast_overrides)}", file=sys.stderr)
    started, load_start, source_start = time.perf_counter(), os.getloadavg(), source_state()
    video = prepare_video(args)
    jobs = build_jobs(args, video["path"])
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in jobs}
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as folder:
        # their tool as it runs on a machine without a network: no downloads, no settings in the home folder
        env = {**os.environ, "YOLO_OFFLINE": "True", "YOLO_AUTOINSTALL": "False",
               "YOLO_CONFIG_DIR": str(Path(folder) / "ultralytics"), **KERNEL_ENVIRONMENTS[args.kernels]}
        for run in range(args.runs):
            for name, (kind, spec) in jobs.items():
                runs[name].append(run_job(kind, spec, env, Path(folder)))
                last = runs[name][-1]
                print(f"  run {run + 1}/{args.runs} {name}: {last['wall_s']:.1f} s, {last['peak_rss_mb']:.0f} MB, "
                      f"load {last['load_before']:.1f}, probe {last['probe_ms']:.0f} ms", file=sys.stderr)
    results = {name: summarize(found) for name, found in runs.items()}
    floor = floors(results, args)
    ratio = ratios(results, floor, paper.interval)
    ref = results.get("reference")
    agreement, as_called = {}, {}
    if ref and ref.get("keyframes"):
        for name in ("ours paper", "ours fast"):
            if name in results:
                row = results[name]
                agreement[name] = keyframe_agreement(row["keyframes"], row["keyframe_classes"], ref["keyframes"],
                                                     ref["keyframe_classes"], paper.interval)
                as_called[name] = keyframe_agreement(row["keyframes"], row["keyframe_classes"],
                                                     ref["keyframes_as_called"], ref["keyframe_classes_as_called"],
                                                     paper.interval)
    explained = explain_agreement(results, paper.interval, paper.keyframes) if "detections" in (ref or {}) else {}
    for row in [*results.values(), *(run for found in runs.values() for run in found)]:
        for key in PER_FRAME:
            row.pop(key, None)
    first = next(iter(results.values()))
    machine = _machine(args.kernels)
    job_kernels = {name: found[0]["kernels"] for name, found in runs.items() if "kernels" in found[0]}
    frames, size = first.get("frames"), tuple(video.get("size") or args.size)
    cpu = machine["cpu"]
    numbers = f" family {cpu['family']} model {cpu['model_number']}" if cpu.get("family") is not None else ""
    changed = " with uncommitted changes" if source_start["uncommitted_changes"] else ""
    report = [f"python benchmarks/bench_pipeline.py {' '.join(args.argv)}, commit {source_start['commit']}{changed}",
              f"{Path(video['path']).name}: {frames} frames, {size[1]}x{size[0]}, N={paper.interval}, "
              f"K={paper.keyframes}, {args.runs} run(s); fast profile {json.dumps(args.fast_overrides)}; load average "
              f"{load_start[0]:.1f} at the start on {os.cpu_count()} cores",
              f"CPU: {cpu['model']}{numbers}, {cpu['cores']} cores, flags {' '.join(cpu['flags'])}; "
              f"kernels {args.kernels}: {json.dumps(job_kernels)}",
              table(results, floor, agreement, args.runs), *slow_stretches(runs),
              "", "ratios and issue 4 targets:", *targets(results, ratio, agreement, size)]
    if ref and ref.get("keyframes_as_called") != ref.get("keyframes"):
        report += ["", f"note: their call site passes the number of detected frames ({ref.get('detected')}) as "
                   f"max_frame, which restricts the reference's keyframes to the first {ref.get('detected')} source "
                   f"frames: {ref.get('keyframes_as_called')} instead of {ref.get('keyframes')}"]
    if explained:
        on_theirs = explained["vs_reference_keyframes"]
        report += ["", "why keyframes differ:",
                   f"  our Balanced-TopK on the reference's detections: {on_theirs['matched']}/{on_theirs['of']} of "
                   f"the reference's keyframes (the selection rules alone)"]
        for name in ("ours paper", "ours fast"):
            if name in explained:
                row = explained[name]
                same = row["vs_our_selection_on_reference_detections"]
                share = 100 * row["class_sets_equal_share"]
                report.append(f"  {name}: class sets equal to Ultralytics' on {share:.0f}% "
                              f"of {row['frames_compared']} frames (mean Jaccard {row['mean_frame_jaccard']:.2f}); "
                              f"keyframes {same['matched']}/{same['of']} of our rule on their detections (the "
                              f"detectors alone)")
    source_end = source_state()
    if source_end["sources_sha256"] != source_start["sources_sha256"]:
        report += ["", f"WARNING: seetrek_torch/ changed during the run ({source_start} -> {source_end}): jobs "
                   "measured different code"]
    total_s = time.perf_counter() - started
    report += ["", f"total {total_s:.0f} s, load average {os.getloadavg()[0]:.1f} at the end"]
    print("\n".join(report))
    document = {
        "settings": {"runs": args.runs, "smoke": args.smoke, "interval": paper.interval, "keyframes": paper.keyframes,
                     "fast_overrides": args.fast_overrides, "fast_config": {k: getattr(fast, k) for k in args.fast_overrides},
                     "methods": args.methods, "laps_per_minute": LAPS_PER_MINUTE},
        "environment": {**versions(PACKAGES), "machine": machine, "job_kernels": job_kernels,
                        "load_average_start": list(load_start), "load_average_end": list(os.getloadavg()),
                        "source_start": source_start, "source_end": source_end},
        "video": video,
        "results": results,
        "floor": floor,
        "ratios": ratio,
        "agreement": agreement,
        "agreement_with_as_called": as_called,
        "agreement_explained": explained,
        "runs": runs,
        "total_s": total_s,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(document, indent=1) + "\n")
    args.json.with_suffix(".txt").write_text("\n".join(report) + "\n")
    print(f"wrote {args.json} and {args.json.with_suffix('.txt').name}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

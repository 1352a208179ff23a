"""Batch throughput: ``seetrek_torch.distributed.preprocess`` on the local engine and on Ray, 1 and 2 workers.

Run from the repository root with the venv's python (needs the ``ray`` extra)::

    python benchmarks/bench_batch.py [--videos 8] [--seconds 3] [--size 240x320] [--runs local:1,local:2,ray:1,ray:2]
                                     [--repeat 1] [--json PATH]
    python benchmarks/bench_batch.py --runs ray:2:1,ray:2:2 --repeat 2 --json auto   # one node against two

The videos are 3-second segments of a hand-held walk through the rendered room, rendered once and cached
outside the repository (``$SEETREK_CACHE_DIR/bench``). Each run is a fresh process, as a user's run would be:
its wall time includes starting the workers (importing torch, opening the onnxruntime session) and, for Ray,
``ray.init`` (reported apart; Ray is started by ``start_local_ray``, every address on loopback). A run
``ray:W:N`` starts a cluster of N nodes first (``LocalRayCluster``: ``ray start`` processes on 127.0.0.1, the
cores split among them; its start is reported as ``ray_init_s``) and joins it through ``ray_address``.
``worker_s_per_video`` is the workers' own time per video, without start-up; ``per_node`` the videos each
node did. With ``--repeat N`` each configuration runs N times and the fastest run is kept; numbers on a
shared machine are indicative. ``--json auto`` names the results by CPU (``results/batch-<cpu>.json``).
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from seetrek_torch import testing as synthetic
from seetrek_torch.runtime.cpu import machine_record
from seetrek_torch.distributed import LocalRayCluster, preprocess, read_records, start_local_ray
from seetrek_torch.geometry.intrinsics import default_intrinsics
from run_record import cpu_kind
from sequences import cache_dir

FPS = 30


def render_videos(count: int, seconds: float, size: tuple[int, int]) -> list[Path]:
    """``count`` walks of ``seconds`` each from different parts of one lap, cached by their settings."""
    frames = round(seconds * FPS)
    settings = json.dumps([count, frames, size, inspect.getsource(synthetic)])
    folder = cache_dir() / f"batch-{hashlib.sha256(settings.encode()).hexdigest()[:16]}"
    paths = [folder / f"walk_{n:02d}.mp4" for n in range(count)]
    if all(path.exists() for path in paths):
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    lap = count * frames
    rotations, centers = synthetic.smooth_path(lap)
    intrinsics = default_intrinsics(*size).float()
    for n, path in enumerate(paths):
        part = slice(n * frames, (n + 1) * frames)
        video = synthetic.render_room(rotations[part], centers[part], intrinsics, size, chunk_size=8)
        synthetic.write_video(video, path.with_suffix(".tmp.mp4"), fps=FPS)
        os.replace(path.with_suffix(".tmp.mp4"), path)
    return paths


def results_path(name: str) -> Path:
    """``benchmarks/results/<name>-<cpu>.json``: results named by the CPU they were measured on."""
    return Path(__file__).resolve().parent / "results" / f"{name}-{cpu_kind(machine_record()['cpu'])}.json"


def run_once(engine: str, workers: int, videos: list[str], nodes: int = 0) -> dict:
    """One run in this process: wall seconds of preprocess (and of starting Ray), worker seconds per video;
    ``nodes``: on a cluster of that many nodes started here (0: Ray as ``start_local_ray`` starts it)."""
    cores = len(os.sched_getaffinity(0))
    start = time.perf_counter()
    cluster = LocalRayCluster([cores // nodes] * nodes).start() if nodes else None
    if engine == "ray" and not nodes:
        start_local_ray(num_cpus=cores)
    ray_init = time.perf_counter() - start if engine == "ray" else 0.0
    try:
        with tempfile.TemporaryDirectory() as out:
            summary = preprocess(videos, out, engine=engine, workers=workers,
                                 ray_address=cluster.address if cluster else None)
            records = list(read_records(out).values())
    finally:
        if cluster:
            cluster.stop()
    assert summary.ok == len(videos), summary.failed
    sampled = sum(len(r["analysis"]["frame_indices"]) for r in records)
    return {"engine": engine, "workers": workers, "nodes": nodes or 1, "videos": len(videos),
            "wall_s": summary.seconds, "ray_init_s": round(ray_init, 2),
            "videos_per_s": round(len(videos) / summary.seconds, 3),
            "sampled_frames_per_s": round(sampled / summary.seconds, 1),
            "worker_s_per_video": round(sum(r["seconds"] for r in records) / len(records), 2),
            "per_node": summary.by_worker}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--size", default="240x320", help="HxW")
    parser.add_argument("--runs", default="local:1,local:2,ray:1,ray:2", help="engine:workers[:nodes],...")
    parser.add_argument("--repeat", type=int, default=1, help="runs per configuration; the fastest is kept")
    parser.add_argument("--json", default=None, help="PATH, or 'auto': results/batch-<cpu>.json")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)  # engine:workers[:nodes], in a child
    args = parser.parse_args()
    size = tuple(int(s) for s in args.size.split("x"))
    videos = [str(p) for p in render_videos(args.videos, args.seconds, size)]
    if args.one:
        engine, workers, *nodes = args.one.split(":")
        print(json.dumps(run_once(engine, int(workers), videos, int(nodes[0]) if nodes else 0)))
        return
    rows = []
    for run in args.runs.split(","):
        tries = []
        for _ in range(args.repeat):
            child = subprocess.run([sys.executable, __file__, "--one", run, "--videos", str(args.videos), "--seconds",
                                    str(args.seconds), "--size", args.size], capture_output=True, text=True, check=True)
            tries.append(json.loads(child.stdout.strip().splitlines()[-1]))
        rows.append(min(tries, key=lambda row: row["wall_s"]))
    header = ("engine", "workers", "nodes", "videos", "wall_s", "ray_init_s", "videos_per_s", "sampled_frames_per_s",
              "worker_s_per_video", "per_node")
    print(f"{args.videos} videos of {args.seconds:g} s at {size[1]}x{size[0]}, {FPS} fps (every 4th frame analysed); "
          f"{len(os.sched_getaffinity(0))} cores, torch {torch.__version__}")
    print(" | ".join(header))
    for row in rows:
        print(" | ".join(str(row[h]) for h in header))
    if args.json:
        environment = {"python": platform.python_version(), "torch": torch.__version__,
                       "cores": len(os.sched_getaffinity(0)), "platform": platform.platform(),
                       "machine_record": machine_record()}
        settings = {key: value for key, value in vars(args).items() if key not in ("json", "one")}
        path = results_path("batch") if args.json == "auto" else Path(args.json)
        path.write_text(json.dumps({"settings": settings, "environment": environment, "results": rows}, indent=1))


if __name__ == "__main__":
    main()

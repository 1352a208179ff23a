"""Benchmark sequences: camera paths in the rendered room, rendered once to mp4 with exact ground truth.

Every sequence is a definition (a small JSON-able dict); the render of a definition is cached outside the
repository, in ``$SEETREK_CACHE_DIR/bench`` (else ``~/.cache/seetrek_torch/bench``), under the sha256 of the
definition, the render settings and the renderer's source, so that changing any of them re-renders.

The two hand-held sequences replay real camera motion: TUM RGB-D motion-capture ground truth (``data/``,
see ``data/README.md``), resampled to the video's frame rate and placed inside the room by
:func:`place_in_room`.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from seetrek_torch import testing as synthetic
from seetrek_torch.geometry.intrinsics import default_intrinsics
from seetrek_torch.testing import (ROOM_MAX, ROOM_MIN, pan_path, read_tum_trajectory, render_room, smooth_path,
                                     static_path)

__all__ = ["Sequence", "SEQUENCES", "SMOKE_SEQUENCES", "Render", "cache_dir", "camera_path", "place_in_room", "render"]

DATA = Path(__file__).resolve().parent / "data"
FPS = 30
CRF = 20
# Cameras keep this far from the walls (x, z) and from the floor and ceiling (y), in metres.
MARGIN = (0.4, 0.3, 0.4)
# A mocap dropout longer than this inside a window would be bridged by a made-up straight motion.
MAX_GAP_S = 0.15


@dataclass(frozen=True)
class Sequence:
    """One benchmark sequence.

    Attributes:
        name: short id, used on the command line and in the results.
        kind: ``"tum"``, ``"smooth"``, ``"pan"`` or ``"static"``.
        num_frames: frames at ``FPS``.
        params: keyword arguments of the path (see :func:`camera_path`).
        degenerate: the camera centre never moves (pure rotation or static), so no ATE, only drift.
    """

    name: str
    kind: str
    num_frames: int
    params: dict[str, Any] = field(default_factory=dict)
    degenerate: bool = False

    def definition(self, num_frames: int, size: tuple[int, int]) -> dict[str, Any]:
        """Everything the render depends on, as JSON-able values."""
        definition = {"kind": self.kind, "num_frames": num_frames, "params": self.params, "size": list(size),
                      "fps": FPS, "crf": CRF, "margin": list(MARGIN)}
        if self.kind == "tum":
            definition["tum_sha256"] = hashlib.sha256((DATA / self.params["file"]).read_bytes()).hexdigest()
        return definition


SEQUENCES = {
    sequence.name: sequence
    for sequence in (
        # freiburg1_xyz: a Kinect held over a desk, moved along its axes with little rotation, looking 43
        # degrees down; here its mean view faces the front wall from the middle of the room.
        Sequence("tum_fr1_xyz", "tum", 900, {"file": "freiburg1_xyz-groundtruth.txt", "start_s": 0.0,
                                             "heading_degrees": 0.0, "target": [0.0, 0.0, 0.0]}),
        # freiburg2_desk: a slow walk half around a desk, turning +-50 degrees. The window starts after
        # the mocap dropouts of the first 46 s (up to 12 s long); its mean view faces the left wall.
        Sequence("tum_fr2_desk", "tum", 900, {"file": "fr2_desk_groundtruth.txt", "start_s": 46.5,
                                              "heading_degrees": -90.0, "target": [0.6, 0.0, 0.0]}),
        Sequence("smooth", "smooth", 600, {"laps": 1.0}),
        Sequence("pan", "pan", 600, {"start_degrees": -90.0, "sweep_degrees": 180.0}, degenerate=True),
        Sequence("static", "static", 600, {"yaw_degrees": 0.0, "pitch_degrees": 5.0}, degenerate=True),
        # 3.5x the smooth walk's speed per frame (one lap per 600 frames there): ~5.6 cm and ~2 deg a frame.
        Sequence("fast", "smooth", 600, {"laps": 3.5}),
    )
}

# CI smoke run: two tiny sequences at 320x240.
SMOKE_SEQUENCES = ("tum_fr1_xyz", "smooth")
SMOKE_FRAMES = 40
SMOKE_SIZE = (240, 320)


def cache_dir() -> Path:
    """Where renders are kept: ``$SEETREK_CACHE_DIR/bench``, else ``~/.cache/seetrek_torch/bench``."""
    root = os.environ.get("SEETREK_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "seetrek_torch") / "bench"


def resample_tum(path: Path, start_s: float, num_frames: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory at ``fps`` from ``start_s`` seconds after its first pose, by timestamp.

    Rotations are interpolated with slerp, positions linearly.

    Returns:
        camera-to-world rotations ``(T, 3, 3)`` and centres ``(T, 3)`` float64, in the mocap frame.
    """
    stamps, rotations, centers = read_tum_trajectory(path)
    # the files round stamps to 0.1 ms, so a few repeat: keep the first pose of each stamp
    keep = np.concatenate([[True], np.diff(stamps.numpy()) > 0])
    stamps, rotations, centers = stamps.numpy()[keep], rotations.double().numpy()[keep], centers.double().numpy()[keep]
    times = stamps[0] + start_s + np.arange(num_frames) / fps
    if times[-1] > stamps[-1]:
        raise ValueError(f"{path.name}: {num_frames} frames from {start_s} s run past its end "
                         f"({stamps[-1] - stamps[0]:.1f} s)")
    inside = (stamps >= times[0]) & (stamps <= times[-1])
    gaps = np.diff(stamps[inside])
    if gaps.size and gaps.max() > MAX_GAP_S:
        raise ValueError(f"{path.name}: a {gaps.max():.2f} s mocap dropout lies inside the window")
    slerp = Slerp(stamps, Rotation.from_matrix(rotations))
    positions = np.stack([np.interp(times, stamps, centers[:, axis]) for axis in range(3)], 1)
    return slerp(times).as_matrix(), positions


def place_in_room(rotations: np.ndarray, centers: np.ndarray, heading_degrees: float,
                  target: list[float]) -> tuple[np.ndarray, np.ndarray, float]:
    """Put a mocap-frame trajectory (z up, OpenCV camera axes) into the room (y down).

    The mocap z axis becomes the room's -y, then the path turns about the vertical so that its mean view
    direction has yaw ``heading_degrees`` (0 faces the front wall, +z; 90 the right wall, +x) and shifts so
    that its mean centre lies at ``target``. If a centre would then come closer than ``MARGIN`` to a wall,
    the positions shrink about ``target`` just enough (the returned scale; 1 means none).

    Returns:
        rotations ``(T, 3, 3)``, centres ``(T, 3)`` (camera-to-world, room frame) and the position scale.
    """
    z_up_to_y_down = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    forward = (z_up_to_y_down @ rotations)[:, :, 2].mean(0)
    turn = math.radians(heading_degrees) - math.atan2(forward[0], forward[2])
    yaw = np.array([[math.cos(turn), 0.0, math.sin(turn)], [0.0, 1.0, 0.0], [-math.sin(turn), 0.0, math.cos(turn)]])
    to_room = yaw @ z_up_to_y_down
    offsets = (centers - centers.mean(0)) @ to_room.T
    target = np.asarray(target, dtype=np.float64)
    low, high = np.array(ROOM_MIN) + MARGIN - target, np.array(ROOM_MAX) - MARGIN - target
    if np.any(low >= 0) or np.any(high <= 0):
        raise ValueError(f"target {target.tolist()} is not inside the room with margin {MARGIN}")
    # largest s <= 1 with low <= s * offset <= high on every axis
    limits = np.where(offsets > 0, high / np.where(offsets > 0, offsets, 1), low / np.where(offsets < 0, offsets, -1))
    scale = float(min(1.0, limits[offsets != 0].min(initial=1.0)))
    return to_room @ rotations, target + scale * offsets, scale


def camera_path(sequence: Sequence, num_frames: int) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Ground-truth camera-to-world rotations ``(T, 3, 3)`` and centres ``(T, 3)`` float32, plus notes."""
    p = sequence.params
    if sequence.kind == "tum":
        rotations, centers = resample_tum(DATA / p["file"], p["start_s"], num_frames, FPS)
        rotations, centers, scale = place_in_room(rotations, centers, p["heading_degrees"], p["target"])
        return torch.from_numpy(rotations).float(), torch.from_numpy(centers).float(), {"position_scale": scale}
    if sequence.kind == "smooth":
        # the lap count is per sequence.num_frames, so a shorter run is a prefix of the same walk
        rotations, centers = smooth_path(sequence.num_frames, laps=p["laps"])
        return rotations[:num_frames], centers[:num_frames], {}
    if sequence.kind == "pan":
        rotations, centers = pan_path(sequence.num_frames, **p)
        return rotations[:num_frames], centers[:num_frames], {}
    if sequence.kind == "static":
        rotations, centers = static_path(num_frames, **p)
        return rotations, centers, {}
    raise ValueError(f"unknown sequence kind {sequence.kind!r}")


@dataclass(frozen=True)
class Render:
    """A rendered sequence on disk: ``video`` (mp4), ``groundtruth`` (TUM, camera-to-world) and ``meta``."""

    video: Path
    groundtruth: Path
    meta: dict[str, Any]

    @property
    def intrinsics(self) -> torch.Tensor:
        """The true camera matrix (3, 3) float64."""
        return torch.tensor(self.meta["intrinsics"], dtype=torch.float64)


def _renderer_hash() -> str:
    """Of the code that makes a render: the room, the camera paths and the video writer."""
    sources = (inspect.getsource(module) for module in (synthetic.room, synthetic.camera_paths, synthetic.files))
    return hashlib.sha256("".join(sources).encode()).hexdigest()[:16]


def render(sequence: Sequence, num_frames: int | None = None, size: tuple[int, int] = (480, 640),
           root: Path | None = None) -> tuple[Render, bool]:
    """The cached render of ``sequence`` (its first ``num_frames`` frames), rendering it if missing.

    Returns:
        the render and whether it came from the cache.
    """
    num_frames = min(num_frames or sequence.num_frames, sequence.num_frames)
    definition = {**sequence.definition(num_frames, size), "renderer": _renderer_hash()}
    key = hashlib.sha256(json.dumps(definition, sort_keys=True).encode()).hexdigest()[:16]
    folder = (root or cache_dir()) / f"{sequence.name}-{key}"
    result = Render(folder / "video.mp4", folder / "groundtruth.txt", {})
    meta_path = folder / "meta.json"
    if meta_path.exists() and result.video.exists() and result.groundtruth.exists():
        return Render(result.video, result.groundtruth, json.loads(meta_path.read_text())), True
    folder.mkdir(parents=True, exist_ok=True)
    rotations, centers, notes = camera_path(sequence, num_frames)
    intrinsics = default_intrinsics(*size)
    # a second at a time, so raw frames never pile up in memory
    chunks = (render_room(rotations[i:i + FPS], centers[i:i + FPS], intrinsics.float(), size)
              for i in range(0, num_frames, FPS))
    partial = folder / "video.partial.mp4"
    synthetic.write_video(chunks, partial, fps=FPS, crf=CRF)
    synthetic.write_tum_trajectory(result.groundtruth, torch.arange(num_frames, dtype=torch.float64) / FPS,
                                   rotations, centers)
    meta = {"sequence": sequence.name, "definition": definition, "intrinsics": intrinsics.tolist(), **notes}
    partial.replace(result.video)
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    return Render(result.video, result.groundtruth, meta), False

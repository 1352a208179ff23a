"""Trajectory images: the bird's-eye view and the 3D path, time-coloured, as uint8 tensors."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Line3DCollection

from .colors import viridis
from .prompt import object_numbers

__all__ = ["render_bev", "render_trajectory_3d", "object_labels"]

_DPI = 100


def object_labels(objects: Sequence) -> list[str]:
    """``"cat 1"``, ``"cat 2"``, ``"cup 1"``...: each instance's class, numbered per class in order (as in the prompt)."""
    labels = [instance.label for instance in objects]
    return [f"{label} {number}" for label, number in zip(labels, object_numbers(labels))]


def _object_points(objects: Sequence) -> np.ndarray:
    return np.array([o.position.double().numpy() for o in objects]).reshape(-1, 3)


def _figure(size: tuple[int, int]) -> Figure:
    height, width = size
    return Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)


def _to_tensor(fig: Figure) -> torch.Tensor:
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return torch.from_numpy(rgba[..., :3].copy()).permute(2, 0, 1).contiguous()


def _runs(points: np.ndarray, colors: np.ndarray, max_runs: int = 150) -> tuple[list, np.ndarray]:
    """The path (M, d) as at most ``max_runs`` joined polylines, each with the colour of its middle.

    Matplotlib builds one Path object per segment; a 900-frame path drawn point to point spent half
    of the plotting time there, and 150 colour steps are indistinguishable from 900.
    """
    edges = np.unique(np.linspace(0, len(points) - 1, min(max_runs, len(points) - 1) + 1).round().astype(int))
    runs = [points[a : b + 1] for a, b in zip(edges[:-1], edges[1:])]
    return runs, colors[(edges[:-1] + edges[1:]) // 2]


def _colorbar(fig: Figure, ax, frame_numbers: Sequence[int], **kw) -> None:
    norm = Normalize(vmin=frame_numbers[0], vmax=max(frame_numbers[-1], frame_numbers[0] + 1))
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), ax=ax, **kw)
    bar.set_label("frame")


def render_bev(
    positions: torch.Tensor,
    frame_numbers: Sequence[int],
    keyframes: torch.Tensor,
    size: tuple[int, int],
    plane: str = "xz",
    objects: Sequence = (),
) -> torch.Tensor:
    """Top-down view of the camera path.

    Args:
        positions: (M, 3) camera centres in the first camera's frame (x right, y down, z forward).
        frame_numbers: M source frame numbers, for the colour bar and the keyframe labels.
        keyframes: (K,) long positions into the M frames to mark and label.
        size: (H, W) of the image.
        plane: ``"xz"`` (ground plane, forward up the page) or ``"xy"`` (the paper's literal X-Y plot).
        objects: object instances (``.label``, ``.position`` in the frame of ``positions``) to mark and label.

    Returns:
        (3, H, W) uint8 RGB.
    """
    p = positions.double().numpy()
    u, v = (p[:, 0], p[:, 2]) if plane == "xz" else (p[:, 0], p[:, 1])
    colors = viridis(torch.linspace(0, 1, len(p))).numpy()
    fig = _figure(size)
    ax = fig.add_subplot(1, 1, 1)
    if len(p) > 1:  # a single sampled frame has no path, only its marker
        runs, run_colors = _runs(np.c_[u, v], colors)
        ax.add_collection(LineCollection(runs, colors=run_colors, linewidths=2))
    k = keyframes.numpy()
    ax.scatter(u[k], v[k], c=colors[k], s=60, edgecolors="black", zorder=3)
    for i in k:
        ax.annotate(str(frame_numbers[i]), (u[i], v[i]), textcoords="offset points", xytext=(5, 5), fontsize=8)
    if len(objects):
        o = _object_points(objects)
        ou, ov = (o[:, 0], o[:, 2]) if plane == "xz" else (o[:, 0], o[:, 1])
        ax.scatter(ou, ov, marker="s", c="white", s=50, edgecolors="black", linewidths=1.5, zorder=4)
        for label, x, y in zip(object_labels(objects), ou, ov):
            ax.annotate(label, (x, y), textcoords="offset points", xytext=(6, -10), fontsize=9, fontweight="bold")
    ax.autoscale()
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.1)
    ax.set_xlabel("X (right)")
    ax.set_ylabel("Z (forward)" if plane == "xz" else "Y")
    ax.set_title("Camera trajectory (BEV)")
    _colorbar(fig, ax, frame_numbers, shrink=0.8)
    return _to_tensor(fig)


def render_trajectory_3d(
    positions: torch.Tensor, frame_numbers: Sequence[int], keyframes: torch.Tensor, size: tuple[int, int],
    objects: Sequence = (),
) -> torch.Tensor:
    """3D view of the camera path, up pointing up (the camera's -y).

    Args and returns as :func:`render_bev` (without ``plane``).
    """
    p = positions.double().numpy()
    x, y, z = p[:, 0], p[:, 2], -p[:, 1]
    colors = viridis(torch.linspace(0, 1, len(p))).numpy()
    fig = _figure(size)
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    points = np.c_[x, y, z]
    if len(p) > 1:
        runs, run_colors = _runs(points, colors)
        ax.add_collection3d(Line3DCollection(runs, colors=run_colors, linewidths=2))
    k = keyframes.numpy()
    ax.scatter(x[k], y[k], z[k], c=colors[k], s=40, edgecolors="black", depthshade=False)
    for i in k:
        ax.text(x[i], y[i], z[i], str(frame_numbers[i]), fontsize=7)
    extent = points
    if len(objects):
        o = _object_points(objects)
        ox, oy, oz = o[:, 0], o[:, 2], -o[:, 1]
        ax.scatter(ox, oy, oz, marker="s", c="white", s=40, edgecolors="black", linewidths=1.5, depthshade=False)
        for label, a, b, c in zip(object_labels(objects), ox, oy, oz):
            ax.text(a, b, c, label, fontsize=8, fontweight="bold")
        extent = np.r_[points, np.c_[ox, oy, oz]]
    lo, hi = extent.min(0), extent.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3) * 1.1
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_xlabel("X (right)")
    ax.set_ylabel("Z (forward)")
    ax.set_zlabel("up")
    ax.set_title("Camera trajectory (3D)")
    _colorbar(fig, ax, frame_numbers, shrink=0.6, pad=0.1)
    return _to_tensor(fig)

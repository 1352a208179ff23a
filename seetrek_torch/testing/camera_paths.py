"""Camera paths through the rendered room: a hand-held walk, a pan, a still camera; camera-to-world poses."""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..errors import InputError
from .arguments import describe
from .room import ROOM_MAX

__all__ = ["look_at", "smooth_path", "orbit_path", "pan_path", "static_path"]

def look_at(centers: Tensor, targets: Tensor, roll: Tensor | None = None) -> Tensor:
    """Camera-to-world rotations of cameras at ``centers`` looking at ``targets`` with the world y axis down.

    Args:
        centers: ``(T, 3)`` camera centres.
        targets: ``(T, 3)`` points on each optical axis.
        roll: ``(T,)`` radians, a right-handed turn about the optical axis (the camera turns clockwise as
            seen from behind it); ``None`` for zero.

    Returns:
        ``(T, 3, 3)`` rotations whose columns are the camera x, y, z axes in world coordinates.
    """
    if not (isinstance(centers, Tensor) and centers.ndim == 2 and centers.shape[1] == 3):
        raise InputError(f"look_at: centers must be a (T, 3) tensor, got {describe(centers)}")
    if not (isinstance(targets, Tensor) and targets.shape == centers.shape):
        raise InputError(f"look_at: targets must match centers {tuple(centers.shape)}, got {describe(targets)}")
    forward = F.normalize(targets - centers, dim=1)
    down = torch.tensor([0.0, 1.0, 0.0], dtype=forward.dtype).expand_as(forward)
    right = torch.linalg.cross(down, forward)
    if bool((right.norm(dim=1) < 1e-6).any()):
        raise InputError("look_at: a camera looks straight up or down, so its roll is undefined")
    right = F.normalize(right, dim=1)
    below = torch.linalg.cross(forward, right)
    if roll is not None:
        cos, sin = torch.cos(roll)[:, None], torch.sin(roll)[:, None]
        right, below = cos * right + sin * below, cos * below - sin * right
    return torch.stack([right, below, forward], 2)


def _forward(yaw: Tensor, pitch: Tensor) -> Tensor:
    """Unit view directions ``(T, 3)``: yaw turns from +z towards +x, positive pitch looks down."""
    return torch.stack([torch.sin(yaw) * torch.cos(pitch), torch.sin(pitch), torch.cos(yaw) * torch.cos(pitch)], 1)


def smooth_path(
    num_frames: int,
    laps: float = 1.0,
    radii: tuple[float, float] = (1.8, 1.3),
    sway_degrees: float = 30.0,
    bob: float = 0.02,
    gaze_degrees: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """A hand-held walk around the room: an ellipse at eye height, heading along the walk with a
    side-to-side sway of the gaze, a slight downward tilt, small roll and a step-like height bob.

    Args:
        num_frames: ``T``.
        laps: turns around the room over the whole path.
        radii: ``(x, z)`` half-axes of the ellipse in metres; the defaults keep 1.2 m from every wall.
        sway_degrees: amplitude of the gaze's yaw around the walking direction (3 cycles per lap).
        bob: amplitude in metres of the vertical bob (24 steps per lap).
        gaze_degrees: the gaze's yaw from the walking direction, about which it sways: positive turns
            it out towards the walls (90 looks straight out of the ellipse), negative in towards the middle.

    Returns:
        rotations ``(T, 3, 3)`` and centres ``(T, 3)``, camera-to-world.
    """
    angle, centers = _ellipse_walk("smooth_path", num_frames, laps, radii, bob)
    heading = torch.atan2(radii[0] * torch.cos(angle), radii[1] * torch.sin(angle))  # direction of the walk
    # the walk runs anticlockwise seen from above (x right, z up), so its outside is to the right: +yaw
    yaw = heading + math.radians(sway_degrees) * torch.sin(3 * angle) + math.radians(gaze_degrees)
    pitch = math.radians(6.0) + math.radians(4.0) * torch.sin(2 * angle + 1.0)
    roll = math.radians(2.0) * torch.sin(5 * angle)
    rotations = look_at(centers, centers + _forward(yaw, pitch), roll)
    return rotations.float(), centers.float()


def orbit_path(
    num_frames: int,
    laps: float = 1.0,
    radii: tuple[float, float] = (2.2, 1.8),
    focus: tuple[float, float] = (0.0, 0.0),
    sway_degrees: float = 10.0,
    pitch_degrees: float = 4.0,
    bob: float = 0.02,
) -> tuple[Tensor, Tensor]:
    """A hand-held walk around an ellipse at eye height that keeps looking at a point moving with it.

    The camera at ``(x, y, z)`` looks at ``(focus[0] * x, 0, focus[1] * z)``: ``(0, 0)`` at the middle of the
    room, ``(0.6, 0)`` at a point of the line ``z = 0`` ahead of it (things standing across the middle seen
    square on), factors above 1 out towards the walls. The gaze sways about that direction, with a slight
    downward tilt, small roll and a step-like height bob, as :func:`smooth_path`.

    Args:
        num_frames: ``T``.
        laps: turns around the room over the whole path (anticlockwise seen from above, as smooth_path).
        radii: ``(x, z)`` half-axes of the ellipse in metres.
        focus: ``(x, z)`` factors of the looked-at point.
        sway_degrees: amplitude of the gaze's yaw about the looked-at direction (3 cycles per lap).
        pitch_degrees: mean downward tilt.
        bob: amplitude in metres of the vertical bob (24 steps per lap).

    Returns:
        rotations ``(T, 3, 3)`` and centres ``(T, 3)``, camera-to-world.
    """
    angle, centers = _ellipse_walk("orbit_path", num_frames, laps, radii, bob)
    gaze_x, gaze_z = (focus[0] - 1) * centers[:, 0], (focus[1] - 1) * centers[:, 2]
    if bool((torch.hypot(gaze_x, gaze_z) < 1e-3).any()):
        raise InputError(f"orbit_path: with focus {focus} a camera would look at its own position")
    yaw = torch.atan2(gaze_x, gaze_z) + math.radians(sway_degrees) * torch.sin(3 * angle)
    pitch = math.radians(pitch_degrees) + math.radians(3.0) * torch.sin(2 * angle + 1.0)
    roll = math.radians(2.0) * torch.sin(5 * angle)
    rotations = look_at(centers, centers + _forward(yaw, pitch), roll)
    return rotations.float(), centers.float()


def pan_path(
    num_frames: int,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    start_degrees: float = -90.0,
    sweep_degrees: float = 180.0,
    pitch_degrees: float = 5.0,
) -> tuple[Tensor, Tensor]:
    """A pure rotation about a fixed camera centre, turning at constant speed.

    Args:
        num_frames: ``T``.
        center: the camera centre, inside the room.
        start_degrees: first yaw; 0 looks at the front wall (+z), -90 at the left wall (-x).
        sweep_degrees: yaw turned between the first and the last frame (positive turns right).
        pitch_degrees: constant downward tilt.

    Returns:
        rotations ``(T, 3, 3)`` and centres ``(T, 3)``, camera-to-world.
    """
    _check_frames("pan_path", num_frames)
    steps = torch.arange(num_frames, dtype=torch.float64) / max(num_frames - 1, 1)
    yaw = torch.deg2rad(start_degrees + sweep_degrees * steps)
    pitch = torch.full_like(yaw, math.radians(pitch_degrees))
    centers = torch.tensor(center, dtype=torch.float64).expand(num_frames, 3)
    return look_at(centers, centers + _forward(yaw, pitch)).float(), centers.float()


def static_path(
    num_frames: int,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    yaw_degrees: float = 0.0,
    pitch_degrees: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """A camera that never moves; by default at eye height in the middle, looking at the front wall.

    Args:
        num_frames: ``T``.
        center: the camera centre, inside the room.
        yaw_degrees: 0 looks at the front wall (+z), 90 at the right wall (+x).
        pitch_degrees: downward tilt.

    Returns:
        rotations ``(T, 3, 3)`` and centres ``(T, 3)``, camera-to-world.
    """
    return pan_path(num_frames, center, yaw_degrees, 0.0, pitch_degrees)


def _ellipse_walk(name: str, num_frames: int, laps: float, radii: tuple[float, float],
                  bob: float) -> tuple[Tensor, Tensor]:
    """The angle ``(T,)`` along an anticlockwise ellipse at eye height and the centres ``(T, 3)`` float64 of a
    walk round it with a step-like height bob (24 steps per lap), after checking the arguments."""
    _check_frames(name, num_frames)
    if not (0 < radii[0] < ROOM_MAX[0] and 0 < radii[1] < ROOM_MAX[2]):
        raise InputError(f"{name}: radii must lie inside the room's half-size, got {radii}")
    angle = 2 * math.pi * laps * torch.arange(num_frames, dtype=torch.float64) / num_frames
    centers = torch.stack([radii[0] * torch.sin(angle), bob * torch.sin(24 * angle), -radii[1] * torch.cos(angle)], 1)
    return angle, centers


def _check_frames(name: str, num_frames: int) -> None:
    """Raise InputError unless ``num_frames`` is a positive int."""
    if not (isinstance(num_frames, int) and num_frames >= 1):
        raise InputError(f"{name}: num_frames must be an int >= 1, got {num_frames!r}")

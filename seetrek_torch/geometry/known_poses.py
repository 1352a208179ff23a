"""Camera poses given with a video (ScanNet, ARKitScenes, TUM-style scans record them): read and checked.

Three forms, in metres: a trajectory file, TUM's (``timestamp tx ty tz qx qy qz qw`` per line, camera-to-world)
or ARKitScenes' ``lowres_wide.traj`` (``timestamp rx ry rz tx ty tz``, world-to-camera with the rotation as an
axis times its angle), timestamps in seconds on the video's clock, matched to the times the frames are shown
at: from its first frame, or the seconds its images are named by (TUM RGB-D's own ``groundtruth.txt``,
ARKitScenes' ``lowres_wide/41069021_3051.384.png``); a camera-to-world ``(T, 4, 4)`` tensor
with one pose per source frame; or a folder of per-frame camera-to-world 4x4 text files named by frame number
(ScanNet's ``pose/0.txt``, ``pose/1.txt``, ...; 7-Scenes' ``frame-000000.pose.txt``: the last number in the name).
A pose that is not finite or not rigid (ScanNet writes ``-inf`` where its tracking failed) leaves its frame
without a pose, with a warning; the poses come out relative to the first frame that has one, the world of :class:`~seetrek_torch.pipeline.results.VideoAnalysis`.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Union

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, quaternion_to_rotation_matrix

from ..errors import InputError
from ..video.frame_names import frame_number

__all__ = ["sampled_poses", "PosesInput"]

PosesInput = Union[str, os.PathLike, torch.Tensor]
_RIGID_TOLERANCE = 1e-3


def sampled_poses(poses: PosesInput, frame_indices: torch.Tensor, times: torch.Tensor, fps: float, num_frames: int,
                  frame_numbers: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The given poses of the sampled frames, relative to the first of them that has one.

    Args:
        poses: a TUM or ARKitScenes (``.traj``) trajectory file, a (T, 4, 4) tensor, or a folder of per-frame
            4x4 text files. The tensor has a pose per source frame, or, where images are named by frame number
            with gaps (ScanNet's every 10th), a pose per number if it has more rows than the source has frames.
        frame_indices: (M,) long source frame numbers of the sampled frames.
        times: (M,) float64 seconds at which they are shown, on the poses' clock (a trajectory file's timestamps are
            matched to these, within half a frame at ``fps`` and half the trajectory's median spacing, and at
            least 10 ms; frames with none that near keep the last known pose, with a warning).
        fps, num_frames: of the source (its mean frame rate).
        frame_numbers: (M,) long numbers the frames' pose files go by (images named by frame number: ScanNet's
            ``color/20.jpg`` is ``pose/20.txt``, see :meth:`~seetrek_torch.video.VideoSource.frame_numbers`);
            None: ``frame_indices``.

    Returns:
        rotations (M, 3, 3) float32 camera-to-world, centres (M, 3) float32 in metres, and known (M,) bool.
        A frame without a pose keeps the last known one (the first known for those before it); never NaN.

    Raises:
        InputError: a missing or unreadable input, timestamps that miss the sampled frames, a tensor of the
            wrong shape, or no usable pose at all.
    """
    numbers = frame_indices if frame_numbers is None else frame_numbers
    matrices = _matrices(poses, frame_indices, numbers, times, fps, num_frames)
    known = _rigid(matrices)
    name = _name(poses)
    if not bool(known.any()):
        raise InputError(f"poses {name}: none of the {len(known)} sampled frames has a finite rigid pose")
    if not bool(known.all()):
        warnings.warn(f"poses {name}: {int((~known).sum())} of {len(known)} sampled frames have no finite rigid "
                      "pose; they keep the last known one", stacklevel=3)
    positions = known.nonzero().flatten()
    nearest = torch.searchsorted(positions, torch.arange(len(known)), right=True).sub(1).clamp(min=0)
    filled = matrices[positions[nearest]]
    relative = torch.linalg.inv(filled[positions[0]]) @ filled
    return relative[:, :3, :3].float(), relative[:, :3, 3].float(), known


def _name(poses: PosesInput) -> str:
    return "tensor" if isinstance(poses, torch.Tensor) else os.fspath(poses)


def _matrices(poses: PosesInput, frame_indices: torch.Tensor, frame_numbers: torch.Tensor, times: torch.Tensor,
              fps: float, num_frames: int) -> torch.Tensor:
    """(M, 4, 4) float64 of the sampled frames, as given (not yet checked)."""
    if isinstance(poses, torch.Tensor):
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not poses.is_floating_point():
            raise InputError(f"poses tensor must be float (T, 4, 4), one per source frame, got "
                             f"{poses.dtype} {tuple(poses.shape)}")
        rows = frame_numbers if poses.shape[0] > num_frames and poses.shape[0] > int(frame_numbers.max()) \
            else frame_indices  # a pose per number of images named with gaps, else per frame
        if poses.shape[0] <= int(rows.max()):
            raise InputError(f"poses tensor has {poses.shape[0]} poses; the video's sampled frames reach "
                             f"frame {int(rows.max())} of {num_frames}")
        return poses[rows].double()
    if not isinstance(poses, (str, os.PathLike)):
        raise InputError(f"poses must be a TUM or ARKitScenes trajectory file, a folder of 4x4 text files or a "
                         f"(T, 4, 4) tensor, got {type(poses).__name__}")
    path = Path(poses)
    if path.is_dir():
        files = _pose_files(path)
        return torch.stack([_pose_file(path, files, int(frame)) for frame in frame_numbers.tolist()])
    if not path.is_file():
        raise InputError(f"poses {path}: no such file or folder")
    return _timed_file(path, times, fps)


def _pose_files(folder: Path) -> dict[int, Path]:
    """The text files of a pose folder by the last number in their names (``20.txt``, ``frame-000020.pose.txt``)."""
    files: dict[int, Path] = {}
    for path in folder.iterdir():
        number = frame_number(path.name) if path.suffix.lower() == ".txt" and not path.name.startswith(".") else None
        if number is not None:
            if number in files:
                raise InputError(f"poses {folder}: {files[number].name} and {path.name} both name frame {number}")
            files[number] = path
    return files


def _pose_file(folder: Path, files: dict[int, Path], frame: int) -> torch.Tensor:
    path = files.get(frame, folder / f"{frame}.txt")
    try:
        values = [float(v) for v in path.read_text().split()]
    except (OSError, ValueError) as error:
        raise InputError(f"poses {folder}: frame {frame} has no readable 4x4 pose at {path.name} ({error})") from error
    if len(values) != 16:
        raise InputError(f"poses {path}: expected 16 numbers (a 4x4 matrix), got {len(values)}")
    return torch.tensor(values, dtype=torch.float64).reshape(4, 4)


def _timed_file(path: Path, times: torch.Tensor, fps: float) -> torch.Tensor:
    """The poses of a TUM or ARKitScenes (``.traj``) trajectory nearest to ``times`` (seconds), within half a frame
    interval and half the trajectory's median spacing (and at least 10 ms); NaN where there is none, an
    InputError where no frame has one."""
    rows, expected = [], 7 if path.suffix.lower() == ".traj" else 8
    try:
        for number, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
            if line.strip() and not line.lstrip().startswith("#"):
                values = [float(v) for v in line.split()]
                if len(values) != expected:
                    raise ValueError(f"line {number} has {len(values)} values, not {expected} (8: TUM; 7: "
                                     f"ARKitScenes, in a .traj file)")
                rows.append(values)
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise InputError(f"poses {path}: not a TUM trajectory (timestamp tx ty tz qx qy qz qw) or an ARKitScenes "
                         f"one (timestamp rx ry rz tx ty tz) ({error})") from error
    if not rows:
        raise InputError(f"poses {path}: holds no pose")
    table = torch.tensor(rows, dtype=torch.float64)
    table = table[table[:, 0].argsort()]
    stamps = table[:, 0].contiguous()
    right = torch.searchsorted(stamps, times).clamp(max=len(stamps) - 1)
    left = (right - 1).clamp(min=0)
    nearest = torch.where((stamps[left] - times).abs() <= (stamps[right] - times).abs(), left, right)
    gap = (stamps[nearest] - times).abs()
    spacing = float(stamps.diff().median()) if len(stamps) > 1 else float("inf")
    tolerance = max(min(0.5 / fps, 0.5 * spacing), 0.01)
    missed = gap > tolerance
    if bool(missed.all()):
        worst = int(gap.argmax())
        raise InputError(f"poses {path}: no pose within {tolerance:.3f} s of the sampled frame at "
                         f"{float(times[worst]):.3f} s (nearest {float(stamps[nearest[worst]]):.3f} s); timestamps "
                         f"must be seconds on the video's clock (from its first frame, or the seconds its images are "
                         f"named by), covering {float(times[0]):.2f}-{float(times[-1]):.2f} s")
    matrices = _FORMATS[table.shape[1]](table[nearest, 1:])
    if bool(missed.any()):
        warnings.warn(f"poses {path}: {int(missed.sum())} of {len(times)} sampled frames have no pose within "
                      f"{tolerance:.3f} s (the trajectory covers {float(stamps[0]):.3f}-{float(stamps[-1]):.3f} s, "
                      f"with gaps up to {float(stamps.diff().max()) if len(stamps) > 1 else 0.0:.3f} s)",
                      stacklevel=4)
        matrices[missed] = float("nan")  # left to the rigidity check: the frames keep the last known pose
    return matrices


def _tum_matrices(values: torch.Tensor) -> torch.Tensor:
    """(M, 4, 4) camera-to-world of TUM's ``tx ty tz qx qy qz qw``; NaN where the quaternion is not a rotation."""
    xyzw = values[:, 3:7]
    norms = xyzw.norm(dim=1, keepdim=True)
    wxyz = torch.cat([xyzw[:, 3:], xyzw[:, :3]], dim=1) / norms.clamp(min=1e-12)
    matrices = torch.eye(4, dtype=torch.float64).repeat(len(values), 1, 1)
    matrices[:, :3, :3] = quaternion_to_rotation_matrix(wxyz)
    matrices[:, :3, 3] = values[:, :3]
    bad = ~torch.isfinite(values).all(dim=1) | ((norms.squeeze(1) - 1).abs() > 0.01)
    matrices[bad] = float("nan")  # left to the rigidity check
    return matrices


def _arkitscenes_matrices(values: torch.Tensor) -> torch.Tensor:
    """(M, 4, 4) camera-to-world of ARKitScenes' ``rx ry rz tx ty tz``: the world-to-camera rotation as an axis
    times its angle, and translation (its ``lowres_wide.traj``), inverted."""
    rotations = axis_angle_to_rotation_matrix(values[:, :3])
    matrices = torch.eye(4, dtype=torch.float64).repeat(len(values), 1, 1)
    matrices[:, :3, :3] = rotations.transpose(1, 2)
    matrices[:, :3, 3] = -(rotations.transpose(1, 2) @ values[:, 3:6, None])[..., 0]
    matrices[~torch.isfinite(values).all(dim=1)] = float("nan")
    return matrices


_FORMATS = {8: _tum_matrices, 7: _arkitscenes_matrices}  # by the values on a line: the timestamp and the pose


def _rigid(matrices: torch.Tensor) -> torch.Tensor:
    """(M,) bool: finite, a rotation block (orthonormal, det +1) and a last row of 0 0 0 1."""
    finite = torch.isfinite(matrices).flatten(1).all(dim=1)
    safe = torch.where(finite[:, None, None], matrices, torch.eye(4, dtype=matrices.dtype))
    rotation = safe[:, :3, :3]
    orthonormal = (rotation.transpose(1, 2) @ rotation - torch.eye(3, dtype=matrices.dtype)).abs().flatten(1).amax(1)
    det = torch.linalg.det(rotation)
    last = (safe[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=matrices.dtype)).abs().amax(1)
    return finite & (orthonormal < _RIGID_TOLERANCE) & ((det - 1).abs() < _RIGID_TOLERANCE) & (last < _RIGID_TOLERANCE)



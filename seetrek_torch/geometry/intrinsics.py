"""Camera intrinsics: parsing user input, the default field-of-view guess, rescaling."""

from __future__ import annotations

import math
from typing import Any

import torch

from ..errors import InputError

__all__ = ["default_intrinsics", "parse_intrinsics", "scale_intrinsics"]


def default_intrinsics(height: int, width: int, fov_degrees: float = 60.0) -> torch.Tensor:
    """Pinhole intrinsics for an assumed horizontal field of view, square pixels, centred.

    ``fx = fy = (W / 2) / tan(fov / 2)``, ``cx = W / 2``, ``cy = H / 2``. Returns (3, 3) float64.
    """
    focal = 0.5 * width / math.tan(math.radians(fov_degrees) / 2)
    return torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def parse_intrinsics(value: Any, height: int, width: int, fov_degrees: float = 60.0) -> torch.Tensor:
    """Intrinsics from a 3x3 matrix (or ScanNet's 4x4 ``intrinsic_color.txt``, read with ``numpy.loadtxt``),
    ``(fx, fy, cx, cy)``, a dict with those keys, or None (default guess).

    Returns:
        (3, 3) float64 camera matrix at source resolution.
    """
    if value is None:
        return default_intrinsics(height, width, fov_degrees)
    if isinstance(value, dict):
        try:
            value = [value[k] for k in ("fx", "fy", "cx", "cy")]
        except KeyError as exc:
            raise InputError(f"intrinsics dict needs keys fx, fy, cx, cy; got {sorted(value)}") from exc
    try:
        matrix = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"intrinsics must be a 3x3 matrix or (fx, fy, cx, cy), got {value!r}") from exc
    if matrix.shape == (4,):
        fx, fy, cx, cy = matrix.tolist()
        matrix = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    if matrix.shape == (4, 4) and matrix[3].tolist() == [0.0, 0.0, 0.0, 1.0] and matrix[:3, 3].tolist() == [0.0] * 3:
        matrix = matrix[:3, :3]  # the camera matrix padded to 4x4, as ScanNet writes it
    if matrix.shape != (3, 3):
        raise InputError(f"intrinsics must be a 3x3 matrix (or one padded to 4x4) or (fx, fy, cx, cy), got shape "
                         f"{tuple(matrix.shape)}")
    if not torch.isfinite(matrix).all():
        raise InputError(f"intrinsics contain non-finite values: {matrix.tolist()}")
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise InputError(f"intrinsics focal lengths must be positive, got fx={matrix[0, 0]:g}, fy={matrix[1, 1]:g}")
    if matrix[2].tolist() != [0.0, 0.0, 1.0] or matrix[1, 0] != 0 or matrix[2, 0] != 0:
        raise InputError(f"intrinsics must be upper triangular with last row (0, 0, 1), got {matrix.tolist()}")
    return matrix


def scale_intrinsics(matrix: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of the same camera after resizing the image by ``sx`` horizontally, ``sy`` vertically.

    Pixel centres are kept aligned (``x' = (x + 0.5) * s - 0.5``), as bilinear resizing does.
    """
    scaled = matrix.clone()
    scaled[0] *= sx
    scaled[1] *= sy
    scaled[0, 2] = (matrix[0, 2] + 0.5) * sx - 0.5
    scaled[1, 2] = (matrix[1, 2] + 0.5) * sy - 0.5
    return scaled

"""Similarity alignment of two point sets (Umeyama): the scale, rotation and shift that map one onto the other."""

from __future__ import annotations

import torch

__all__ = ["similarity_alignment"]


def similarity_alignment(source: torch.Tensor, target: torch.Tensor,
                         with_scale: bool = True) -> tuple[float, torch.Tensor, torch.Tensor]:
    """``s, R, t`` minimising ``sum |s R x + t - y|^2`` over corresponding rows (Umeyama 1991).

    Args:
        source: (N, 3); target: (N, 3), N >= 3 points not all on a line for a unique rotation.
        with_scale: False fixes ``s = 1`` (a rigid motion, for paths already in the same units).

    Returns:
        scale (0 when the source does not spread), rotation (3, 3) float64, translation (3,) float64.
    """
    x, y = source.double(), target.double()
    mx, my = x.mean(dim=0), y.mean(dim=0)
    xc, yc = x - mx, y - my
    variance = float((xc ** 2).sum()) / len(x)
    u, d, vt = torch.linalg.svd(yc.T @ xc / len(x))
    sign = torch.ones(3, dtype=torch.float64)
    if float(torch.linalg.det(u) * torch.linalg.det(vt)) < 0:  # a reflection: flip the weakest axis
        sign[2] = -1.0
    rotation = u @ torch.diag(sign) @ vt
    if not with_scale:
        scale = 1.0
    else:
        scale = float((d * sign).sum()) / variance if variance > 1e-12 else 0.0
    return scale, rotation, my - scale * rotation @ mx

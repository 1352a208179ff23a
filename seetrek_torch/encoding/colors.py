"""The viridis colormap in torch, shared by the keyframe markers and the trajectory plots."""

from __future__ import annotations

from functools import lru_cache

import torch

__all__ = ["viridis", "trajectory_colors"]


@lru_cache(maxsize=1)
def _table() -> torch.Tensor:
    """(256, 3) float64 RGB in [0, 1]: matplotlib's own table, so plots and markers agree exactly."""
    from matplotlib import colormaps

    return torch.tensor(colormaps["viridis"].colors, dtype=torch.float64)


def viridis(t: torch.Tensor) -> torch.Tensor:
    """Colours of positions ``t`` (K,) in [0, 1] (clamped); returns (K, 3) float64.

    The lookup is matplotlib's own (``floor(t * 256)``), so colour bars drawn by matplotlib agree.
    """
    table = _table()
    n = table.shape[0]
    return table[(t.double().clamp(0, 1) * n).floor().long().clamp(max=n - 1)]


def trajectory_colors(positions: torch.Tensor, num_points: int) -> torch.Tensor:
    """Colour of sampled-frame positions (K,) along a trajectory of ``num_points``: (K, 3) float64."""
    return viridis(positions.double() / max(num_points - 1, 1))

"""Binary descriptor matching: mutual nearest neighbours with Lowe's ratio test, from one matrix product."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..runtime.cpu import matcher_dtype

__all__ = ["match_features"]


def match_features(desc1: torch.Tensor, desc2: torch.Tensor, ratio: float, max_hamming: float,
                   dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Mutual nearest neighbours passing Lowe's ratio test both ways and a Hamming bound.

    The matches of Kornia's ``match_smnn`` (tested against it), computed from one matrix product: for
    +-1 descriptors the dot products are even integers of at most D = 256 in size, exact in bfloat16 and
    float32 alike, and ``|a - b|^2 = 2 D - 2 a.b``. Kornia's matcher sorts full distance rows with
    ``topk`` and costs ~15 ms for 700 x 700 descriptors; max passes over the product in int16, with the
    best entries masked in place for the second best, cost ~1.5 ms where bfloat16 is native and ~1.9 in
    float32 (:func:`seetrek_torch.runtime.cpu.matcher_dtype` picks per CPU).

    Args:
        desc1: (N1, D) +-1 descriptors; desc2: (N2, D).
        ratio: maximum ratio of the nearest to the second-nearest L2 distance, in both directions.
        max_hamming: maximum Hamming distance as a fraction of D.
        dtype: dtype of the product; None: this CPU's choice. The matches do not depend on it.

    Returns:
        (P, 2) long index pairs into desc1 and desc2.
    """
    if desc1.shape[0] < 2 or desc2.shape[0] < 2:
        return torch.zeros(0, 2, dtype=torch.long)
    dim = desc1.shape[1]
    dtype = dtype or matcher_dtype()
    # oneDNN compiles and caches a bfloat16 kernel per matrix shape (~1 MB each, 1 GB over a video whose
    # keypoint counts vary); padding to a multiple of 128 rows keeps the shapes few, and padding rows
    # do not change the other entries of the product
    n1, n2 = desc1.shape[0], desc2.shape[0]
    size = -(-max(n1, n2) // 128) * 128
    padded1 = F.pad(desc1.to(dtype), (0, 0, 0, size - n1))
    padded2 = F.pad(desc2.to(dtype), (0, 0, 0, size - n2))
    # int16 holds the products exactly, and its reductions take half to two thirds of float32's time
    similarity = (padded1 @ padded2.T)[:n1, :n2].to(torch.int16)
    rows, cols = torch.arange(desc1.shape[0]), torch.arange(desc2.shape[0])
    best1, nearest2 = similarity.max(dim=1)
    best2, nearest1 = similarity.max(dim=0)
    lowest = torch.iinfo(torch.int16).min
    similarity[rows, nearest2] = lowest
    second1 = similarity.amax(dim=1)
    similarity[rows, nearest2] = best1
    similarity[nearest1, cols] = lowest
    second2 = similarity.amax(dim=0)
    best1, second1, best2, second2 = best1.float(), second1.float(), best2.float(), second2.float()

    def passes(best: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        # ratio test on distances, squared on both sides: d_best^2 <= ratio^2 d_second^2
        return (dim - best) <= ratio**2 * (dim - second)

    keep = (nearest1[nearest2] == rows) & passes(best1, second1) & passes(best2, second2)[nearest2]
    keep &= (dim - best1) / 2 <= max_hamming * dim  # Hamming distance = (D - a.b) / 2
    return torch.stack([rows[keep], nearest2[keep]], dim=1)

"""Keyframe selection: Balanced-TopK (paper eq. 1-2), TopK, Temporal-TopK, uniform and the authors' code's rule."""

from __future__ import annotations

import warnings
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import InputError

__all__ = ["select_keyframes", "balanced_topk", "topk", "temporal_topk", "uniform", "authors_balanced_topk",
           "valid_mask"]


def _richest(candidates: Sequence[int], class_sets: Sequence[frozenset]) -> int:
    """The candidate with most classes, earliest on ties (candidates are in time order)."""
    return min(candidates, key=lambda i: (-len(class_sets[i]), i))


def balanced_topk(class_sets: Sequence[frozenset], k: int) -> list[int]:
    """Balanced-TopK over frames in time order; returns ``min(k, M)`` distinct sorted positions.

    The global frame is the richest one (eq. 1). The remaining frames are split into ``k - 1``
    contiguous segments of near-equal length (the first ``(M - 1) % (k - 1)`` one longer); in each,
    the frame minimising ``(|C_t & C_sel|, -|C_t|, t)`` is taken and ``C_sel`` grows (eq. 2).
    The global frame is left out of the segments so that the ``k`` frames are always distinct
    (the authors' code can pick it twice).
    """
    m = len(class_sets)
    if k >= m:
        return list(range(m))
    chosen = _richest(range(m), class_sets)
    if k == 1:
        return [chosen]
    selected, pool = [chosen], set(class_sets[chosen])
    rest = [i for i in range(m) if i != chosen]
    for segment in np.array_split(np.asarray(rest), k - 1):
        best = min(segment.tolist(), key=lambda i: (len(class_sets[i] & pool), -len(class_sets[i]), i))
        selected.append(best)
        pool |= class_sets[best]
    return sorted(selected)


def topk(class_sets: Sequence[frozenset], k: int) -> list[int]:
    """The ``k`` frames with most classes (earliest on ties), in time order."""
    order = sorted(range(len(class_sets)), key=lambda i: (-len(class_sets[i]), i))
    return sorted(order[:k])


def temporal_topk(class_sets: Sequence[frozenset], k: int) -> list[int]:
    """The richest frame of each of ``k`` contiguous segments (the paper's Temporal-TopK)."""
    m = len(class_sets)
    if k >= m:
        return list(range(m))
    return [_richest(segment.tolist(), class_sets) for segment in np.array_split(np.arange(m), k)]


def uniform(class_sets: Sequence[frozenset], k: int) -> list[int]:
    """``min(k, M)`` evenly spaced frames including the first and the last."""
    m = len(class_sets)
    if k >= m:
        return list(range(m))
    return np.round(np.linspace(0, m - 1, k)).astype(int).tolist()


def authors_balanced_topk(
    class_sets: Sequence[frozenset],
    detection_counts: Sequence[int],
    k: int,
    valid: Optional[Sequence[bool]] = None,
) -> list[int]:
    """The keyframe rule the authors' released code runs, NOT the paper's equations (see :func:`balanced_topk`).

    ``get_index_with_selection_by_count_diverse`` and its fallback in ``tools/multi-proc-video-skip.py`` of
    their repository (``Hoantrbl/SeeTrek``), re-implemented: on their own detections it returns exactly their
    keyframes (``benchmarks/bench_selection.py``). Where it departs from eq. 1-2: frames are ranked by their
    number of detections (boxes), counted twice, not by their number of classes; the segments cover all frames,
    the global one included; and the pool of selected classes is the global frame's own set, so that frame,
    met again in its segment, overlaps the whole pool and can be taken a second time.

    The global frame has the most detections (earliest on ties). The frames are cut into ``k - 1`` segments
    of ``M // (k - 1)`` frames, the last taking the remainder; each gives the frame minimising
    ``(|C_t & C_sel| - 2 * n_t, t)`` (``n_t`` detections; ``|C_sel|`` for the global frame itself), and
    ``C_sel`` grows.

    Args:
        class_sets: M detected class sets, one per frame, in time order.
        detection_counts: M numbers of detections, one per frame.
        k: number of keyframes.
        valid: optional M bools, the frames in range (their time bounds); None: all.

    Returns:
        ``k`` sorted positions into the M frames, the global frame twice when its segment takes it again
        (then ``k - 1`` distinct). With fewer than ``k`` valid frames, their fallback: ``k`` positions evenly
        spaced over all M frames, truncated as ``np.linspace(0, M - 1, k, dtype=int)`` (repeating when
        M < k); none when M = 0.
    """
    m = len(class_sets)
    if len(detection_counts) != m or (valid is not None and len(valid) != m):
        raise InputError(f"{m} class sets need as many detection counts and valid flags, got "
                         f"{len(detection_counts)} and {m if valid is None else len(valid)}")
    kept = [i for i in range(m) if valid is None or valid[i]]
    if len(kept) < k:
        return np.linspace(0, m - 1, k, dtype=int).tolist() if m else []
    counts = [int(detection_counts[i]) for i in kept]
    richest = min(range(len(kept)), key=lambda j: (-counts[j], j))
    chosen, pool = [richest], set(class_sets[kept[richest]])

    def score(j: int) -> tuple[int, int]:
        overlap = len(pool) if j == richest else len(class_sets[kept[j]] & pool)
        return overlap - 2 * counts[j], j

    if k > 1:
        length = len(kept) // (k - 1)
        for segment in range(k - 1):
            stop = (segment + 1) * length if segment < k - 2 else len(kept)
            best = min(range(segment * length, stop), key=score)
            chosen.append(best)
            pool |= class_sets[kept[best]]
    return sorted(kept[j] for j in chosen)


# the rules of class sets alone; "authors" also needs each frame's number of detections
_METHODS = {"balanced": balanced_topk, "topk": topk, "temporal": temporal_topk, "uniform": uniform}
_KNOWN = (*_METHODS, "authors")


def valid_mask(
    times: torch.Tensor,
    bounds: Optional[tuple[float, float]] = None,
    step_ok: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Sampled frames inside the valid interval ``[t_s, t_e]``.

    Args:
        times: (M,) seconds at which the sampled frames are shown (``VideoAnalysis.frame_times``).
        bounds: optional ``(start, end)`` in seconds.
        step_ok: optional (M,) bool, frames whose pose is known.

    Returns:
        (M,) bool.
    """
    mask = torch.ones(times.shape[0], dtype=torch.bool)
    if bounds is not None:
        try:
            start, end = (float(b) for b in bounds)
        except (TypeError, ValueError) as exc:
            raise InputError(f"bounds must be (start_seconds, end_seconds), got {bounds!r}") from exc
        if not (np.isfinite(start) and np.isfinite(end)) or start > end:
            raise InputError(f"bounds {bounds!r}: start must not exceed end and both must be finite")
        mask &= (times >= start) & (times <= end)
        if not mask.any():
            duration = float(times[-1]) if len(times) else 0.0
            raise InputError(f"bounds {bounds!r} hold no sampled frame (sampled span 0-{duration:.2f} s)")
    if step_ok is not None:
        mask &= step_ok
    return mask


def select_keyframes(
    class_sets: Sequence[frozenset],
    k: int,
    method: str = "balanced",
    valid: Optional[torch.Tensor] = None,
    detection_counts: Optional[Sequence[int]] = None,
) -> torch.Tensor:
    """Select keyframes among sampled frames.

    Args:
        class_sets: M detected class sets, one per sampled frame, in time order.
        k: number of keyframes.
        method: ``"balanced"``, ``"topk"``, ``"temporal"``, ``"uniform"`` or ``"authors"``
            (:func:`authors_balanced_topk`, the rule of the authors' released code, not the paper's).
        valid: optional (M,) bool, the valid interval (see :func:`valid_mask`).
        detection_counts: (M,) numbers of detections per frame; needed by ``"authors"`` only.

    Returns:
        (K',) long positions into the sampled frames, strictly increasing. ``K' = k`` whenever
        at least ``k`` frames are valid, except that ``"authors"`` gives ``k - 1`` when its rule takes its
        global frame twice. With fewer valid frames a warning is issued and ``k`` frames are taken
        uniformly from all sampled frames instead (all of them if fewer than ``k``), for every method.
    """
    if method not in _KNOWN:
        raise InputError(f"selection method {method!r} is not one of {sorted(_KNOWN)}")
    if not isinstance(k, int) or k < 1:
        raise InputError(f"number of keyframes must be a positive int, got {k!r}")
    m = len(class_sets)
    if m == 0:
        raise InputError("no sampled frames to select keyframes from")
    if valid is None:
        valid = torch.ones(m, dtype=torch.bool)
    if valid.shape != (m,):
        raise InputError(f"valid mask has shape {tuple(valid.shape)}, expected ({m},)")
    if method == "authors" and (detection_counts is None or len(detection_counts) != m):
        raise InputError(f"selection 'authors' needs {m} detection counts, one per sampled frame, got "
                         f"{'none' if detection_counts is None else len(detection_counts)}")
    candidates = torch.nonzero(valid).flatten().tolist()
    if len(candidates) < k:
        warnings.warn(
            f"only {len(candidates)} valid sampled frames for {k} keyframes: "
            f"falling back to uniform selection over all {m} sampled frames",
            stacklevel=2,
        )
        return torch.tensor(uniform(class_sets, k), dtype=torch.long)
    sets = [class_sets[i] for i in candidates]
    if method == "authors":
        chosen = sorted(set(authors_balanced_topk(sets, [int(detection_counts[i]) for i in candidates], k)))
    else:
        chosen = _METHODS[method](sets, k)
    return torch.tensor([candidates[i] for i in chosen], dtype=torch.long)

"""Trajectory scores against ground truth, with ``evo`` (ATE after Sim(3) alignment, RPE rotation).

Poses are ``(N, 4, 4)`` camera-to-world matrices of the same N sampled frames; one step is one pair of
consecutive poses (delta 1 of the sampled sequence).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from evo.core import metrics
from evo.core.geometry import GeometryException
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit

__all__ = ["GT_STILL_M", "EST_ZERO", "poses_from", "score"]

# A ground-truth step shorter than this (metres) has no direction to compare with.
GT_STILL_M = 1e-4
# An estimated step shorter than this (its own units) is a zero step: the method says "no translation".
EST_ZERO = 1e-9


def poses_from(rotations: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` camera-to-world matrices from rotations ``(N, 3, 3)`` and camera centres ``(N, 3)``."""
    poses = np.tile(np.eye(4), (len(rotations), 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = centers
    return poses


def _median_p90(values: np.ndarray) -> tuple[float | None, float | None]:
    if values.size == 0:
        return None, None
    return float(np.median(values)), float(np.percentile(values, 90))


def _direction_errors(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Angles (deg) between estimated and true step directions, each in the previous camera's frame.

    Returns:
        the angles of the steps where both moved, the number of steps where the ground truth stood
        still, and the number where it moved but the estimate did not.
    """
    def steps(poses: np.ndarray) -> np.ndarray:
        # translation of inv(T_prev) T_cur: R_prev^T (c_cur - c_prev)
        return np.einsum("nji,nj->ni", poses[:-1, :3, :3], poses[1:, :3, 3] - poses[:-1, :3, 3])

    gt_steps, est_steps = steps(gt), steps(est)
    gt_norm, est_norm = np.linalg.norm(gt_steps, axis=1), np.linalg.norm(est_steps, axis=1)
    still = gt_norm < GT_STILL_M
    zero = ~still & (est_norm < EST_ZERO)
    both = ~still & ~zero
    cosine = (gt_steps[both] * est_steps[both]).sum(1) / (gt_norm[both] * est_norm[both])
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))), int(still.sum()), int(zero.sum())


def score(gt: np.ndarray, est: np.ndarray, timestamps: np.ndarray, degenerate: bool) -> dict[str, Any]:
    """All metrics of one estimated trajectory.

    Args:
        gt: ``(N, 4, 4)`` ground-truth camera-to-world poses (metres).
        est: ``(N, 4, 4)`` estimated poses of the same frames (any scale).
        timestamps: ``(N,)`` seconds.
        degenerate: the true camera centre never moves (static, pure rotation): no ATE.

    Returns:
        JSON-able metrics; None where a metric is undefined.
    """
    finite = np.isfinite(est).all(axis=(1, 2))
    est_centers = est[:, :3, 3]
    out: dict[str, Any] = {
        "poses": len(est),
        "steps": len(est) - 1,
        "nan_poses": int((~finite).sum()),
        "path_length": float(np.linalg.norm(np.diff(est_centers, axis=0), axis=1).sum()) if finite.all() else None,
        "net_translation": float(np.linalg.norm(est_centers[-1] - est_centers[0])) if finite.all() else None,
    }
    gt_centers = gt[:, :3, 3]
    spread = float(np.sqrt(((gt_centers - gt_centers.mean(0)) ** 2).sum(1).mean()))
    out.update(gt_spread=spread, ate_rmse=None, ate_over_spread=None, ate_note=None)
    if not finite.all() or len(est) < 3:
        out["ate_note"] = "non-finite poses" if not finite.all() else "fewer than 3 poses"
        return out
    reference = PoseTrajectory3D(poses_se3=list(gt), timestamps=timestamps)
    estimate = PoseTrajectory3D(poses_se3=list(est), timestamps=timestamps)
    if degenerate:
        out["ate_note"] = "static camera centre: no Sim(3) alignment"
    else:
        aligned = copy.deepcopy(estimate)
        try:
            aligned.align(reference, correct_scale=True)
            ape = metrics.APE(metrics.PoseRelation.translation_part)
            ape.process_data((reference, aligned))
            out["ate_rmse"] = float(ape.get_statistic(metrics.StatisticsType.rmse))
            out["ate_over_spread"] = out["ate_rmse"] / spread
        except GeometryException as exc:
            out["ate_note"] = f"Sim(3) alignment failed: {exc}"
    rpe = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=Unit.frames, all_pairs=False)
    rpe.process_data((reference, estimate))
    rotation = np.asarray(rpe.error, dtype=np.float64)
    out["rpe_rot_median_deg"], out["rpe_rot_p90_deg"] = _median_p90(rotation)
    out["rot_over_5deg_share"] = float((rotation > 5.0).mean())
    angles, still, zero = _direction_errors(gt, est)
    out["dir_median_deg"], out["dir_p90_deg"] = _median_p90(angles)
    out.update(dir_steps=int(angles.size), gt_still_steps=still, est_zero_steps=zero)
    return out

"""A fast binary local feature in torch: Harris corners, cell NMS, oriented BRIEF descriptors."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK_SHAPE
from kornia.filters import get_gaussian_kernel1d

__all__ = ["BinaryFeatures", "harris_response", "gaussian_blur", "detect_corners", "describe", "brief_pattern", "rotated_patterns"]


def _box_sum(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Sum over a (2r+1)^2 window with zero padding: in-place shifted adds, which beat CPU pooling,
    convolution and padded copies here. The first add of each direction writes a new tensor instead of
    adding into a copy (the same sums, one pass fewer)."""
    if radius < 1:
        return x.clone()
    rows = torch.empty_like(x)
    torch.add(x[..., :, 1:], x[..., :, :-1], out=rows[..., :, 1:])
    rows[..., :, :1] = x[..., :, :1]
    rows[..., :, :-1] += x[..., :, 1:]
    for i in range(2, radius + 1):
        rows[..., :, i:] += x[..., :, :-i]
        rows[..., :, :-i] += x[..., :, i:]
    total = torch.empty_like(rows)
    torch.add(rows[..., 1:, :], rows[..., :-1, :], out=total[..., 1:, :])
    total[..., :1, :] = rows[..., :1, :]
    total[..., :-1, :] += rows[..., 1:, :]
    for i in range(2, radius + 1):
        total[..., i:, :] += rows[..., :-i, :]
        total[..., :-i, :] += rows[..., i:, :]
    return total


def harris_response(grey: torch.Tensor, k: float = 0.04, radius: int = 2) -> torch.Tensor:
    """Harris corner response.

    Each structure-tensor plane is summed on its own, so that at odometry sizes the dozen passes over
    it stay in cache (a third faster than summing the three planes as one tensor); callers get the
    same benefit from passing one frame at a time.

    Args:
        grey: (B, 1, H, W) float image.
        k: Harris sensitivity.
        radius: half-size of the structure-tensor window.

    Returns:
        (B, 1, H, W) response, zero on the one-pixel border.
    """
    gx, gy = torch.zeros_like(grey), torch.zeros_like(grey)  # central differences, zero on the border
    torch.sub(grey[..., :, 2:], grey[..., :, :-2], out=gx[..., :, 1:-1])
    torch.sub(grey[..., 2:, :], grey[..., :-2, :], out=gy[..., 1:-1, :])
    a = _box_sum(gx * gx, radius)
    b = _box_sum(gy * gy, radius)
    c = _box_sum(gx.mul_(gy), radius)
    trace = a + b
    return a.mul_(b).sub_(c.mul_(c)).sub_(trace.mul_(trace).mul_(k))


def gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur with reflected borders, the kernel 2 ceil(2 sigma) + 1 taps wide.

    Shifted multiply-adds on the reflect-padded image: the same values as ``kornia.filters.
    gaussian_blur2d`` at a third less time on one frame of odometry size.

    Args:
        image: (B, 1, H, W) float, H and W larger than the kernel's radius.

    Returns:
        (B, 1, H, W) blurred.
    """
    radius = math.ceil(2 * sigma)
    weights = _gaussian_weights(radius, sigma)
    h, w = image.shape[-2:]
    padded = F.pad(image, (radius, radius, 0, 0), mode="reflect")
    rows = padded[..., :, :w] * weights[0]
    for i, weight in enumerate(weights[1:], start=1):
        rows.add_(padded[..., :, i : i + w], alpha=weight)
    padded = F.pad(rows, (0, 0, radius, radius), mode="reflect")
    out = padded[..., :h, :] * weights[0]
    for i, weight in enumerate(weights[1:], start=1):
        out.add_(padded[..., i : i + h, :], alpha=weight)
    return out


@lru_cache(maxsize=8)
def _gaussian_weights(radius: int, sigma: float) -> tuple[float, ...]:
    """Kornia's normalised Gaussian taps (2 radius + 1), made once per setting (a fifth of a blur's time)."""
    return tuple(get_gaussian_kernel1d(2 * radius + 1, sigma).flatten().tolist())


def _interior_response(grey: torch.Tensor, k: float, radius: int, border: int) -> torch.Tensor:
    """:func:`harris_response` where :func:`detect_corners` reads it, zero in the rest of its ``border``.

    The response is computed on the frame less the border, keeping the margin that the gradient and the
    window reach into, so every pixel from ``border`` inwards has exactly the full frame's value; a sixth
    less work at odometry size.
    """
    h, w = grey.shape[-2:]
    crop = border - radius - 1
    if crop <= 0 or min(h, w) - 2 * crop <= 2 * (radius + 1):
        return harris_response(grey, k, radius)
    response = grey.new_zeros(grey.shape)
    response[..., crop : h - crop, crop : w - crop] = harris_response(grey[..., crop : h - crop, crop : w - crop], k, radius)
    return response


def detect_corners(
    response: torch.Tensor, max_keypoints: int, cell: int = 8, border: int = 16, threshold: float = 1e-7
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Strongest local maxima, at most one per ``cell`` x ``cell`` block, with sub-pixel positions.

    Args:
        response: (B, 1, H, W) corner response.
        max_keypoints: N, keypoints kept per image.
        cell: block size of the non-maximum suppression; also spreads keypoints over the image.
        border: pixels at the image border where no keypoint is placed (room for descriptors).
        threshold: minimum response; blank images yield no keypoints.

    Returns:
        keypoints (B, N, 2) float x, y; scores (B, N); mask (B, N) bool, False for padding.
    """
    KORNIA_CHECK_SHAPE(response, ["B", "1", "H", "W"])
    bsz, _, h, w = response.shape
    r = response.clone()
    r[..., :border, :] = 0
    r[..., h - border :, :] = 0
    r[..., :, :border] = 0
    r[..., :, w - border :] = 0
    peak, index = F.max_pool2d(r, cell, cell, ceil_mode=True, return_indices=True)
    peak, index = peak.flatten(1), index.flatten(1)
    flat = r.flatten(1)
    y, x = index // w, index % w
    # a cell maximum must also beat its 8 neighbours, else two cells share one corner
    is_peak = peak > threshold
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                neighbour = flat.gather(1, ((y + dy).clamp(0, h - 1) * w + (x + dx).clamp(0, w - 1)))
                is_peak &= peak >= neighbour
    n = min(max_keypoints, peak.shape[1])
    score, order = torch.where(is_peak, peak, torch.zeros_like(peak)).topk(n, dim=1)
    y, x = y.gather(1, order), x.gather(1, order)
    mask = score > threshold

    def at(dy: int, dx: int) -> torch.Tensor:
        return flat.gather(1, (y + dy).clamp(0, h - 1) * w + (x + dx).clamp(0, w - 1))

    # quadratic fit of the response around the peak gives the sub-pixel offset
    centre = at(0, 0)
    offsets = []
    for lo, hi in ((at(0, -1), at(0, 1)), (at(-1, 0), at(1, 0))):
        curvature = lo + hi - 2 * centre
        step = torch.where(curvature < 0, 0.5 * (lo - hi) / curvature.clamp(max=-1e-12), torch.zeros_like(lo))
        offsets.append(step.clamp(-0.5, 0.5))
    keypoints = torch.stack([x + offsets[0], y + offsets[1]], dim=-1).float()
    return keypoints, score, mask


def brief_pattern(bits: int = 256, patch_size: int = 31, seed: int = 0) -> torch.Tensor:
    """Pairs of test points, isotropic Gaussian around the keypoint (BRIEF's G II layout).

    Returns:
        (bits, 2, 2) offsets in pixels: [pair, point a/b, (x, y)], inside the patch radius.
    """
    generator = torch.Generator().manual_seed(seed)
    radius = patch_size // 2
    points = torch.randn(bits, 2, 2, generator=generator) * (patch_size / 5.0)
    return points.clamp(-radius, radius)


def _orientation(smoothed: torch.Tensor, keypoints: torch.Tensor, radius: int) -> torch.Tensor:
    """Intensity-centroid angle of a disc (every second pixel) around each keypoint's nearest pixel.

    Whole-pixel lookups, as for the descriptors: a tenth of the cost of bilinear samples, and the
    angle only picks one of the pattern's bins. (Moments about the sub-pixel keypoint from the same
    lookups are far worse: the disc is then off-centre and its mean intensity biases the angle.)
    Keypoints sit further than ``radius`` from the border (``detect_corners``' border), so the disc
    needs no padding; centres are clamped for images too small to hold keypoints.

    Returns:
        (B, N) radians.
    """
    h, w = smoothed.shape[-2:]
    steps = torch.arange(-radius, radius + 1, 2)
    dy, dx = torch.meshgrid(steps, steps, indexing="ij")
    inside = dx**2 + dy**2 <= radius**2
    offsets = torch.stack([dx[inside], dy[inside]], dim=-1)  # (S, 2) x, y
    x = keypoints[..., 0].round().long().clamp(radius, w - 1 - radius)
    y = keypoints[..., 1].round().long().clamp(radius, h - 1 - radius)
    index = ((y * w + x)[..., None] + (offsets[:, 1] * w + offsets[:, 0])).clamp(0, h * w - 1)
    values = smoothed.flatten(1).gather(1, index.flatten(1)).view(index.shape)
    moments = values @ offsets.float()  # (B, N, 2): m10, m01
    return torch.atan2(moments[..., 1], moments[..., 0])


def rotated_patterns(pattern: torch.Tensor, bins: int) -> torch.Tensor:
    """Integer test-point offsets of ``pattern`` rotated to ``bins`` evenly spaced angles.

    Returns:
        (bins, D, 2, 2) long offsets [angle bin, pair, point a/b, (x, y)].
    """
    theta = torch.arange(bins, dtype=torch.float32) * (2 * math.pi / bins)
    cos, sin = torch.cos(theta)[:, None, None], torch.sin(theta)[:, None, None]
    x, y = pattern[..., 0], pattern[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1).round().long()


def describe(smoothed: torch.Tensor, keypoints: torch.Tensor, angles: torch.Tensor, patterns: torch.Tensor) -> torch.Tensor:
    """Oriented BRIEF descriptors as +-1 floats, so L2 matchers are exact Hamming matchers.

    Test points are looked up at whole pixels of the blurred image with the pattern rotated to the
    nearest of the precomputed angles, as ORB does: a gather costs a tenth of bilinear sampling
    (``index_select``, a third of the time of ``take`` or advanced indexing here). The
    image is edge-padded by the pattern's reach, so test points of keypoints near the border stay on
    their own row; frames are described one at a time so the (N, 2 D) index stays in cache.

    Args:
        smoothed: (B, 1, H, W) blurred grey image.
        keypoints: (B, N, 2) x, y pixels inside the image.
        angles: (B, N) radians.
        patterns: (A, D, 2, 2) offsets from :func:`rotated_patterns`.

    Returns:
        (B, N, D) float, each entry -1 or +1.
    """
    bsz, n = keypoints.shape[:2]
    h, w = smoothed.shape[-2:]
    bins, bits = patterns.shape[:2]
    margin = int(patterns.abs().max())
    flat = F.pad(smoothed, (margin,) * 4, mode="replicate").flatten(1)
    stride = w + 2 * margin
    # per angle bin, the offsets of every pair's first points, then of their second points: the two
    # looked-up halves compare as contiguous rows; int32 offsets halve the index's memory traffic
    table = (patterns[..., 1] * stride + patterns[..., 0]).transpose(1, 2).flatten(1).int()
    which = torch.round(angles * (bins / (2 * math.pi))).long() % bins
    centre = keypoints.round().long()
    base = ((centre[..., 1].clamp(0, h - 1) + margin) * stride + centre[..., 0].clamp(0, w - 1) + margin).int()
    descriptors = torch.empty(bsz, n, bits)
    for b in range(bsz):
        index = table.index_select(0, which[b]).add_(base[b, :, None]).view(-1)
        values = flat[b].index_select(0, index).view(n, 2, bits)
        descriptors[b] = values[:, 0] < values[:, 1]
    return descriptors.mul_(2).sub_(1)


class BinaryFeatures(torch.nn.Module):
    """Harris corners with oriented BRIEF descriptors, batched over frames.

    ``forward(grey)`` takes (B, 1, H, W) float grey images in [0, 1] and returns a dict:
    ``keypoints`` (B, N, 2) x, y pixels, ``scores`` (B, N), ``descriptors`` (B, N, D) +-1 floats,
    ``mask`` (B, N) bool (False marks padding where an image has fewer than N corners).
    """

    default_conf: dict[str, Any] = {
        "max_keypoints": 1000,
        "cell": 8,
        "border": 18,
        "harris_k": 0.04,
        "window_radius": 2,
        "threshold": 1e-7,
        "bits": 256,
        "patch_size": 31,
        "blur_sigma": 2.0,
        "angle_bins": 32,
        "orientation_radius": 12,
        "seed": 0,
    }

    def __init__(self, **conf: Any) -> None:
        super().__init__()
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"BinaryFeatures: unknown option(s) {sorted(unknown)}")
        self.conf = {**self.default_conf, **conf}
        c = self.conf
        pattern = brief_pattern(c["bits"], c["patch_size"], c["seed"])
        self.register_buffer("patterns", rotated_patterns(pattern, c["angle_bins"]), persistent=False)

    @torch.no_grad()
    def forward(self, grey: torch.Tensor) -> dict[str, torch.Tensor]:
        KORNIA_CHECK_SHAPE(grey, ["B", "1", "H", "W"])
        c = self.conf
        # frame by frame: the full-size passes of the response and the blur then stay in cache
        frames = grey.split(1)
        response = torch.cat([_interior_response(g, c["harris_k"], c["window_radius"], c["border"]) for g in frames])
        keypoints, scores, mask = detect_corners(response, c["max_keypoints"], c["cell"], c["border"], c["threshold"])
        smoothed = torch.cat([gaussian_blur(g, c["blur_sigma"]) for g in frames])
        angles = _orientation(smoothed, keypoints, c["orientation_radius"])
        descriptors = describe(smoothed, keypoints, angles, self.patterns)
        return {"keypoints": keypoints, "scores": scores, "descriptors": descriptors, "mask": mask}

"""A rendered indoor room with exact ground truth: photo-textured walls, posters, ray-cast views."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch
import torch.nn.functional as F
from skimage import data as skimage_data
from torch import Tensor

from ..errors import InputError
from .arguments import describe

__all__ = ["ROOM_MIN", "ROOM_MAX", "FACES", "TEXELS_PER_METER", "Poster", "POSTERS", "render_room", "surface_color"]

# A 6 m (x) by 3 m (y) by 5 m (z) room centred on the origin; y points down like the camera's, so the
# floor is at y = +1.5 and an eye height of 1.5 m is y = 0.
ROOM_MIN = (-3.0, -1.5, -2.5)


ROOM_MAX = (3.0, 1.5, 2.5)


# Face index = 2 * axis + (1 if at the max bound else 0).
FACES = ("left", "right", "ceiling", "floor", "back", "front")


TEXELS_PER_METER = 200


# (axis, sign) of each face's u (rightwards) and v (downwards) texture axes as seen from inside the room,
# so that no photo appears mirrored; u and v are metres from the face's top-left corner.
_FACE_UV = (
    ((2, 1), (1, 1)),  # left (x = min): looking -x, right is +z
    ((2, -1), (1, 1)),  # right (x = max): looking +x, right is -z
    ((0, 1), (2, 1)),  # ceiling (y = min): looking up, image top towards the back wall
    ((0, 1), (2, -1)),  # floor (y = max): looking down, image top towards the front wall
    ((0, -1), (1, 1)),  # back (z = min): looking -z, right is -x
    ((0, 1), (1, 1)),  # front (z = max)
)


# Per face: grey skimage photo tiled as the background, its tile size in metres and an RGB tint.
_BACKGROUNDS = (
    ("grass", 1.2, (0.55, 0.85, 0.45)),
    ("gravel", 1.0, (0.45, 0.75, 0.85)),
    ("brick", 1.5, (0.85, 0.85, 0.95)),
    ("gravel", 1.0, (0.90, 0.70, 0.45)),
    ("brick", 1.5, (0.95, 0.80, 0.60)),
    ("brick", 1.5, (0.95, 0.55, 0.45)),
)


_FRAME_WIDTH = 0.04  # dark frame around each poster, metres: strong corners at the poster's edge


@dataclass(frozen=True)
class Poster:
    """A skimage photo hung on a room surface.

    Attributes:
        image: name of the ``skimage.data`` function (``"stereo_motorcycle"`` uses the left view).
        face: one of ``FACES``.
        u: horizontal position of the centre, metres right of the face's top-left corner seen from inside.
        v: vertical position of the centre, metres below that corner.
        width: width in metres; the height follows the photo's aspect ratio.
    """

    image: str
    face: str
    u: float
    v: float
    width: float

    @property
    def height(self) -> float:
        """Height in metres."""
        photo = _photo(self.image)
        return self.width * photo.shape[1] / photo.shape[2]

    def corners(self) -> Tensor:
        """World coordinates ``(4, 3)`` of the top-left, top-right, bottom-right, bottom-left corners."""
        du, dv = self.width / 2, self.height / 2
        uv = torch.tensor([[-du, -dv], [du, -dv], [du, dv], [-du, dv]]) + torch.tensor([self.u, self.v])
        return _face_points(FACES.index(self.face), uv)


# Eye level is v = 1.5 on the walls. Photos with COCO objects: astronaut and camera (person), chelsea (cat),
# coffee (cup) and stereo_motorcycle (motorcycle).
POSTERS = (
    Poster("astronaut", "front", 1.6, 1.35, 1.5),
    Poster("chelsea", "front", 4.3, 1.45, 1.5),
    Poster("coffee", "back", 1.5, 1.45, 1.5),
    Poster("stereo_motorcycle", "back", 4.4, 1.4, 1.6),
    Poster("rocket", "right", 1.4, 1.4, 1.4),
    Poster("text", "right", 3.6, 1.5, 1.2),
    Poster("camera", "left", 1.3, 1.35, 1.2),
    Poster("hubble_deep_field", "left", 3.7, 1.45, 1.1),
    Poster("immunohistochemistry", "floor", 3.0, 2.5, 1.6),
    Poster("coins", "ceiling", 2.0, 2.5, 1.2),
    Poster("colorwheel", "ceiling", 4.2, 2.5, 1.0),
)


def _face_extent(face: int) -> tuple[float, float]:
    """Size ``(u, v)`` in metres of a face."""
    (u_axis, _), (v_axis, _) = _FACE_UV[face]
    return ROOM_MAX[u_axis] - ROOM_MIN[u_axis], ROOM_MAX[v_axis] - ROOM_MIN[v_axis]


def _face_points(face: int, uv: Tensor) -> Tensor:
    """World points ``(N, 3)`` of face coordinates ``uv: (N, 2)`` in metres."""
    axis = face // 2
    points = torch.empty(uv.shape[0], 3)
    points[:, axis] = ROOM_MAX[axis] if face % 2 else ROOM_MIN[axis]
    for column, (uv_axis, sign) in enumerate(_FACE_UV[face]):
        origin = ROOM_MIN[uv_axis] if sign > 0 else ROOM_MAX[uv_axis]
        points[:, uv_axis] = origin + sign * uv[:, column]
    return points


@lru_cache(maxsize=None)
def _photo(name: str) -> Tensor:
    """A skimage photo as float ``(3, h, w)`` in [0, 255]."""
    image = getattr(skimage_data, name)()
    if name == "stereo_motorcycle":
        image = image[0]
    photo = torch.from_numpy(image).float()
    return photo.expand(3, -1, -1) if photo.ndim == 2 else photo.permute(2, 0, 1)[:3]


def _resize(image: Tensor, height: int, width: int) -> Tensor:
    """Antialiased bilinear resize of ``(3, h, w)`` to ``(3, height, width)``."""
    resized = F.interpolate(image[None], size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return resized[0]


def _face_texture(face: int) -> Tensor:
    """Texels ``(3, v_texels, u_texels)`` in [0, 255] of one face: tinted tiles plus its posters."""
    extent_u, extent_v = _face_extent(face)
    width, height = round(extent_u * TEXELS_PER_METER), round(extent_v * TEXELS_PER_METER)
    name, tile_metres, tint = _BACKGROUNDS[face]
    side = round(tile_metres * TEXELS_PER_METER)
    tile = _resize(_photo(name), side, side).transpose(1, 2)  # brick courses run vertically in the photo
    # Mirrored repeats make the tiling seamless, so no straight seam lines fake extra corners.
    tile = torch.cat([tile, tile.flip(2)], 2)
    tile = torch.cat([tile, tile.flip(1)], 1)
    reps_v, reps_u = -(-height // tile.shape[1]), -(-width // tile.shape[2])
    texture = tile.repeat(1, reps_v, reps_u)[:, :height, :width]
    # A slow brightness wave breaks the period of the tiling, which would otherwise alias feature matches.
    u = torch.arange(width) / TEXELS_PER_METER
    v = torch.arange(height)[:, None] / TEXELS_PER_METER
    wave = 0.85 + 0.15 * torch.sin(2 * math.pi * u / 2.3 + face) * torch.cos(2 * math.pi * v / 1.7 + 2 * face)
    texture = (texture * wave * torch.tensor(tint)[:, None, None] * 1.15).clamp(0, 255)
    for poster in POSTERS:
        if FACES.index(poster.face) != face:
            continue
        left = round((poster.u - poster.width / 2) * TEXELS_PER_METER)
        top = round((poster.v - poster.height / 2) * TEXELS_PER_METER)
        photo_w, photo_h = round(poster.width * TEXELS_PER_METER), round(poster.height * TEXELS_PER_METER)
        border = round(_FRAME_WIDTH * TEXELS_PER_METER)
        texture[:, top - border:top + photo_h + border, left - border:left + photo_w + border] = 20.0
        texture[:, top:top + photo_h, left:left + photo_w] = _resize(_photo(poster.image), photo_h, photo_w)
    return texture


_GUTTER = 2  # texels of replicated edge around each face in the atlas, so bilinear taps never reach another face


@lru_cache(maxsize=1)
def _atlas() -> tuple[Tensor, Tensor, Tensor]:
    """All face textures in one image, laid out so that texel coordinates are cheap to compute.

    Face ``2 * axis + side`` sits in column block ``side`` and row block ``axis``. Each texture is stored
    flipped where needed so that its texel coordinates grow with the world coordinates: u with z on the
    x faces and with x on the others, v with z on the y faces and with y on the others.

    Returns:
        atlas: ``(1, 3, Ha, Wa)`` float texels in [0, 255].
        column: ``(2,)`` grid_sample x offset of each side's column block.
        row: ``(3,)`` grid_sample y offset of each axis's row block.
    """
    textures = []
    for face in range(len(FACES)):
        texture = _face_texture(face)
        (_, u_sign), (_, v_sign) = _FACE_UV[face]
        flips = [dim for dim, sign in ((2, u_sign), (1, v_sign)) if sign < 0]
        textures.append(texture.flip(flips) if flips else texture)
    block_width = max(texture.shape[2] for texture in textures) + 2 * _GUTTER
    block_heights = [max(textures[2 * axis].shape[1], textures[2 * axis + 1].shape[1]) + 2 * _GUTTER
                     for axis in range(3)]
    atlas = torch.zeros(3, sum(block_heights), 2 * block_width)
    tops = [sum(block_heights[:axis]) for axis in range(3)]
    for face, texture in enumerate(textures):
        padded = F.pad(texture[None], (_GUTTER,) * 4, mode="replicate")[0]
        top, left = tops[face // 2], (face % 2) * block_width
        atlas[:, top:top + padded.shape[1], left:left + padded.shape[2]] = padded
    # grid_sample with align_corners=False maps texel coordinate x (edges at integers) to 2 x / Wa - 1.
    column = torch.tensor([side * block_width + _GUTTER for side in range(2)]) * 2 / atlas.shape[2] - 1
    row = torch.tensor([top + _GUTTER for top in tops]) * 2 / atlas.shape[1] - 1
    return atlas[None].contiguous(), column.float(), row.float()


def _shade(offsets: Tensor, axis: Tensor, side: Tensor) -> Tensor:
    """Bilinear texture colours ``(3, B, P)`` in [0, 255] of surface points.

    Args:
        offsets: ``(B, 3, P)`` points minus ``ROOM_MIN``.
        axis: ``(B, P)`` long, the axis of each point's face.
        side: ``(B, P)`` bool, whether that face is at the axis's max bound.
    """
    atlas, column, row = _atlas()
    on_x, on_y = axis == 0, axis == 1
    u = torch.where(on_x, offsets[:, 2], offsets[:, 0])
    v = torch.where(on_y, offsets[:, 2], offsets[:, 1])
    grid = torch.stack([u.mul_(2 * TEXELS_PER_METER / atlas.shape[3]).add_(torch.where(side, column[1], column[0])),
                        v.mul_(2 * TEXELS_PER_METER / atlas.shape[2]).add_(row.take(axis))], -1)
    return F.grid_sample(atlas, grid.view(1, -1, grid.shape[-2], 2), mode="bilinear", align_corners=False)[0]


def surface_color(points: Tensor) -> Tensor:
    """Texture colour of points on the room's surface, looked up directly without ray casting.

    Args:
        points: ``(N, 3)`` world points on the walls, floor or ceiling (the nearest face is used).

    Returns:
        ``(N, 3)`` float RGB in [0, 255].
    """
    if not (isinstance(points, Tensor) and points.ndim == 2 and points.shape[1] == 3):
        raise InputError(f"surface_color: points must be a (N, 3) tensor, got {describe(points)}")
    offsets = points.float() - torch.tensor(ROOM_MIN)
    distances = torch.cat([offsets.abs(), (offsets - torch.tensor(ROOM_MAX) + torch.tensor(ROOM_MIN)).abs()], 1)
    nearest = distances.argmin(1)  # (N,) in 0..5: three min sides then three max sides
    return _shade(offsets.T[None], (nearest % 3)[None], (nearest >= 3)[None])[:, 0].T


def render_room(
    rotations: Tensor,
    centers: Tensor,
    intrinsics: Tensor,
    size: tuple[int, int] = (480, 640),
    chunk_size: int = 2,
) -> Tensor:
    """Ray-cast the textured room from each camera.

    Pixel ``(u, v)`` (integer column, row) is the ray through ``K^-1 [u, v, 1]``, the OpenCV convention, so a
    world point ``X`` appears at pixel ``K R^T (X - c)`` after dividing by depth.

    Args:
        rotations: ``(T, 3, 3)`` camera-to-world rotations (OpenCV camera: x right, y down, z forward).
        centers: ``(T, 3)`` camera centres in world coordinates, inside the room.
        intrinsics: ``(3, 3)`` camera matrix in pixels.
        size: ``(H, W)`` of the images.
        chunk_size: frames cast together; bounds working memory to about ``chunk_size * H * W * 100`` bytes.

    Returns:
        ``(T, 3, H, W)`` uint8 RGB.
    """
    if not (isinstance(rotations, Tensor) and rotations.ndim == 3 and rotations.shape[1:] == (3, 3)):
        raise InputError(f"render_room: rotations must be a (T, 3, 3) tensor, got {describe(rotations)}")
    if not (isinstance(centers, Tensor) and centers.shape == (rotations.shape[0], 3)):
        raise InputError(f"render_room: centers must be a (T, 3) tensor matching rotations, got {describe(centers)}")
    if not (isinstance(intrinsics, Tensor) and intrinsics.shape == (3, 3)):
        raise InputError(f"render_room: intrinsics must be a (3, 3) tensor, got {describe(intrinsics)}")
    height, width = size
    if height < 1 or width < 1 or chunk_size < 1:
        raise InputError(f"render_room: size and chunk_size must be positive, got {size} and {chunk_size}")
    inside = (centers > torch.tensor(ROOM_MIN)) & (centers < torch.tensor(ROOM_MAX))
    if not bool(inside.all()):
        raise InputError(f"render_room: every camera centre must lie strictly inside {ROOM_MIN}..{ROOM_MAX}")
    rows, columns = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pixels = torch.stack([columns.flatten(), rows.flatten(), torch.ones(height * width, dtype=torch.long)])
    rays = (torch.linalg.inv(intrinsics.double()) @ pixels.double()).float()  # (3, H*W) in camera coordinates
    frames = torch.empty(rotations.shape[0], 3, height, width, dtype=torch.uint8)
    for start in range(0, rotations.shape[0], chunk_size):
        stop = min(start + chunk_size, rotations.shape[0])
        colors = _cast(rotations[start:stop].float(), centers[start:stop].float(), rays)
        frames[start:stop] = colors.view(3, stop - start, height, width).transpose(0, 1).add_(0.5)
    return frames


def _cast(rotations: Tensor, centers: Tensor, rays: Tensor) -> Tensor:
    """Colours ``(3, B, P)`` seen along camera rays ``(3, P)`` from cameras ``(B, 3, 3)``, ``(B, 3)``."""
    directions = rotations @ rays  # (B, 3, P) in world coordinates
    inverse = directions.reciprocal()
    to_max = (torch.tensor(ROOM_MAX) - centers)[..., None]
    to_min = (torch.tensor(ROOM_MIN) - centers)[..., None]
    # The exit distance along each axis is the positive one of the two plane distances; a zero direction
    # component gives +inf and -inf (never nan, as the centre is strictly inside), so it never wins the min.
    exits = torch.maximum(inverse * to_max, inverse.mul_(to_min))
    distance, axis = exits.min(1)  # (B, P): the first of the three exit planes the ray reaches
    side = directions.gather(1, axis[:, None])[:, 0] > 0
    offsets = directions.mul_(distance[:, None]).add_(centers[..., None] - torch.tensor(ROOM_MIN)[:, None])
    return _shade(offsets, axis, side)

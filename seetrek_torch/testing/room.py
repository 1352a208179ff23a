"""A rendered indoor room with exact ground truth: photo-textured walls, posters, boards, ray-cast views."""

from __future__ import annotations

import importlib.util
import math
import os
from dataclasses import dataclass
from functools import lru_cache
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from skimage import data as skimage_data
from torch import Tensor

from ..errors import InputError
from .arguments import describe

__all__ = ["ROOM_MIN", "ROOM_MAX", "FACES", "TEXELS_PER_METER", "FRAME_WIDTH", "Poster", "POSTERS", "Board",
           "render_room", "surface_color", "photo"]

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


FRAME_WIDTH = 0.04  # dark frame around each poster by default, metres: strong corners at the poster's edge


@dataclass(frozen=True)
class Poster:
    """A photo hung on a room surface.

    Attributes:
        image: the photo's name (see :func:`photo`).
        face: one of ``FACES``.
        u: horizontal position of the centre, metres right of the face's top-left corner seen from inside.
        v: vertical position of the centre, metres below that corner.
        width: width in metres; the height follows the (cropped) photo's aspect ratio.
        crop: ``(left, top, right, bottom)`` fractions of the photo to show, ``None`` for all of it.
        mirror: show the photo mirrored left to right.
        frame: width in metres of the dark frame around the photo (0 for none; a dark frame makes the
            detector see a TV at times).
    """

    image: str
    face: str
    u: float
    v: float
    width: float
    crop: Optional[tuple[float, float, float, float]] = None
    mirror: bool = False
    frame: float = FRAME_WIDTH

    def __post_init__(self) -> None:
        if self.face not in FACES:
            raise InputError(f"Poster {self.image!r}: face must be one of {FACES}, got {self.face!r}")
        _check_shown("Poster", self)

    @property
    def height(self) -> float:
        """Height in metres."""
        return _shown_height(self)

    def corners(self) -> Tensor:
        """World coordinates ``(4, 3)`` of the top-left, top-right, bottom-right, bottom-left corners."""
        du, dv = self.width / 2, self.height / 2
        uv = torch.tensor([[-du, -dv], [du, -dv], [du, dv], [-du, dv]]) + torch.tensor([self.u, self.v])
        return _face_points(FACES.index(self.face), uv)


@dataclass(frozen=True)
class Board:
    """A photo on a free-standing board: a thin upright rectangle inside the room, in a dark frame like a
    poster's (unless ``frame`` is 0). Its front shows the photo, its back dark grey gravel; it hides the walls
    and the boards behind it.

    Attributes:
        image: the photo's name (see :func:`photo`).
        center: world ``(x, y, z)`` of the photo's centre, metres.
        yaw_degrees: the yaw of a camera facing its front (the camera paths' convention: 0 looks at the
            front wall, +z; 90 at the right wall), so that a board at 0 is oriented like a front-wall poster.
        width: width of the photo in metres; the height follows the (cropped) photo's aspect ratio.
        crop: ``(left, top, right, bottom)`` fractions of the photo to show, ``None`` for all of it.
        mirror: show the photo mirrored left to right.
        frame: width in metres of the dark frame around the photo, which the board's edge includes.
    """

    image: str
    center: tuple[float, float, float]
    yaw_degrees: float
    width: float
    crop: Optional[tuple[float, float, float, float]] = None
    mirror: bool = False
    frame: float = FRAME_WIDTH

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", tuple(float(x) for x in self.center))
        if len(self.center) != 3:
            raise InputError(f"Board {self.image!r}: center must be (x, y, z), got {self.center}")
        _check_shown("Board", self)

    @property
    def height(self) -> float:
        """Height of the photo in metres."""
        return _shown_height(self)

    def axes(self) -> Tensor:
        """``(3, 3)`` rows: the photo's rightward and downward directions and the direction it faces
        away from (a viewer of its front looks along it), in world coordinates."""
        yaw = math.radians(self.yaw_degrees)
        return torch.tensor([[math.cos(yaw), 0.0, -math.sin(yaw)], [0.0, 1.0, 0.0],
                             [math.sin(yaw), 0.0, math.cos(yaw)]])

    def corners(self) -> Tensor:
        """World coordinates ``(4, 3)`` of the photo's top-left, top-right, bottom-right, bottom-left corners."""
        du, dv = self.width / 2, self.height / 2
        uv = torch.tensor([[-du, -dv], [du, -dv], [du, dv], [-du, dv]])
        return torch.tensor(self.center) + uv @ self.axes()[:2]


def _check_shown(kind: str, item: "Poster | Board") -> None:
    """Normalise a poster's or board's crop to a tuple and check its crop and width (the photo itself is
    loaded when first needed)."""
    if item.crop is not None:
        object.__setattr__(item, "crop", _checked_crop(item.image, item.crop))
    if not (isinstance(item.width, (int, float)) and item.width > 0):
        raise InputError(f"{kind} {item.image!r}: width must be positive metres, got {item.width!r}")
    if not (isinstance(item.frame, (int, float)) and item.frame >= 0):
        raise InputError(f"{kind} {item.image!r}: frame must be >= 0 metres, got {item.frame!r}")


def _shown_height(item: "Poster | Board") -> float:
    """Height in metres of a poster's or board's photo: its width over the (cropped) photo's aspect ratio."""
    shown = photo(item.image, item.crop, item.mirror)
    return item.width * shown.shape[1] / shown.shape[2]


def _checked_crop(name: str, crop) -> tuple[float, float, float, float]:
    """``crop`` as a tuple of four fractions, after checking them."""
    try:
        left, top, right, bottom = (float(x) for x in crop)
    except (TypeError, ValueError):
        raise InputError(f"photo {name!r}: crop must be four numbers (left, top, right, bottom), "
                         f"got {crop!r}") from None
    if not (0 <= left < right <= 1 and 0 <= top < bottom <= 1):
        raise InputError(f"photo {name!r}: crop must be (left, top, right, bottom) fractions with "
                         f"0 <= left < right <= 1 and 0 <= top < bottom <= 1, got {crop}")
    return left, top, right, bottom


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
    """A photo as float ``(3, h, w)`` in [0, 255] (see :func:`photo`)."""
    if name.endswith(".jpg"):
        image = _ultralytics_asset(name)
    elif name in ("stereo_motorcycle", "stereo_motorcycle_right"):
        image = skimage_data.stereo_motorcycle()[0 if name == "stereo_motorcycle" else 1]
    elif callable(getattr(skimage_data, name, None)) and not name.startswith("_"):
        image = getattr(skimage_data, name)()
    else:
        raise InputError(f"unknown photo {name!r}: not a skimage.data function nor an Ultralytics asset")
    pixels = torch.from_numpy(image).float()
    return pixels.expand(3, -1, -1) if pixels.ndim == 2 else pixels.permute(2, 0, 1)[:3]


def _ultralytics_asset(name: str):
    """An image of the Ultralytics package's ``assets`` folder as a uint8 ``(h, w, 3)`` array."""
    from PIL import Image
    import numpy as np

    spec = importlib.util.find_spec("ultralytics")
    if spec is None or spec.origin is None:
        raise InputError(f"photo {name!r} is an Ultralytics asset, but ultralytics is not installed")
    path = os.path.join(os.path.dirname(spec.origin), "assets", name)
    if not os.path.isfile(path):
        raise InputError(f"photo {name!r}: no such file in the Ultralytics assets ({path})")
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB")).copy()


def photo(name: str, crop: Optional[Sequence[float]] = None, mirror: bool = False) -> Tensor:
    """A photo as shown on a poster or board: float ``(3, h, w)`` in [0, 255] (kept: do not modify it).

    Args:
        name: a ``skimage.data`` function (``"stereo_motorcycle"`` is its left view,
            ``"stereo_motorcycle_right"`` its right view) or an image of the Ultralytics package's assets
            (``"bus.jpg"``, ``"zidane.jpg"``; needs ultralytics installed).
        crop: ``(left, top, right, bottom)`` fractions of the photo to keep, ``None`` for all of it.
        mirror: flip it left to right.
    """
    return _shown(name, None if crop is None else _checked_crop(name, crop), bool(mirror))


@lru_cache(maxsize=None)
def _shown(name: str, crop: Optional[tuple[float, float, float, float]], mirror: bool) -> Tensor:
    image = _photo(name)
    if crop is not None:
        left, top, right, bottom = crop
        height, width = image.shape[1:]
        image = image[:, round(top * height):round(bottom * height), round(left * width):round(right * width)]
    return image.flip(2) if mirror else image


def _resize(image: Tensor, height: int, width: int) -> Tensor:
    """Antialiased bilinear resize of ``(3, h, w)`` to ``(3, height, width)``."""
    resized = F.interpolate(image[None], size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return resized[0]


def _face_texture(face: int, posters: tuple[Poster, ...]) -> Tensor:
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
    for poster in posters:
        if FACES.index(poster.face) != face:
            continue
        left = round((poster.u - poster.width / 2) * TEXELS_PER_METER)
        top = round((poster.v - poster.height / 2) * TEXELS_PER_METER)
        photo_w, photo_h = round(poster.width * TEXELS_PER_METER), round(poster.height * TEXELS_PER_METER)
        border = round(poster.frame * TEXELS_PER_METER)
        texture[:, top - border:top + photo_h + border, left - border:left + photo_w + border] = 20.0
        shown = photo(poster.image, poster.crop, poster.mirror)
        texture[:, top:top + photo_h, left:left + photo_w] = _resize(shown, photo_h, photo_w)
    return texture


_GUTTER = 2  # texels of replicated edge around each face in the atlas, so bilinear taps never reach another face


@lru_cache(maxsize=2)  # ~64 MB each
def _atlas(posters: tuple[Poster, ...]) -> tuple[Tensor, Tensor, Tensor]:
    """All face textures with ``posters`` in one image, laid out so that texel coordinates are cheap to compute.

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
        texture = _face_texture(face, posters)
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


def _shade(offsets: Tensor, axis: Tensor, side: Tensor, posters: tuple[Poster, ...]) -> Tensor:
    """Bilinear texture colours ``(3, B, P)`` in [0, 255] of surface points.

    Args:
        offsets: ``(B, 3, P)`` points minus ``ROOM_MIN``.
        axis: ``(B, P)`` long, the axis of each point's face.
        side: ``(B, P)`` bool, whether that face is at the axis's max bound.
        posters: the posters on the surfaces.
    """
    atlas, column, row = _atlas(posters)
    on_x, on_y = axis == 0, axis == 1
    u = torch.where(on_x, offsets[:, 2], offsets[:, 0])
    v = torch.where(on_y, offsets[:, 2], offsets[:, 1])
    grid = torch.stack([u.mul_(2 * TEXELS_PER_METER / atlas.shape[3]).add_(torch.where(side, column[1], column[0])),
                        v.mul_(2 * TEXELS_PER_METER / atlas.shape[2]).add_(row.take(axis))], -1)
    return F.grid_sample(atlas, grid.view(1, -1, grid.shape[-2], 2), mode="bilinear", align_corners=False)[0]


def surface_color(points: Tensor, posters: Sequence[Poster] = POSTERS) -> Tensor:
    """Texture colour of points on the room's surface, looked up directly without ray casting.

    Args:
        points: ``(N, 3)`` world points on the walls, floor or ceiling (the nearest face is used).
        posters: the posters on the surfaces, as for :func:`render_room`.

    Returns:
        ``(N, 3)`` float RGB in [0, 255].
    """
    if not (isinstance(points, Tensor) and points.ndim == 2 and points.shape[1] == 3):
        raise InputError(f"surface_color: points must be a (N, 3) tensor, got {describe(points)}")
    posters = _items("surface_color", "posters", posters, Poster)
    offsets = points.float() - torch.tensor(ROOM_MIN)
    distances = torch.cat([offsets.abs(), (offsets - torch.tensor(ROOM_MAX) + torch.tensor(ROOM_MIN)).abs()], 1)
    nearest = distances.argmin(1)  # (N,) in 0..5: three min sides then three max sides
    return _shade(offsets.T[None], (nearest % 3)[None], (nearest >= 3)[None], posters)[:, 0].T


def _items(function: str, name: str, items, kind: type) -> tuple:
    """``items`` as a tuple (hashable, for the texture caches), after checking that each is a ``kind``."""
    if isinstance(items, (str, bytes)) or not isinstance(items, Sequence):
        raise InputError(f"{function}: {name} must be a sequence of {kind.__name__}, got {type(items).__name__}")
    items = tuple(items)
    for item in items:
        if not isinstance(item, kind):
            raise InputError(f"{function}: {name} must hold {kind.__name__} objects, got a {type(item).__name__}")
    return items


def render_room(
    rotations: Tensor,
    centers: Tensor,
    intrinsics: Tensor,
    size: tuple[int, int] = (480, 640),
    chunk_size: int = 2,
    posters: Sequence[Poster] = POSTERS,
    boards: Sequence[Board] = (),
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
        posters: the photos hung on the walls, floor and ceiling (each set's textures are built once and
            kept for the next call; the last two sets are kept).
        boards: free-standing photo boards inside the room, in front of the walls and of each other.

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
    posters = _items("render_room", "posters", posters, Poster)
    boards = _items("render_room", "boards", boards, Board)
    for board in boards:  # its corners, frame included, strictly inside the room
        corners = board.corners()
        if bool((corners <= torch.tensor(ROOM_MIN) + board.frame).any()
                or (corners >= torch.tensor(ROOM_MAX) - board.frame).any()):
            raise InputError(f"render_room: board {board.image!r} at {board.center} must lie inside the room")
    inside = (centers > torch.tensor(ROOM_MIN)) & (centers < torch.tensor(ROOM_MAX))
    if not bool(inside.all()):
        raise InputError(f"render_room: every camera centre must lie strictly inside {ROOM_MIN}..{ROOM_MAX}")
    rows, columns = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pixels = torch.stack([columns.flatten(), rows.flatten(), torch.ones(height * width, dtype=torch.long)])
    rays = _times(torch.linalg.inv(intrinsics.double()), pixels.double()).float()  # (3, H*W), camera coordinates
    frames = torch.empty(rotations.shape[0], 3, height, width, dtype=torch.uint8)
    for start in range(0, rotations.shape[0], chunk_size):
        stop = min(start + chunk_size, rotations.shape[0])
        colors = _cast(rotations[start:stop].float(), centers[start:stop].float(), rays, posters, boards)
        frames[start:stop] = colors.view(3, stop - start, height, width).transpose(0, 1).add_(0.5)
    return frames


def _times(matrices: Tensor, vectors: Tensor) -> Tensor:
    """``matrices (..., 3, 3) @ vectors (..., 3, P)`` as three products and two sums in a fixed order: a
    matrix product's rounding depends on how its kernel splits the work (the number of threads, the CPU),
    and a grey level of difference in a few pixels sends an H.264 encode and the odometry elsewhere."""
    columns = matrices.unsqueeze(-1)  # (..., 3, 3, 1)
    rows = vectors.unsqueeze(-3)  # (..., 1, 3, P)
    first, second, third = (columns[..., j, :] * rows[..., j, :] for j in range(3))
    return first + second + third


def _cast(rotations: Tensor, centers: Tensor, rays: Tensor, posters: tuple[Poster, ...],
          boards: tuple[Board, ...]) -> Tensor:
    """Colours ``(3, B, P)`` seen along camera rays ``(3, P)`` from cameras ``(B, 3, 3)``, ``(B, 3)``."""
    directions = _times(rotations, rays)  # (B, 3, P) in world coordinates
    inverse = directions.reciprocal()
    to_max = (torch.tensor(ROOM_MAX) - centers)[..., None]
    to_min = (torch.tensor(ROOM_MIN) - centers)[..., None]
    # The exit distance along each axis is the positive one of the two plane distances; a zero direction
    # component gives +inf and -inf (never nan, as the centre is strictly inside), so it never wins the min.
    exits = torch.maximum(inverse * to_max, inverse.mul_(to_min))
    distance, axis = exits.min(1)  # (B, P): the first of the three exit planes the ray reaches
    side = directions.gather(1, axis[:, None])[:, 0] > 0
    hits = _hit_boards(directions, centers, distance, boards) if boards else None
    offsets = directions.mul_(distance[:, None]).add_(centers[..., None] - torch.tensor(ROOM_MIN)[:, None])
    colors = _shade(offsets, axis, side, posters)
    if hits is not None:
        _shade_boards(colors, hits, boards)
    return colors


# A board's back: the grey gravel photo, darkened (textured, so a view of it still has features to track).
_BOARD_BACK = ("gravel", 0.6)


@lru_cache(maxsize=2)
def _board_textures(boards: tuple[Board, ...]) -> tuple[tuple[Tensor, Tensor], ...]:
    """Per board its front and back ``(1, 3, h, w)`` texels, ``TEXELS_PER_METER`` as the walls: the photo in
    its dark frame, and the back (seen from behind it is mirrored, which gravel does not show)."""
    textures = []
    name, gain = _BOARD_BACK
    for board in boards:
        border = round(board.frame * TEXELS_PER_METER)
        photo_w, photo_h = round(board.width * TEXELS_PER_METER), round(board.height * TEXELS_PER_METER)
        front = torch.full((3, photo_h + 2 * border, photo_w + 2 * border), 20.0)
        front[:, border:border + photo_h, border:border + photo_w] = _resize(
            photo(board.image, board.crop, board.mirror), photo_h, photo_w)
        back = _resize(_photo(name), *front.shape[1:]) * gain
        textures.append((front[None].contiguous(), back[None].contiguous()))
    return tuple(textures)


def _hit_boards(directions: Tensor, centers: Tensor, distance: Tensor,
                boards: tuple[Board, ...]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The nearest board each ray meets before the walls.

    Args:
        directions: ``(B, 3, P)`` world ray directions (any length: distances are multiples of them).
        centers: ``(B, 3)`` ray origins.
        distance: ``(B, P)`` where each ray meets the walls, in multiples of its direction.

    Returns:
        board ``(B, P)`` long, the board's index or -1; ``(B, P)`` metres right of and below the board's
        top-left corner (frame included) where the ray meets it; ``(B, P)`` bool, whether it sees the front.
    """
    nearest = distance.clone()
    board = torch.full(distance.shape, -1, dtype=torch.long)
    across, down = torch.zeros_like(distance), torch.zeros_like(distance)
    front = torch.zeros_like(distance, dtype=torch.bool)
    for index, item in enumerate(boards):
        axes = item.axes()  # right, down, forward
        half_w, half_h = item.width / 2 + item.frame, item.height / 2 + item.frame
        along = _times(axes, directions)  # (B, 3, P): the rays in the board's axes
        origins = (centers - torch.tensor(item.center))[..., None]
        offset = _times(axes, origins)[..., 0]  # (B, 3): the origins in the board's axes
        t = -offset[:, 2:] / along[:, 2]  # where each ray meets the board's plane
        u = offset[:, 0:1] + t * along[:, 0]
        v = offset[:, 1:2] + t * along[:, 1]
        hit = (t > 0) & (t < nearest) & (u.abs() <= half_w) & (v.abs() <= half_h)
        nearest = torch.where(hit, t, nearest)
        board = torch.where(hit, index, board)
        across = torch.where(hit, u + half_w, across)
        down = torch.where(hit, v + half_h, down)
        front = torch.where(hit, along[:, 2] > 0, front)
    return board, across, down, front


def _shade_boards(colors: Tensor, hits: tuple[Tensor, Tensor, Tensor, Tensor], boards: tuple[Board, ...]) -> None:
    """Overwrite ``colors`` ``(3, B, P)`` where rays meet a board with its photo (front) or its back."""
    board, across, down, front = hits
    for index, textures in enumerate(_board_textures(boards)):
        seen = board == index
        for texture, shown in zip(textures, (seen & front, seen & ~front)):
            if not bool(shown.any()):
                continue
            _, _, height, width = texture.shape
            grid = torch.stack([across[shown] * (2 * TEXELS_PER_METER / width) - 1,
                                down[shown] * (2 * TEXELS_PER_METER / height) - 1], -1)
            sampled = F.grid_sample(texture, grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                                    align_corners=False)
            colors[:, shown] = sampled[0, :, 0]

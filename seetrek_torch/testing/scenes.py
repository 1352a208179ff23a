"""Rooms with objects of known class and position: COCO-class photos on posters and boards, and their truth.

Each :class:`ObjectScene` is a layout of the rendered room (its posters and free-standing boards) with a
camera path through it; its ``objects`` are the photos the detector recognises, each with its COCO class
and its 3D centre in world metres (the photo's corners' mean), the answers a scene's counts and positions
are scored against. The photos and sizes are ones the detector (``yolo26n`` at 640) finds in the path's
views; see ``benchmarks/bench_objects.py`` and its README section for the measured rates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import torch
from torch import Tensor

from ..errors import InputError
from .arguments import describe
from .camera_paths import orbit_path, smooth_path
from .room import ROOM_MAX, ROOM_MIN, Board, Poster, render_room

__all__ = ["SceneObject", "ObjectScene", "OBJECT_SCENES", "project_objects", "room_diagonal"]


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene: a photo of a COCO-class thing on a poster or board.

    Attributes:
        label: the COCO class name the detector gives it.
        item: the poster or board showing it.
        incidental: other COCO classes the photo really shows (the table under a cup), not counted.
    """

    label: str
    item: Union[Poster, Board]
    incidental: tuple[str, ...] = ()

    @property
    def center(self) -> Tensor:
        """``(3,)`` float32 world centre of the photo, metres."""
        return self.item.corners().mean(0)


@dataclass(frozen=True)
class ObjectScene:
    """A room with objects and a camera path through it.

    Attributes:
        name: short id.
        objects: the counted objects, with their truth.
        decor: posters without COCO objects (texture for the odometry, things for the detector to ignore).
        num_frames: frames of the path at 30 fps.
        path: the camera path: ``kind`` (``"smooth"`` for :func:`~seetrek_torch.testing.smooth_path`,
            ``"orbit"`` for :func:`~seetrek_torch.testing.orbit_path`) and the function's keyword arguments.
        note: what the scene tests.
    """

    name: str
    objects: tuple[SceneObject, ...]
    decor: tuple[Poster, ...] = ()
    num_frames: int = 600
    path: dict[str, Any] = field(default_factory=dict)
    note: str = ""

    @property
    def posters(self) -> tuple[Poster, ...]:
        """Every poster: the decor and the objects hung on surfaces."""
        return self.decor + tuple(o.item for o in self.objects if isinstance(o.item, Poster))

    @property
    def boards(self) -> tuple[Board, ...]:
        """The free-standing boards."""
        return tuple(o.item for o in self.objects if isinstance(o.item, Board))

    def labels(self) -> list[str]:
        """The class of each object, in order."""
        return [o.label for o in self.objects]

    def centers(self) -> Tensor:
        """``(N, 3)`` float32 world centres of the objects, metres."""
        return torch.stack([o.center for o in self.objects])

    def counts(self) -> dict[str, int]:
        """Objects per class."""
        counts: dict[str, int] = {}
        for label in self.labels():
            counts[label] = counts.get(label, 0) + 1
        return dict(sorted(counts.items()))

    def camera_path(self, num_frames: Optional[int] = None) -> tuple[Tensor, Tensor]:
        """The first ``num_frames`` (all by default) camera-to-world rotations ``(T, 3, 3)`` and centres ``(T, 3)``."""
        params = {k: v for k, v in self.path.items() if k != "kind"}
        paths = {"smooth": smooth_path, "orbit": orbit_path}
        if self.path.get("kind") not in paths:
            raise InputError(f"scene {self.name!r}: path kind must be one of {sorted(paths)}, "
                             f"got {self.path.get('kind')!r}")
        rotations, centers = paths[self.path["kind"]](self.num_frames, **params)
        count = self.num_frames if num_frames is None else num_frames
        return rotations[:count], centers[:count]

    def render(self, rotations: Tensor, centers: Tensor, intrinsics: Tensor, size: tuple[int, int] = (480, 640),
               chunk_size: int = 2) -> Tensor:
        """:func:`~seetrek_torch.testing.render_room` with this scene's posters and boards."""
        return render_room(rotations, centers, intrinsics, size, chunk_size, posters=self.posters, boards=self.boards)

    def definition(self) -> dict[str, Any]:
        """Everything a render of the scene depends on besides the renderer, as JSON-able values."""
        def item(thing: Union[Poster, Board]) -> dict[str, Any]:
            kind = "poster" if isinstance(thing, Poster) else "board"
            return {"kind": kind, **{k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(thing).items()}}

        return {"name": self.name, "num_frames": self.num_frames, "path": self.path,
                "objects": [{"label": o.label, **item(o.item)} for o in self.objects],
                "decor": [item(p) for p in self.decor]}


def room_diagonal() -> float:
    """The room's diagonal in metres (localisation errors are given as a share of it)."""
    return math.dist(ROOM_MIN, ROOM_MAX)


def project_objects(scene: ObjectScene, rotations: Tensor, centers: Tensor, intrinsics: Tensor,
                    size: tuple[int, int], samples: int = 9) -> tuple[Tensor, Tensor, Tensor]:
    """Where each of a scene's photos appears in each view, and how much of it.

    Args:
        scene: the scene.
        rotations: ``(T, 3, 3)`` camera-to-world; centers: ``(T, 3)``.
        intrinsics: ``(3, 3)`` camera matrix; size: ``(H, W)`` of the views.
        samples: points per side of the grid over each photo (corners included) that are checked.

    Returns:
        boxes ``(T, N, 4)`` float32 xyxy pixels around the photo's visible grid points (zeros where none is),
        visible ``(T, N)`` float32: the share of its grid points in front of the camera, inside the image,
        on the side of the photo that faces the camera and hidden by no board (1: wholly in view), and
        obliquity ``(T, N)`` float32 degrees between the photo's normal and the ray from the camera to its
        centre (0: seen square on).
    """
    if not (isinstance(rotations, Tensor) and rotations.ndim == 3 and rotations.shape[1:] == (3, 3)):
        raise InputError(f"project_objects: rotations must be a (T, 3, 3) tensor, got {describe(rotations)}")
    if not (isinstance(centers, Tensor) and centers.shape == (rotations.shape[0], 3)):
        raise InputError(f"project_objects: centers must be (T, 3) matching rotations, got {describe(centers)}")
    height, width = size
    corners = torch.stack([o.item.corners() for o in scene.objects]).double()  # (N, 4, 3): TL, TR, BR, BL
    steps = torch.linspace(0, 1, samples, dtype=torch.float64)
    across, down = torch.meshgrid(steps, steps, indexing="xy")
    across, down = across.reshape(1, -1, 1), down.reshape(1, -1, 1)
    right, below = corners[:, 1:2] - corners[:, 0:1], corners[:, 3:4] - corners[:, 0:1]
    points = corners[:, 0:1] + across * right + down * below  # (N, S, 3)
    r, c, k = rotations.double(), centers.double(), intrinsics.double()
    in_camera = torch.einsum("tji,tnsj->tnsi", r, points[None] - c[:, None, None])  # R^T (X - c): (T, N, S, 3)
    pixels = (in_camera / in_camera[..., 2:].clamp(min=1e-9)) @ k.T
    seen = ((in_camera[..., 2] > 1e-3) & (pixels[..., 0] >= 0) & (pixels[..., 0] <= width - 1)
            & (pixels[..., 1] >= 0) & (pixels[..., 1] <= height - 1))
    # the front faces the camera when the camera lies on the side the photo's normal points away from
    normals = torch.linalg.cross(right[:, 0], below[:, 0])  # right x down: the viewing direction
    seen &= (torch.einsum("nj,tnj->tn", normals, corners.mean(1)[None] - c[:, None]) > 0)[..., None]
    count, per = points.shape[0], points.shape[1]
    owners = [o.item if isinstance(o.item, Board) else None for o in scene.objects]
    seen &= ~_hidden(scene, points.reshape(-1, 3), c, [owner for owner in owners for _ in range(per)]).view(
        -1, count, per)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    low = torch.where(seen[..., None], pixels[..., :2], inf).amin(2)
    high = torch.where(seen[..., None], pixels[..., :2], -inf).amax(2)
    boxes = torch.where(seen.any(2)[..., None], torch.cat([low, high], -1), torch.zeros(()).double())
    rays = corners.mean(1)[None] - c[:, None]  # (T, N, 3)
    cosine = torch.einsum("nj,tnj->tn", normals / normals.norm(dim=1, keepdim=True), rays) / rays.norm(dim=2)
    return boxes.float(), seen.double().mean(2).float(), torch.rad2deg(torch.acos(cosine.clamp(-1, 1))).float()


def _hidden(scene: ObjectScene, targets: Tensor, cameras: Tensor, owners: list) -> Tensor:
    """``(T, N)`` bool: a board other than ``owners[n]`` lies between camera ``t`` and point ``n``."""
    hidden = torch.zeros(cameras.shape[0], targets.shape[0], dtype=torch.bool)
    for board in scene.boards:
        axes = board.axes().double()
        half = torch.tensor([board.width / 2 + board.frame, board.height / 2 + board.frame], dtype=torch.float64)
        origin = (cameras - torch.tensor(board.center, dtype=torch.float64)) @ axes.T  # (T, 3)
        target = (targets - torch.tensor(board.center, dtype=torch.float64)) @ axes.T  # (N, 3)
        # the segment camera -> target crosses the board's plane at s in (0, 1) inside its rectangle
        denominator = target[None, :, 2] - origin[:, None, 2]
        s = -origin[:, None, 2] / torch.where(denominator.abs() < 1e-12, 1e-12, denominator)
        crossing = origin[:, None, :2] + s[..., None] * (target[None, :, :2] - origin[:, None, :2])
        blocks = (s > 1e-6) & (s < 1 - 1e-6) & (crossing.abs() <= half).all(-1)
        blocks &= torch.tensor([owner is not board for owner in owners])
        hidden |= blocks
    return hidden


# ---------------------------------------------------------------------------------------------------------------
# The scenes. Walls: front and back are 6 m wide (u 0..6), left and right 5 m (u 0..5), all 3 m high (v 0..3,
# eye level 1.5). Board yaw: 0 is seen by a camera looking at the front wall.

def _poster(image: str, face: str, u: float, v: float, width: float, **options: Any) -> Poster:
    """A poster without the dark frame: framed photos on a wall look like TVs to the detector (a TV was found
    on a third of the views of a framed photo of a man)."""
    return Poster(image, face, u, v, width, frame=0.0, **options)


def _board(image: str, center: tuple[float, float, float], yaw_degrees: float, width: float,
           **options: Any) -> Board:
    """A board without the dark frame (see :func:`_poster`)."""
    return Board(image, center, yaw_degrees, width, frame=0.0, **options)


_MOTORCYCLE_CROP = (0.1, 0.08, 0.95, 0.95)  # without the second motorcycle cut by the photo's left edge
_ZIDANE_RIGHT = (0.55, 0.0, 0.95, 1.0)  # the right-hand man alone, without the left one and his tie
_ZIDANE = ("tie",)  # the right-hand man's own
_COFFEE = ("dining table", "bowl", "spoon")  # the cup stands on a saucer (a bowl at times) with a spoon, on a table

_DECOR = (
    _poster("rocket", "right", 1.4, 1.4, 1.0),
    _poster("text", "left", 3.9, 1.5, 1.0),
    _poster("hubble_deep_field", "back", 5.0, 1.45, 0.9),
    _poster("coins", "ceiling", 2.0, 2.5, 1.2),
    _poster("page", "front", 5.2, 1.5, 0.9),
)

OBJECT_SCENES = {
    scene.name: scene
    for scene in (
        ObjectScene(
            "gallery",
            objects=(
                SceneObject("person", _poster("astronaut", "front", 3.4, 1.35, 1.1)),
                SceneObject("cat", _poster("chelsea", "front", 5.0, 1.4, 1.0)),
                SceneObject("cat", _poster("chelsea", "right", 1.5, 1.4, 0.9, crop=(0.1, 0.0, 0.9, 1.0))),
                SceneObject("cup", _poster("coffee", "right", 4.0, 1.45, 1.2), _COFFEE),
                SceneObject("motorcycle", _poster("stereo_motorcycle", "back", 2.2, 1.45, 1.2, crop=_MOTORCYCLE_CROP)),
                SceneObject("cat", _poster("chelsea", "back", 4.9, 1.4, 1.0, mirror=True)),
                SceneObject("person", _poster("zidane.jpg", "left", 1.7, 1.45, 0.75, crop=_ZIDANE_RIGHT), _ZIDANE),
                SceneObject("cup", _poster("coffee", "left", 3.6, 1.45, 1.2, mirror=True), _COFFEE),
            ),
            decor=(_DECOR[2], _DECOR[3]),
            path={"kind": "smooth", "laps": 1.0, "radii": (1.3, 1.0), "gaze_degrees": 25.0, "sway_degrees": 15.0},
            note="photos on the walls; the walk looks out at them",
        ),
        ObjectScene(
            "divider",
            objects=(
                # the row facing +z, seen from the front half of the walk
                SceneObject("cat", _board("chelsea", (-1.0, 0.05, 0.03), 180.0, 0.95)),
                SceneObject("person", _board("zidane.jpg", (0.0, -0.05, 0.03), 180.0, 0.7, crop=_ZIDANE_RIGHT),
                            _ZIDANE),
                SceneObject("motorcycle", _board("stereo_motorcycle_right", (1.0, 0.1, 0.03), 180.0, 1.0,
                                                 crop=_MOTORCYCLE_CROP)),
                # the row facing -z, back to back with the first
                SceneObject("person", _board("astronaut", (-1.0, 0.0, -0.03), 0.0, 0.9)),
                SceneObject("cup", _board("coffee", (0.0, 0.1, -0.03), 0.0, 1.0), _COFFEE),
                SceneObject("cat", _board("chelsea", (1.0, 0.0, -0.03), 0.0, 0.95, mirror=True)),
            ),
            decor=_DECOR,
            path={"kind": "orbit", "laps": 1.0, "radii": (2.2, 1.9), "focus": (0.6, 0.0)},
            note="boards back to back across the middle of the room, the walls behind them; the walk looks in",
        ),
        ObjectScene(
            "walk",
            objects=(
                SceneObject("cat", _board("chelsea", (-2.3, 0.05, -1.0), -113.0, 0.9)),
                SceneObject("cat", _board("chelsea", (2.3, 0.0, -1.0), 113.0, 0.9, mirror=True)),
                SceneObject("person", _board("zidane.jpg", (0.5, 0.0, 2.0), -16.0, 0.65, crop=_ZIDANE_RIGHT), _ZIDANE),
                SceneObject("person", _poster("astronaut", "right", 1.8, 1.4, 1.0)),
                SceneObject("motorcycle", _poster("stereo_motorcycle", "left", 2.3, 1.45, 1.2, crop=_MOTORCYCLE_CROP)),
                SceneObject("cup", _poster("coffee", "front", 4.6, 1.45, 1.1), _COFFEE),
            ),
            decor=(_DECOR[3], _poster("rocket", "front", 2.2, 1.4, 1.0), _poster("text", "back", 3.4, 1.5, 1.0)),
            path={"kind": "smooth", "laps": 1.0},
            note="the benchmarks' smooth walk (looking where it goes, a wide sway): boards where it looks, posters",
        ),
    )
}

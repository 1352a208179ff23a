"""Test and benchmark scaffolding, apart from the runtime: a rendered room, camera paths, video and pose files,
and scenes of objects with known classes and positions.

Every rendered frame comes with its exact camera pose, so tests and benchmarks score the pipeline against
the truth. Not needed to run See&Trek.
"""

from .camera_paths import look_at, orbit_path, pan_path, smooth_path, static_path
from .files import read_tum_trajectory, write_hdr_video, write_tum_trajectory, write_video
from .room import (FACES, FRAME_WIDTH, POSTERS, ROOM_MAX, ROOM_MIN, TEXELS_PER_METER, Board, Poster, photo, render_room,
                   surface_color)
from .scenes import OBJECT_SCENES, ObjectScene, SceneObject, project_objects, room_diagonal

__all__ = ["ROOM_MIN", "ROOM_MAX", "FACES", "TEXELS_PER_METER", "FRAME_WIDTH", "Poster", "POSTERS", "Board", "photo",
           "render_room", "surface_color", "look_at", "smooth_path", "orbit_path", "pan_path", "static_path",
           "write_video", "write_hdr_video", "write_tum_trajectory", "read_tum_trajectory", "SceneObject",
           "ObjectScene", "OBJECT_SCENES", "project_objects", "room_diagonal"]

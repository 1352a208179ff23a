"""Write the sample video ``examples/data/room.mp4`` with its exact trajectory and intrinsics.

Outputs, next to this script in ``data/``:

- ``room.mp4``: 640x480, 30 fps, 600 frames (20 s) of a hand-held walk around the synthetic room
  (:func:`seetrek_torch.testing.smooth_path`), H.264 at CRF 23 with a keyframe every 2 s.
- ``room_groundtruth.txt``: the camera-to-world poses in TUM format (``t tx ty tz qx qy qz qw``).
- ``room_intrinsics.json``: ``{"fx", "fy", "cx", "cy"}`` in pixels: a 60 degree horizontal field of
  view, ``fx = fy = 0.5 W / tan(30 deg)``, and the principal point at the image centre ``(W/2, H/2)``.

Run from the repository root: ``python examples/make_sample_video.py``.
"""

import json
import math
from pathlib import Path

import torch

from seetrek_torch.testing import render_room, smooth_path, write_tum_trajectory, write_video

HEIGHT, WIDTH = 480, 640
FPS = 30
NUM_FRAMES = 600
MAX_BYTES = 5 * 1024 * 1024
DATA = Path(__file__).resolve().parent / "data"


def main() -> None:
    focal = 0.5 * WIDTH / math.tan(math.radians(30.0))
    intrinsics = torch.tensor([[focal, 0.0, WIDTH / 2], [0.0, focal, HEIGHT / 2], [0.0, 0.0, 1.0]])
    rotations, centers = smooth_path(NUM_FRAMES)
    DATA.mkdir(parents=True, exist_ok=True)
    # Rendered a second at a time, so the 550 MB of raw frames never sit in memory together.
    chunks = (render_room(rotations[i:i + FPS], centers[i:i + FPS], intrinsics, (HEIGHT, WIDTH))
              for i in range(0, NUM_FRAMES, FPS))
    video = DATA / "room.mp4"
    write_video(chunks, video, fps=FPS, crf=23, options={"g": str(2 * FPS)})
    timestamps = torch.arange(NUM_FRAMES, dtype=torch.float64) / FPS
    write_tum_trajectory(DATA / "room_groundtruth.txt", timestamps, rotations, centers)
    fx, fy, cx, cy = focal, focal, WIDTH / 2, HEIGHT / 2
    (DATA / "room_intrinsics.json").write_text(json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy}, indent=2) + "\n")
    total = sum(path.stat().st_size for path in DATA.glob("room*"))
    print(f"wrote {video} ({video.stat().st_size / 1e6:.2f} MB) and its ground truth; room* total {total / 1e6:.2f} MB")
    if total > MAX_BYTES:
        raise SystemExit(f"the sample files exceed {MAX_BYTES / 1e6:.1f} MB; raise the CRF")


if __name__ == "__main__":
    main()

"""Objects met again: the odometry's keypoints in two boxes tell one object seen twice from two of a class."""

import skimage.data
import torch
import torch.nn.functional as F

from seetrek_torch.geometry.features import BinaryFeatures
from seetrek_torch.objects.appearance import MATCHES, BoxViews, FrameFeatures
from seetrek_torch.objects.instances import merge_detections
from seetrek_torch.semantics.boxes import Boxes

HEIGHT, WIDTH = 360, 480


def _grey(image) -> torch.Tensor:
    return torch.from_numpy(image).float().mean(dim=2)[None, None] / 255


def _framed(photo: torch.Tensor, x: int, y: int, scale: float) -> tuple[torch.Tensor, list[float]]:
    """(1, 1, H, W) grey frame: a flat grey wall with ``photo`` resized by ``scale`` at x, y; and its box."""
    size = (round(photo.shape[2] * scale), round(photo.shape[3] * scale))
    frame = torch.full((1, 1, HEIGHT, WIDTH), 0.5)
    frame[..., y:y + size[0], x:x + size[1]] = F.interpolate(photo, size=size, mode="bilinear", antialias=True)
    return frame, [float(x), float(y), float(x + size[1]), float(y + size[0])]


def _views_of(frames: list[tuple[torch.Tensor, list[float]]]) -> BoxViews:
    """The box of each frame, with the real feature extractor's keypoints stored at half resolution."""
    features = FrameFeatures((2.0, 2.0))
    extract = BinaryFeatures(max_keypoints=1000)
    for frame, _ in frames:
        found = extract(F.interpolate(frame, scale_factor=0.5, mode="bilinear", antialias=True))
        keep = found["mask"][0]
        features.add(found["keypoints"][0][keep], found["descriptors"][0][keep])
    boxes = Boxes(torch.arange(len(frames)), torch.tensor([box for _, box in frames]), torch.full((len(frames),), 0.9),
                  ["cat"] * len(frames))
    return BoxViews(features, boxes)


def test_packed_descriptors_come_back_as_stored():
    descriptors = torch.randint(0, 2, (40, 256)).float() * 2 - 1
    keypoints = torch.rand(40, 2) * torch.tensor([100.0, 50.0])
    features = FrameFeatures((2.0, 4.0))
    features.add(keypoints, descriptors)
    places, back = features.in_box(0, torch.tensor([0.0, 0.0, 200.0, 200.0]))
    assert torch.equal(back, descriptors) and torch.allclose(places * 200, keypoints * torch.tensor([2.0, 4.0]))
    places, back = features.in_box(0, torch.tensor([0.0, 0.0, 100.0, 100.0]))  # stored x <= 50 and y <= 25
    inside = (keypoints[:, 0] <= 50) & (keypoints[:, 1] <= 25)
    assert 0 < len(places) < 40 and torch.equal(back, descriptors[inside])


def test_one_photo_seen_again_elsewhere_and_smaller_is_one_object_its_mirror_image_another():
    cat = F.interpolate(_grey(skimage.data.chelsea()), size=(150, 225), mode="bilinear", antialias=True)
    views = _views_of([_framed(cat, 40, 60, 1.0), _framed(cat, 200, 150, 0.9), _framed(cat.flip(3), 40, 60, 1.0),
                       _framed(_grey(skimage.data.astronaut())[..., 100:250, 150:375], 40, 60, 1.0)])
    assert min(len(views.view(box)[0]) for box in range(4)) >= 4 * MATCHES
    assert views.alike([0], [1])
    assert not views.alike([0], [2]) and not views.alike([1], [2]) and not views.alike([0], [3])


def test_groups_that_look_alike_join_wherever_they_are_placed_first_seen():
    # one cat seen in frames 0-2, then, after a drifted return, 5 m off in frames 3-5; a second cat beside it
    labels = ["cat"] * 6 + ["cat"] * 3
    places = torch.tensor([[0.0, 0.0, 2.0]] * 3 + [[5.0, 0.0, 2.0]] * 3 + [[1.5, 0.0, 2.0]] * 3)
    frames = torch.tensor([0, 1, 2, 3, 4, 5, 0, 1, 2])
    first_cat = {0, 1, 2, 3, 4, 5}

    def alike(group_a: list[int], group_b: list[int]) -> bool:
        return set(group_a) <= first_cat and set(group_b) <= first_cat

    found = merge_detections(labels, places, frames, torch.full((9,), 0.8), torch.full((9,), 2.0),
                             torch.arange(6) * 4, alike)
    assert sorted((o.frames.tolist(), o.position.tolist()) for o in found) == [
        ([0, 4, 8], [1.5, 0.0, 2.0]), ([0, 4, 8, 12, 16, 20], [0.0, 0.0, 2.0])]
    apart = merge_detections(labels, places, frames, torch.full((9,), 0.8), torch.full((9,), 2.0), torch.arange(6) * 4)
    assert len(apart) == 3

"""Tests of the detector build and of ONNX detection, on the real YOLO26n model."""

import importlib.util
import os
import pickle
import threading
from pathlib import Path

import numpy as np
import onnx
import pytest
import skimage.data
import skimage.io
import torch
import torch.nn.functional as F

from seetrek_torch.semantics import detector_build
from seetrek_torch.semantics.detector import Detector, class_names_from_metadata
from seetrek_torch.semantics.letterbox import letterbox, unletterbox_boxes
from seetrek_torch.semantics.yolo_outputs import decode_predictions
from seetrek_torch.semantics.detector_build import build_detector, resolve_detector
from seetrek_torch.errors import DetectorError, DetectorMissingError, InputError

ASSETS = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets"


def _chw(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous()


def _resize(frame: torch.Tensor, width: int, height: int) -> torch.Tensor:
    resized = F.interpolate(frame[None].float(), size=(height, width), mode="bilinear", antialias=True)
    return resized.round().clamp(0, 255).to(torch.uint8)[0]


@pytest.fixture(scope="session")
def images() -> dict[str, torch.Tensor]:
    """``(3, H, W)`` uint8 RGB test images."""
    found = {name: _chw(getattr(skimage.data, name)()) for name in ("astronaut", "chelsea", "coffee")}
    for name in ("bus", "zidane"):
        found[name] = _chw(skimage.io.imread(ASSETS / f"{name}.jpg"))
    return found


@pytest.fixture(scope="session")
def detector() -> Detector:
    build_detector()
    return Detector()


@pytest.fixture(scope="session")
def ultralytics_yolo(tmp_path_factory):
    """Ultralytics' own predictor on the same checkpoint, set up to stay offline."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("YOLO_OFFLINE", "True")
        patch.setenv("YOLO_AUTOINSTALL", "False")
        patch.setenv("YOLO_CONFIG_DIR", str(tmp_path_factory.mktemp("ultralytics")))
        from ultralytics import YOLO

        yield YOLO(str(detector_build._source_weights()))


@pytest.mark.parametrize(
    "image, expected",
    [("astronaut", "person"), ("chelsea", "cat"), ("coffee", "cup"), ("bus", "bus"), ("bus", "person"),
     ("zidane", "person")],
)
def test_detects_known_objects(detector, images, image, expected):
    assert expected in detector.class_sets(images[image][None])[0]


def test_boxes_are_in_source_pixels(detector, images):
    frame = images["zidane"]
    found = detector.detect(frame[None])[0]
    assert found.boxes.dtype == torch.float32 and found.classes.dtype == torch.int64
    assert found.boxes.shape == (len(found.scores), 4) and len(found.scores) >= 2
    assert (found.boxes[:, 2] <= frame.shape[2]).all() and (found.boxes[:, 3] <= frame.shape[1]).all()
    assert (found.scores > 0.25).all() and (found.scores[:-1] >= found.scores[1:]).all()


def _fidelity_frames(images) -> list[torch.Tensor]:
    frames = []
    for frame in images.values():
        height, width = frame.shape[1:]
        crop_h, crop_w = (height * 3 // 4) | 1, (width * 3 // 4) | 1  # odd sizes
        frames += [
            frame,
            _resize(frame, 640, 480),
            _resize(frame, 641, 479),
            _resize(frame, 1920, 1440),
            frame[:, (height - crop_h) // 2:][:, :crop_h, (width - crop_w) // 2:][:, :, :crop_w],
        ]
    return frames


def test_class_sets_match_ultralytics(detector, images, ultralytics_yolo):
    frames = _fidelity_frames(images)
    equal = 0
    for frame in frames:
        bgr = np.ascontiguousarray(frame.permute(1, 2, 0).numpy()[..., ::-1])
        result = ultralytics_yolo(bgr, device="cpu", verbose=False)[0]
        theirs = frozenset(result.names[int(c)] for c in result.boxes.cls.tolist())
        equal += detector.class_sets(frame[None])[0] == theirs
    assert len(frames) >= 20
    assert equal >= 0.95 * len(frames), f"class sets equal on {equal}/{len(frames)} frames"


def test_batch_equals_single_frames(detector, images):
    frames = torch.stack([_resize(images[name], 640, 480) for name in ("astronaut", "bus", "coffee")])
    batched = detector.detect(frames)
    for frame, together in zip(frames, batched, strict=True):
        alone = detector.detect(frame[None])[0]
        torch.testing.assert_close(together.boxes, alone.boxes, atol=1e-2, rtol=0)
        assert together.classes.tolist() == alone.classes.tolist()


def test_letterbox_matches_ultralytics(images, ultralytics_yolo):  # the fixture imports it offline
    from ultralytics.data.augment import LetterBox

    frame = _resize(images["bus"], 641, 479)
    theirs = LetterBox(640, auto=True, stride=32)(image=frame.permute(1, 2, 0).numpy().copy())
    ours, _, _ = letterbox(frame[None])
    assert ours.shape[2:] == theirs.shape[:2]
    difference = (ours[0].permute(1, 2, 0) * 255 - torch.from_numpy(theirs).float()).abs()
    assert difference.max() <= 1.0 + 1e-3


@pytest.mark.parametrize("height, width, size", [(1440, 1920, 640), (480, 640, 320), (960, 1280, 320)])
def test_letterbox_by_whole_factors_equals_bilinear_interpolation(images, height, width, size):
    # whole factors (3, 2, 4 here) take a strided pick instead of interpolating the frame in float
    frame = _resize(images["bus"], width, height)[None]
    ours, _, (left, top) = letterbox(frame, size)
    new_h, new_w = height * size // width, size
    expected = F.interpolate(frame.float(), size=(new_h, new_w), mode="bilinear", align_corners=False).round() / 255
    torch.testing.assert_close(ours[..., top : top + new_h, left : left + new_w], expected, rtol=0, atol=0)


def test_letterbox_shapes():
    frames = torch.randint(0, 256, (2, 3, 480, 640), dtype=torch.uint8)
    batch, scale, pad = letterbox(frames)
    assert batch.shape == (2, 3, 480, 640) and scale == (1.0, 1.0) and pad == (0, 0)
    torch.testing.assert_close(batch, frames.float() / 255)

    batch, scale, pad = letterbox(torch.zeros(1, 3, 1440, 1920, dtype=torch.uint8))
    assert batch.shape == (1, 3, 480, 640) and scale == (1 / 3, 1 / 3) and pad == (0, 0)

    batch, _, pad = letterbox(torch.zeros(1, 3, 479, 641, dtype=torch.uint8))
    assert batch.shape == (1, 3, 480, 640) and pad == (0, 1)
    assert torch.allclose(batch[0, :, 0], torch.tensor(114 / 255)) and batch[0, :, 1].max() == 0

    batch, _, pad = letterbox(torch.zeros(1, 3, 479, 641, dtype=torch.uint8), square=True)
    assert batch.shape == (1, 3, 640, 640) and pad == (0, 81)


def test_unletterbox_inverts_letterbox():
    scale, pad = (640 / 1920, 480 / 1440), (0, 80)
    boxes = torch.tensor([[0.0, 80.0, 320.0, 320.0], [-5.0, 0.0, 700.0, 600.0]])
    mapped = unletterbox_boxes(boxes, scale, pad, (1440, 1920))
    torch.testing.assert_close(mapped, torch.tensor([[0.0, 0.0, 960.0, 720.0], [0.0, 0.0, 1920.0, 1440.0]]))


def _raw_head(rows: list[tuple[float, float, float, float, int, float]], classes: int = 3) -> torch.Tensor:
    """A ``(1, 4 + C, N)`` one-to-many output from ``(cx, cy, w, h, class, score)`` rows."""
    pred = torch.zeros(1, 4 + classes, len(rows))
    for n, (cx, cy, w, h, c, score) in enumerate(rows):
        pred[0, :4, n] = torch.tensor([cx, cy, w, h])
        pred[0, 4 + c, n] = score
    return pred


def test_decode_raw_head_runs_classwise_nms():
    pred = _raw_head([
        (100, 100, 50, 50, 1, 0.8),
        (102, 101, 50, 50, 1, 0.9),  # same object and class: suppressed into one
        (101, 100, 50, 50, 2, 0.7),  # same place, another class: kept
        (300, 300, 20, 20, 1, 0.2),  # below the confidence
    ])
    found = decode_predictions(pred, confidence=0.25, iou=0.7)[0]
    assert found.classes.tolist() == [1, 2]
    torch.testing.assert_close(found.scores, torch.tensor([0.9, 0.7]))
    torch.testing.assert_close(found.boxes[0], torch.tensor([77.0, 76.0, 127.0, 126.0]))


def test_decode_raw_head_keeps_images_apart():
    pred = _raw_head([(100, 100, 50, 50, 0, 0.9)]).repeat(2, 1, 1)
    found = decode_predictions(pred)
    assert [len(one.scores) for one in found] == [1, 1]
    apart = _raw_head([(100 * n, 100, 50, 50, 0, 0.9) for n in range(1, 6)])
    assert len(decode_predictions(apart, max_det=3)[0].scores) == 3


def test_decode_end2end_head_filters_confidence():
    pred = torch.tensor([[[10, 10, 50, 60, 0.9, 3], [0, 0, 5, 5, 0.3, 0], [1, 1, 9, 9, 0.2, 7],
                          [2, 2, 8, 8, 0.1, 1]]], dtype=torch.float32)
    found = decode_predictions(pred, confidence=0.25)[0]
    assert found.classes.tolist() == [3, 0]
    torch.testing.assert_close(found.boxes, pred[0, :2, :4])
    assert len(decode_predictions(pred, confidence=0.25, max_det=1)[0].scores) == 1


def test_decode_rejects_bad_layouts():
    with pytest.raises(InputError):
        decode_predictions(torch.zeros(1, 84))
    with pytest.raises(InputError):
        decode_predictions(torch.zeros(1, 4, 100))
    with pytest.raises(InputError):
        decode_predictions(torch.zeros(1, 84, 100), end2end=True)
    with pytest.raises(InputError):
        decode_predictions(torch.zeros(1, 84, 100, dtype=torch.long))


@pytest.mark.parametrize(
    "frames, problem",
    [
        (torch.zeros(1, 3, 32, 32), "uint8"),
        (torch.zeros(3, 32, 32, dtype=torch.uint8), "(B, 3, H, W)"),
        (torch.zeros(1, 4, 32, 32, dtype=torch.uint8), "3 RGB channels"),
        (np.zeros((1, 3, 32, 32), dtype=np.uint8), "torch.Tensor"),
        (torch.zeros(0, 3, 32, 32, dtype=torch.uint8), "non-empty"),
    ],
)
def test_bad_frames(detector, frames, problem):
    with pytest.raises(InputError, match=problem.replace("(", r"\(").replace(")", r"\)")):
        detector.detect(frames)


@pytest.mark.parametrize(
    "options", [{"size": 600}, {"size": 16}, {"confidence": 1.5}, {"iou": 0.0}, {"threads": 0}]
)
def test_bad_detector_options(options):
    with pytest.raises(InputError):
        Detector(**options)


def test_missing_user_onnx(tmp_path):
    missing = tmp_path / "nowhere.onnx"
    with pytest.raises(DetectorError, match="nowhere.onnx"):
        resolve_detector(str(missing))
    with pytest.raises(DetectorError, match="nowhere.onnx"):
        Detector(missing)


def test_missing_default_detector(tmp_path, monkeypatch):
    monkeypatch.setenv("SEETREK_CACHE_DIR", str(tmp_path))
    assert detector_build.default_detector_path().is_relative_to(tmp_path)
    with pytest.raises(DetectorMissingError, match="seetrek build-detector"):
        resolve_detector("yolo26n")


def test_build_is_idempotent(detector):
    path = build_detector()
    assert path == detector.path == detector_build.default_detector_path()
    assert os.path.getmtime(build_detector()) == os.path.getmtime(path)


def test_weights_are_verified(monkeypatch):
    assert detector_build._source_weights().stat().st_size == 5_544_453
    monkeypatch.setattr(detector_build, "_WEIGHTS_SHA256", "0" * 64)
    with pytest.raises(DetectorError, match="sha256"):
        detector_build._source_weights()


def test_pickling_before_and_after_use(images):
    frame = images["astronaut"][None]
    fresh = Detector(threads=1)
    before = pickle.loads(pickle.dumps(fresh))
    expected = fresh.class_sets(frame)
    after = pickle.loads(pickle.dumps(fresh))
    assert after._idle.empty() and not fresh._idle.empty()
    assert before.class_sets(frame) == after.class_sets(frame) == expected == [frozenset({"person"})]
    assert fresh.session.get_session_options().intra_op_num_threads == 1


def test_concurrent_calls_get_their_own_session_and_sessions_are_reused(detector, images):
    """Concurrent calls never share a session (and its memory arena); sequential calls reuse one."""
    frame = images["astronaut"][None]
    expected = detector.class_sets(frame)
    found = {}

    def call() -> None:
        found["result"], found["session"] = detector.class_sets(frame), detector.session

    with detector._runtime() as busy:  # another call holds this session meanwhile
        thread = threading.Thread(target=call)
        thread.start()
        thread.join()
    assert found["session"] is not busy.session
    assert found["result"] == expected == [frozenset({"person"})]
    sessions = {id(detector.session) for _ in range(3)}
    assert len(sessions) == 1 and sessions <= {id(busy.session), id(found["session"])}


def test_static_input_model(detector, images, tmp_path):
    model = onnx.load(str(detector.path))
    for dim, value in zip(model.graph.input[0].type.tensor_type.shape.dim, (1, 3, 640, 640), strict=True):
        dim.dim_value = value
    static = tmp_path / "static.onnx"
    onnx.save(model, str(static))
    frames = torch.stack([_resize(images["astronaut"], 640, 480), _resize(images["coffee"], 640, 480)])
    sets = Detector(static).class_sets(frames)  # static batch 1: run frame by frame
    assert "person" in sets[0] and "cup" in sets[1]
    with pytest.raises(DetectorError, match="static"):
        Detector(static, size=320).detect(frames)


def test_class_names():
    assert class_names_from_metadata({"names": "{0: 'person', 1: 'bicycle'}"}) == {0: "person", 1: "bicycle"}
    with pytest.warns(UserWarning, match="class_<id>"):
        assert class_names_from_metadata({}) == {}


def test_batched_nms_equals_torchvision_and_the_detector_needs_no_torchvision():
    import subprocess
    import sys

    import torchvision

    from seetrek_torch.semantics.yolo_outputs import batched_nms

    g = torch.Generator().manual_seed(0)
    for _ in range(100):
        n = int(torch.randint(0, 300, (1,), generator=g))
        corner = torch.rand(n, 2, generator=g) * 600
        boxes = torch.cat([corner, corner + torch.rand(n, 2, generator=g) * 150 + 1], 1)
        scores, groups = torch.rand(n, generator=g), torch.randint(0, 5, (n,), generator=g)
        iou = float(torch.rand(1, generator=g)) * 0.8 + 0.1
        assert torch.equal(batched_nms(boxes, scores, groups, iou), torchvision.ops.batched_nms(boxes, scores, groups, iou))
    # importing the library must not import torchvision (~190 MB resident)
    code = "import sys, seetrek_torch, seetrek_torch.cli; print('torchvision' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"

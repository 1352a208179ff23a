"""COCO object detection on frame batches: letterbox, a YOLO ONNX model in onnxruntime, box decoding."""

from __future__ import annotations

import ast
import os
import queue
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from .detector_build import resolve_detector
from .errors import DetectorError, InputError

__all__ = [
    "Detections",
    "Detector",
    "letterbox",
    "decode_predictions",
    "unletterbox_boxes",
    "class_names_from_metadata",
]

_PAD_VALUE = 114.0  # Ultralytics' letterbox grey
_MAX_NMS = 30000  # candidates kept before NMS, as in Ultralytics


@dataclass
class Detections:
    """Detections of one frame.

    Attributes:
        boxes: ``(n, 4)`` float32, ``x1, y1, x2, y2``.
        scores: ``(n,)`` float32 class confidences.
        classes: ``(n,)`` int64 class ids.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    classes: torch.Tensor


def _check_frames(frames: torch.Tensor) -> None:
    if not isinstance(frames, torch.Tensor):
        raise InputError(f"frames must be a torch.Tensor (B, 3, H, W) uint8, got {type(frames).__name__}")
    if frames.dim() != 4 or frames.shape[1] != 3:
        raise InputError(f"frames must have shape (B, 3, H, W) with 3 RGB channels, got {tuple(frames.shape)}")
    if frames.dtype != torch.uint8:
        raise InputError(f"frames must be uint8 RGB in [0, 255], got dtype {frames.dtype}")
    if frames.shape[0] == 0 or frames.shape[2] == 0 or frames.shape[3] == 0:
        raise InputError(f"frames must be non-empty, got shape {tuple(frames.shape)}")


def _downscale_by_integers(frames: torch.Tensor, step_y: int, step_x: int) -> torch.Tensor:
    """Bilinear downscaling (half-pixel centres, no antialiasing) by whole factors: uint8 (B, 3, H, W)
    -> float (B, 3, H / step_y, W / step_x), the same values as ``F.interpolate(frames.float(), ...)``.

    Each output pixel's source position is then the centre of a ``step`` block: one pixel for an odd
    step, the mean of the middle two for an even one (the sums of whole grey levels are exact in float).
    Only the pixels read are converted to float: 1920x1440 to 640x480 (ARKitScenes) becomes a strided
    pick instead of a 33 MB float image interpolated.
    """

    def offsets(step: int) -> list[int]:
        middle = (step - 1) // 2
        return [middle] if step % 2 else [middle, middle + 1]

    picks = [frames[..., y::step_y, x::step_x].float() for y in offsets(step_y) for x in offsets(step_x)]
    total = picks[0]
    for pick in picks[1:]:
        total.add_(pick)
    return total.mul_(1.0 / len(picks)) if len(picks) > 1 else total


def letterbox(
    frames: torch.Tensor, size: int = 640, stride: int = 32, square: bool = False
) -> tuple[torch.Tensor, tuple[float, float], tuple[int, int]]:
    """Resize and pad frames for a YOLO detector, exactly as Ultralytics' ``LetterBox`` does.

    The long side is scaled to ``size`` (upscaling too), each side rounded half-to-even like Python's
    ``round``; the image is centred and padded with grey 114 up to the next multiple of ``stride``
    (``square=False``, Ultralytics' ``auto=True``) or up to ``size x size`` (``square=True``, for
    models with a static input). Bilinear resizing rounded to uint8 matches ``cv2.INTER_LINEAR`` up to
    one grey level.

    Args:
        frames: ``(B, 3, H, W)`` uint8 RGB.
        size: target long side in pixels.
        stride: padded sides are multiples of it.
        square: pad to ``(size, size)`` instead of the minimal rectangle.

    Returns:
        batch: ``(B, 3, h, w)`` float32 in ``[0, 1]``.
        scale: ``(scale_x, scale_y)``, resized over source size per axis; both ``~ size / max(H, W)``
            (Ultralytics maps boxes back with these per-axis gains).
        pad: ``(left, top)`` padding in pixels.
    """
    _check_frames(frames)
    height, width = frames.shape[-2:]
    ratio = size / max(height, width)
    new_h, new_w = max(round(height * ratio), 1), max(round(width * ratio), 1)
    if (new_h, new_w) == (height, width):
        image = frames.float()
    else:
        if height % new_h == 0 and width % new_w == 0:
            image = _downscale_by_integers(frames, height // new_h, width // new_w)
        else:
            image = F.interpolate(frames.float(), size=(new_h, new_w), mode="bilinear", align_corners=False)
        # Rounding to integers reproduces the uint8 image that Ultralytics resizes with OpenCV (bilinear
        # weights are convex: no clamping needed).
        image = image.round_()
    pad_w, pad_h = size - new_w, size - new_h
    if not square:
        pad_w, pad_h = pad_w % stride, pad_h % stride
    # Ultralytics' split of an odd padding: the extra pixel goes right/bottom.
    left, right = round(pad_w / 2 - 0.1), round(pad_w / 2 + 0.1)
    top, bottom = round(pad_h / 2 - 0.1), round(pad_h / 2 + 0.1)
    if left or right or top or bottom:
        image = F.pad(image, (left, right, top, bottom), value=_PAD_VALUE)
    return image.div_(255.0), (new_w / width, new_h / height), (left, top)


def _is_end2end(pred: torch.Tensor, end2end: Optional[bool]) -> bool:
    """Which layout ``pred`` has; without a hint, a last dimension of 6 means ``(B, N, 6)``.

    That rule cannot misread a ``(B, 4 + C, N)`` head: even a 32 x 32 input has 21 anchors.
    """
    if pred.dim() != 3:
        raise InputError(f"predictions must be (B, 4 + C, N) or (B, N, 6), got shape {tuple(pred.shape)}")
    if end2end is None:
        end2end = pred.shape[2] == 6
    if end2end and pred.shape[2] != 6:
        raise InputError(f"end-to-end predictions must be (B, N, 6), got shape {tuple(pred.shape)}")
    if not end2end and pred.shape[1] <= 4:
        raise InputError(f"predictions must be (B, 4 + C, N) with C >= 1, got shape {tuple(pred.shape)}")
    return end2end


def _decode_end2end(pred: torch.Tensor, confidence: float, max_det: int) -> list[Detections]:
    keep = pred[..., 4] > confidence
    return [
        Detections(rows[:, :4].float(), rows[:, 4].float(), rows[:, 5].long())
        for rows in (p[k][:max_det] for p, k in zip(pred, keep, strict=True))
    ]


def batched_nms(boxes: torch.Tensor, scores: torch.Tensor, groups: torch.Tensor, iou: float) -> torch.Tensor:
    """Greedy non-maximum suppression within each group, as ``torchvision.ops.batched_nms`` (tested equal).

    Here so that the detector does not need torchvision, whose import alone is ~190 MB of resident memory.
    In score order, a box is kept unless a kept box of its group overlaps it by IoU > ``iou``. Each kept
    box is compared with the boxes after it only, so memory stays linear in the number of boxes (up to
    ``_MAX_NMS`` at a low confidence threshold).

    Args:
        boxes: (n, 4) float x1, y1, x2, y2; scores: (n,); groups: (n,) int.

    Returns:
        (k,) long indices of the kept boxes, by decreasing score.
    """
    order = scores.argsort(descending=True)
    b = boxes[order].double().numpy()
    group = groups[order].numpy()
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    alive = np.ones(len(b), dtype=bool)
    keep = []
    for i in range(len(b)):
        if not alive[i]:
            continue
        keep.append(i)
        rest = b[i + 1 :]
        width = np.clip(np.minimum(b[i, 2], rest[:, 2]) - np.maximum(b[i, 0], rest[:, 0]), 0, None)
        height = np.clip(np.minimum(b[i, 3], rest[:, 3]) - np.maximum(b[i, 1], rest[:, 1]), 0, None)
        inter = width * height
        union = np.maximum(area[i] + area[i + 1 :] - inter, np.finfo(np.float64).tiny)
        alive[i + 1 :] &= ~((inter / union > iou) & (group[i + 1 :] == group[i]))
    return order[torch.as_tensor(keep, dtype=torch.long)]


def _decode_raw(pred: torch.Tensor, confidence: float, iou: float, max_det: int) -> list[Detections]:
    batch = pred.shape[0]
    pred = pred.float()
    # the best class of the anchors above the threshold only: amax over all anchors is a quarter of the
    # time of max with indices, and argmax, like max, picks the first class of ties
    image, anchor = torch.nonzero(pred[:, 4:].amax(dim=1) > confidence, as_tuple=True)
    rows = pred[image, :, anchor]  # (n, 4 + C)
    scores, classes = rows[:, 4:].max(dim=1)
    centre, extent = rows[:, :2], rows[:, 2:4]
    boxes = torch.cat([centre - extent / 2, centre + extent / 2], dim=1)
    # Bounds the NMS cost when a low confidence lets most anchors through.
    if scores.numel() > _MAX_NMS * batch:
        top = scores.topk(_MAX_NMS * batch).indices
        image, scores, classes, boxes = image[top], scores[top], classes[top], boxes[top]
    # One NMS call for the whole batch: the group id separates images as well as classes.
    groups = image * (pred.shape[1] - 4) + classes
    kept = batched_nms(boxes, scores, groups, iou)
    per_image = [kept[image[kept] == b][:max_det] for b in range(batch)]
    return [Detections(boxes[k], scores[k], classes[k]) for k in per_image]


def decode_predictions(
    pred: torch.Tensor,
    confidence: float = 0.25,
    iou: float = 0.7,
    max_det: int = 300,
    end2end: Optional[bool] = None,
) -> list[Detections]:
    """Detections from the raw output of a YOLO detector, in network-input pixels.

    Two layouts are understood:

    - ``(B, 4 + C, N)`` (YOLOv8/11/26 one-to-many heads): ``cx, cy, w, h`` then ``C`` class scores;
      the best class of each anchor is kept above ``confidence``, then class-wise NMS at ``iou``.
    - ``(B, N, 6)`` (end-to-end heads): ``x1, y1, x2, y2, score, class``; confidence filter only.

    Args:
        pred: ``(B, 4 + C, N)`` or ``(B, N, 6)`` float.
        confidence: scores must exceed it.
        iou: NMS IoU threshold (first layout only).
        max_det: most detections kept per frame, best first.
        end2end: the layout if known (e.g. from the model metadata); ``None`` infers it from the shape.

    Returns:
        ``B`` Detections with boxes in the coordinates of the network input.
    """
    if not isinstance(pred, torch.Tensor) or not pred.is_floating_point():
        raise InputError("predictions must be a floating-point torch.Tensor")
    if _is_end2end(pred, end2end):
        return _decode_end2end(pred, confidence, max_det)
    return _decode_raw(pred, confidence, iou, max_det)


def unletterbox_boxes(
    boxes: torch.Tensor, scale: tuple[float, float], pad: tuple[int, int], shape: tuple[int, int]
) -> torch.Tensor:
    """Map ``(n, 4)`` xyxy boxes from letterboxed pixels back to a ``shape = (H, W)`` source, clipped."""
    offset = boxes.new_tensor([pad[0], pad[1], pad[0], pad[1]])
    gain = boxes.new_tensor([scale[0], scale[1], scale[0], scale[1]])
    limit = boxes.new_tensor([shape[1], shape[0], shape[1], shape[0]])
    return ((boxes - offset) / gain).clamp_(min=torch.zeros_like(limit), max=limit)


def class_names_from_metadata(metadata: dict[str, str]) -> dict[int, str]:
    """Class names from an Ultralytics ONNX ``custom_metadata_map`` (``names`` is a dict literal).

    Returns an empty dict, with a warning, when the names are missing or unreadable; callers then
    name classes ``class_<id>``.
    """
    try:
        names = ast.literal_eval(metadata["names"])
        return {int(k): str(v) for k, v in names.items()}
    except (KeyError, ValueError, SyntaxError, AttributeError, TypeError):
        warnings.warn("detector has no readable 'names' metadata; classes are named class_<id>", stacklevel=3)
        return {}


@dataclass(frozen=True)
class _Runtime:
    """What a loaded model needs at run time."""

    session: object
    input_name: str
    names: dict
    end2end: Optional[bool]
    square: bool


class Detector:
    """A YOLO ONNX detector run by onnxruntime on batches of RGB frames.

    Concurrent calls each run on their own onnxruntime session, taken from a pool of idle ones (a new
    session opens when all are busy); sessions are dropped when pickled, so a Detector can be shared by
    detector threads and sent to DataLoader workers. A model with a dynamic input keeps the frames'
    aspect ratio; one with a static square input gets square letterboxes.

    Args:
        model: ``"yolo26n"`` (built by ``seetrek build-detector``) or a path to a YOLO ONNX file.
        size: long side of the detector input in pixels, a multiple of 32.
        confidence: detection score threshold.
        iou: NMS IoU threshold (for heads that need NMS).
        threads: onnxruntime intra-op threads; ``None`` lets onnxruntime choose.
    """

    def __init__(
        self,
        model: Union[str, os.PathLike] = "yolo26n",
        size: int = 640,
        confidence: float = 0.25,
        iou: float = 0.7,
        threads: Optional[int] = None,
    ) -> None:
        if not isinstance(size, int) or size < 32 or size % 32:
            raise InputError(f"size must be a multiple of 32, >= 32, got {size!r}")
        if not 0.0 <= confidence <= 1.0:
            raise InputError(f"confidence must lie in [0, 1], got {confidence!r}")
        if not 0.0 < iou <= 1.0:
            raise InputError(f"iou must lie in (0, 1], got {iou!r}")
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise InputError(f"threads must be None or an int >= 1, got {threads!r}")
        self.path = resolve_detector(model)
        self.size, self.confidence, self.iou, self.threads = size, confidence, iou, threads
        self._idle: queue.LifoQueue = queue.LifoQueue()  # the most recently used session first
        self._names: Optional[dict[int, str]] = None  # read once: class_name must not wait for a session

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_idle"]  # onnxruntime sessions cannot be pickled; each process opens its own
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._idle = queue.LifoQueue()

    @contextmanager
    def _runtime(self) -> Iterator[_Runtime]:
        """An idle session for the duration of one call. Concurrent calls never share one: they would
        share its memory arena, which grows by hundreds of MB whenever their peaks coincide."""
        try:
            runtime = self._idle.get_nowait()
        except queue.Empty:
            runtime = self._load()
        try:
            yield runtime
        finally:
            self._idle.put(runtime)

    def _load(self) -> _Runtime:
        import onnxruntime as ort

        options = ort.SessionOptions()
        # idle intra-op threads sleep instead of spinning: the detector shares the cores with decoding
        # and odometry, which the spinning would slow down
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if self.threads is not None:
            options.intra_op_num_threads = self.threads
        try:
            session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises several unrelated types for unreadable models
            raise DetectorError(f"cannot load detector {self.path}: {error}") from error
        inputs = session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise DetectorError(f"detector {self.path} must take one (B, 3, H, W) input")
        _, _, height, width = inputs[0].shape
        square = isinstance(height, int) or isinstance(width, int)
        if square and (height, width) != (self.size, self.size):
            raise DetectorError(f"detector {self.path} has a static {height}x{width} input; use size={height}")
        metadata = session.get_modelmeta().custom_metadata_map
        return _Runtime(
            session=session,
            input_name=inputs[0].name,
            names=class_names_from_metadata(metadata),
            end2end={"True": True, "False": False}.get(metadata.get("end2end")),
            square=square,
        )

    @property
    def session(self):
        """An onnxruntime InferenceSession of the model (the first one opens on first access)."""
        with self._runtime() as runtime:
            return runtime.session

    @property
    def names(self) -> dict[int, str]:
        """Class names by id, from the model metadata (empty if it has none)."""
        if self._names is None:
            with self._runtime() as runtime:
                self._names = runtime.names
        return self._names

    def class_name(self, class_id: int) -> str:
        """The name of a class id, ``class_<id>`` if the model does not name it."""
        return self.names.get(int(class_id), f"class_{int(class_id)}")

    def _forward(self, runtime: _Runtime, frame: torch.Tensor) -> tuple[torch.Tensor, tuple, tuple]:
        """Raw predictions of one ``(1, 3, H, W)`` frame, with its letterbox scale and padding."""
        batch, scale, pad = letterbox(frame, self.size, square=runtime.square)
        output = runtime.session.run(None, {runtime.input_name: batch.contiguous().numpy()})[0]
        return torch.from_numpy(output), scale, pad

    @torch.inference_mode()
    def detect(self, frames: torch.Tensor) -> list[Detections]:
        """Detect objects in a batch of frames.

        Args:
            frames: ``(B, 3, H, W)`` uint8 RGB.

        Returns:
            ``B`` Detections on the CPU, boxes in source pixels clipped to the frame.
        """
        _check_frames(frames)
        # Frame by frame: on this CPU a batch of one costs no more per frame than a batch of eight, the
        # session's arena then holds one frame's activations, and a 1920x1440 chunk is never converted
        # to float at once (265 MB for eight frames).
        # Each frame's predictions are decoded on their own: concatenating a chunk's would copy 2 MB a frame.
        shape = tuple(frames.shape[-2:])
        found = []
        with self._runtime() as runtime:
            for frame in frames.split(1):
                output, scale, pad = self._forward(runtime, frame.cpu())
                (one,) = decode_predictions(output, self.confidence, self.iou, end2end=runtime.end2end)
                one.boxes = unletterbox_boxes(one.boxes, scale, pad, shape)
                found.append(one)
        return found

    def class_names(self, frames: torch.Tensor) -> list[list[str]]:
        """The class name of every detection in each of the ``(B, 3, H, W)`` uint8 RGB frames."""
        return [[self.class_name(c) for c in one.classes.tolist()] for one in self.detect(frames)]

    def class_sets(self, frames: torch.Tensor) -> list[frozenset[str]]:
        """The names of the classes detected in each of the ``(B, 3, H, W)`` uint8 RGB frames."""
        return [frozenset(names) for names in self.class_names(frames)]

"""COCO object detection on frame batches: a YOLO ONNX model in onnxruntime, from letterbox to class names."""

from __future__ import annotations

import ast
import os
import queue
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Optional, Union

import torch

from ..errors import DetectorError, InputError
from .detector_build import resolve_detector
from .letterbox import check_frames, letterbox, unletterbox_boxes
from .yolo_outputs import Detections, decode_predictions

__all__ = ["Detections", "Detector", "class_names_from_metadata"]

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
        check_frames(frames)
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

    def labelled(self, frames: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, list[str]]]:
        """``(boxes (n, 4) float32 source pixels, scores (n,), n class names)`` of each of the ``(B, 3, H, W)`` frames."""
        return [(one.boxes, one.scores, [self.class_name(c) for c in one.classes.tolist()]) for one in self.detect(frames)]

    def class_names(self, frames: torch.Tensor) -> list[list[str]]:
        """The class name of every detection in each of the ``(B, 3, H, W)`` uint8 RGB frames."""
        return [names for _, _, names in self.labelled(frames)]

    def class_sets(self, frames: torch.Tensor) -> list[frozenset[str]]:
        """The names of the classes detected in each of the ``(B, 3, H, W)`` uint8 RGB frames."""
        return [frozenset(names) for names in self.class_names(frames)]

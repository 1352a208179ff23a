"""Which images make an image sequence, in what order, and what their names say: seconds or frame numbers.

A sequence is a folder of images or a glob pattern naming them. Its frames are the images (:data:`IMAGE_SUFFIXES`,
any case; hidden files left out) of one kind: names alike but for their numbers. Where a folder or pattern holds
several kinds of several images each (7-Scenes' ``frame-000000.color.png`` beside ``frame-000000.depth.png``),
a :class:`~seetrek_torch.errors.VideoReadError` lists them and the pattern that picks one; lone images of another
kind beside the frames (a ``preview.png``) are left out with a warning.

- **Seconds**: names that all end in a number after a ``_``, ``-`` or space, or are one (TUM's
  ``1305031102.175304.png``, ARKitScenes' ``41069021_3051.384.png``), at least one of them with decimals, all
  distinct and at a mean rate of 0.01 to 1000 a second, are seconds: the frames are ordered and timed by them.
  A version or shot number (``render_v2.1001.png``, ``shot010.0001.png``) is not. Whole numbers from a
  billion up (10 digits, zero-padding aside) are timestamps too (EuRoC's nanoseconds, a phone app's Unix
  milliseconds), in the first of seconds, milliseconds, microseconds and nanoseconds that gives a mean rate of
  1 to 1000 a second; at none, the frames are shown one after another, with a warning.
- **Order**: otherwise by the numbers in the path (``2.jpg`` before ``10.jpg``; a pattern over several folders
  takes one folder after another), text compared without case, ties by the path.
- **Frame numbers**: the last number of each name (ScanNet's ``20.jpg``, 7-Scenes' ``frame-000020.color.png``),
  where they rise along the order.
"""

from __future__ import annotations

import fnmatch
import glob
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from ..errors import VideoReadError

__all__ = ["IMAGE_SUFFIXES", "ImageSequence", "frame_number", "image_sequence", "is_frame_sequence", "sequence_name"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
_GLOB_CHARACTERS = re.compile(r"[*?\[]")
_DIGITS = re.compile(r"(\d+)")  # a group: split() keeps the numbers
_NUMBER = re.compile(r"\d+(?:\.\d+)?")  # a kind's names differ only in these
_SECONDS = re.compile(r"(?:^|[_\- ])(\d+(?:\.\d+)?)$")
_RATES = (0.01, 1000.0)  # frames a second that names read as seconds may give
_WHOLE_RATES = (1.0, 1000.0)  # the same for whole-number timestamps, narrow enough to tell their unit
_UNITS = (1.0, 1e-3, 1e-6, 1e-9)  # of whole-number timestamps, in seconds, tried in turn
_TIMESTAMPS_FROM = 10**9  # whole numbers this large are timestamps, not frame numbers (a billion frames)
_VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".ts", ".mts")
_COLOUR_MODES = ("RGB", "RGBA", "P", "CMYK", "YCbCr", "LAB", "HSV")


@dataclass(frozen=True)
class ImageSequence:
    """The images of a sequence and what their names say.

    Attributes:
        files: the image of each frame, in frame order.
        seconds: float64 ``(T,)`` the seconds in their names, or None.
        numbers: long ``(T,)`` the frame numbers in their names (rising), or None; None where there are seconds.
    """

    files: list[str]
    seconds: Tensor | None
    numbers: Tensor | None


def is_frame_sequence(path: str) -> bool:
    """Whether ``path`` names an image sequence: a folder, or a glob pattern that is not itself a file's name."""
    return os.path.isdir(path) or (not os.path.exists(path) and _GLOB_CHARACTERS.search(path) is not None)


def sequence_name(path: str) -> str:
    """A folder's parent and own name (``scene0000_00/color``, not every scene's ``color``); a pattern's last
    two folders without glob characters and what follows them (``seq-01/frame-*.color.png``)."""
    parts = Path(os.path.abspath(path)).parts
    literal = next((place for place, part in enumerate(parts) if _GLOB_CHARACTERS.search(part)), len(parts))
    return os.path.join(*[part for part in parts[max(literal - 2, 0):] if part != os.sep] or ["root"])


def image_sequence(path: str) -> ImageSequence:
    """The images of a folder or a pattern, in frame order, and the seconds or frame numbers in their names.

    Raises:
        VideoReadError: a folder or pattern that cannot be listed, holds no images, or several kinds of them.
    """
    try:
        files = _image_files(path)
    except OSError as error:
        raise VideoReadError(f"{path}: cannot be listed ({error})") from error
    files = _frames_of_one_kind(path, files)
    seconds = _seconds_in_names(files)
    if seconds is not None:
        order = np.argsort(seconds, kind="stable")
        return ImageSequence([files[i] for i in order], torch.from_numpy(seconds[order]), None)
    files = sorted(files, key=_natural_key)
    return ImageSequence(files, None, _numbers_in_names(files))


def _image_files(path: str) -> list[str]:
    if os.path.isdir(path):
        with os.scandir(path) as listing:
            entries = [entry for entry in listing if not entry.name.startswith(".")]
        files = [entry.path for entry in entries if entry.is_file() and _is_image(entry.name)]
        if not files:
            raise VideoReadError(f"{path}: is a folder without images ({', '.join(IMAGE_SUFFIXES)}){_what_else(entries)}")
        return files
    files = [name for name in glob.glob(path) if _is_image(name) and not os.path.basename(name).startswith(".")
             and os.path.isfile(name)]
    if not files:
        raise VideoReadError(f"{path}: no such file, and as a pattern it matches no image ({', '.join(IMAGE_SUFFIXES)})")
    return files


def _is_image(name: str) -> bool:
    return name.lower().endswith(IMAGE_SUFFIXES)


def _what_else(entries: list[os.DirEntry]) -> str:
    """What a folder without images holds instead, for its error."""
    folders = sorted(entry.name for entry in entries if entry.is_dir())
    videos = sorted(entry.name for entry in entries if entry.is_file() and entry.name.lower().endswith(_VIDEO_SUFFIXES))
    if videos:
        return f"; it holds {len(videos)} video file(s) ({', '.join(videos[:3])}): open each one"
    if folders:
        return f"; its folders: {', '.join(folders[:8])}"
    return ""


def _kind(file: str) -> str:
    """The name with its numbers as ``*``, in lower case: names of one kind differ only in their numbers."""
    return _NUMBER.sub("*", os.path.basename(file)).lower()


def _frames_of_one_kind(path: str, files: list[str]) -> list[str]:
    """``files`` of the one kind with several images, lone images of other kinds left out with a warning; all of
    them where no kind has several. A VideoReadError where several kinds have several."""
    kinds: dict[str, list[str]] = {}
    for file in files:
        kinds.setdefault(_kind(file), []).append(file)
    several = [members for members in kinds.values() if len(members) > 1]
    if not several:
        return files
    if len(several) > 1:
        raise VideoReadError(_several_kinds(path, files, several))
    frames = set(several[0])
    lone = sorted(os.path.basename(file) for file in files if file not in frames)
    if lone:
        warnings.warn(f"{path}: {len(lone)} image(s) not named like its {len(several[0])} frames are left out: "
                      f"{', '.join(lone[:3])}", stacklevel=4)
    return several[0]


def _several_kinds(path: str, files: list[str], several: list[list[str]]) -> str:
    """The error of a sequence of several kinds: each kind (colour ones first) and a pattern of the first."""
    described = []
    for members in several:
        try:
            with Image.open(members[0]) as image:
                mode = image.mode
        except (OSError, ValueError, SyntaxError):
            mode = "unreadable"
        described.append((mode not in _COLOUR_MODES, -len(members), _kind(members[0]), mode, members))
    described.sort(key=lambda row: row[:3])
    listed = ", ".join(f"{_NUMBER.sub('*', os.path.basename(members[0]))} ({len(members)}, {mode})"
                       for *_, mode, members in described[:4])
    message = f"{path}: holds images of several kinds: {listed}"
    pattern = _pattern_of(described[0][-1], files)
    if pattern is None:
        return f"{message}; open a folder that holds one kind"
    folder = glob.escape(path) if os.path.isdir(path) else os.path.dirname(path)
    return f"{message}; name the frames' kind with a pattern, such as {os.path.join(folder, pattern)!r}"


def _pattern_of(members: list[str], files: list[str]) -> str | None:
    """A glob of the names ``members`` that no other of ``files`` matches: their numbers as ``*``, else as so
    many ``[0-9]`` where the numbers have one width; None if neither does."""
    chosen = set(members)
    names, others = [os.path.basename(f) for f in members], [os.path.basename(f) for f in files if f not in chosen]
    pieces = _DIGITS.split(names[0])  # text, digits, text, ...
    widths = {tuple(len(run) for run in _DIGITS.findall(name)) for name in names}
    candidates = ["".join("*" if place % 2 else glob.escape(piece) for place, piece in enumerate(pieces))]
    if len(widths) == 1:
        candidates.append("".join("[0-9]" * len(piece) if place % 2 else glob.escape(piece)
                                  for place, piece in enumerate(pieces)))
    for pattern in candidates:
        if all(fnmatch.fnmatchcase(name, pattern) for name in names) and \
                not any(fnmatch.fnmatchcase(name, pattern) for name in others):
            return pattern
    return None


def _seconds_in_names(files: list[str]) -> np.ndarray | None:
    """float64 ``(T,)`` the seconds each name ends in, where they all are seconds (see the module); else None."""
    found = [_SECONDS.search(os.path.splitext(os.path.basename(file))[0]) for file in files]
    if len(files) < 2 or not all(found):
        return None
    texts = [match.group(1) for match in found]
    if any("." in text for text in texts):
        return _at_a_rate(np.array([float(text) for text in texts]), _RATES)
    whole = [int(text) for text in texts]
    if min(whole) < _TIMESTAMPS_FROM:
        return None  # frame numbers
    for unit in _UNITS:
        seconds = _at_a_rate(np.array([number * unit for number in whole]), _WHOLE_RATES)
        if seconds is not None:
            return seconds
    warnings.warn(f"{os.path.dirname(files[0])}: the images are named by whole numbers from a billion up, which "
                  f"give no rate of 1 to 1000 a second in seconds, ms, us or ns: they are shown one after another",
                  stacklevel=5)
    return None


def _at_a_rate(seconds: np.ndarray, rates: tuple[float, float]) -> np.ndarray | None:
    """``seconds`` if they are distinct and their mean rate lies within ``rates``."""
    span = float(seconds.max() - seconds.min())
    if len(set(seconds.tolist())) != len(seconds) or not rates[0] <= (len(seconds) - 1) / span <= rates[1]:
        return None
    return seconds


def frame_number(file: str) -> int | None:
    """The last whole number of a file's name without its suffix (ScanNet's ``20.jpg`` and ``pose/20.txt``,
    7-Scenes' ``frame-000020.color.png`` and ``frame-000020.pose.txt``: 20), or None."""
    found = _DIGITS.findall(os.path.splitext(os.path.basename(file))[0])
    return int(found[-1]) if found else None


def _numbers_in_names(files: list[str]) -> Tensor | None:
    """long ``(T,)`` the last whole number of each name without its suffix, where every name in frame order has
    one, below :data:`_TIMESTAMPS_FROM`, and they rise; else None."""
    numbers = [frame_number(file) for file in files]
    if None in numbers or max(numbers) >= _TIMESTAMPS_FROM:
        return None
    rising = all(after > before for before, after in zip(numbers, numbers[1:]))
    return torch.tensor(numbers, dtype=torch.long) if rising else None


def _natural_key(file: str) -> tuple[list[tuple[int, int | str]], str]:
    """Sort key of a path whose digit runs compare as numbers (``2.jpg`` before ``10.jpg``), its text without
    case, ties broken by the path itself (``f_01`` and ``f_1``)."""
    parts = [(0, int(part)) if part.isdigit() else (1, part.casefold()) for part in _DIGITS.split(file) if part]
    return parts, file

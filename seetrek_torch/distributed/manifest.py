"""Manifests: the videos of a dataset, one per line of a text or JSONL file, or a list, checked for structure.

A file is read a line at a time (:func:`iter_manifest`), so a manifest of a whole training set is never held as
one list of items; what stays in memory is the set of keys seen, which catches an item listed twice.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator, Sequence, Union

from ..errors import InputError

__all__ = ["iter_manifest", "read_manifest"]

_ITEM_KEYS = ("video", "id", "intrinsics", "bounds")

Manifest = Union[str, os.PathLike, Sequence]


def _item(entry: Any, where: str, folder: str) -> dict:
    if isinstance(entry, (str, os.PathLike)):
        entry = {"video": os.fspath(entry)}
    if not isinstance(entry, dict) or not isinstance(entry.get("video"), str) or not entry["video"]:
        raise InputError(f"manifest {where}: expected a path or an object with a 'video' path, got {entry!r}")
    if entry.get("id") is not None and not isinstance(entry["id"], str):
        raise InputError(f"manifest {where}: 'id' must be a string, got {entry['id']!r}")
    item = {key: entry[key] for key in _ITEM_KEYS if entry.get(key) is not None}
    item["key"] = item.get("id", item["video"])
    item["path"] = os.path.join(folder, item["video"])  # absolute paths stay as they are
    return item


def _file_entries(path: Path) -> Iterator[tuple[Any, int]]:
    """The entries of a manifest file and their line numbers, a line at a time."""
    number = 0
    try:
        with open(path, encoding="utf-8") as lines:
            for number, line in enumerate(lines, 1):
                if not line.strip() or line.lstrip().startswith("#"):
                    continue
                if path.suffix == ".jsonl":
                    try:
                        yield json.loads(line), number
                    except json.JSONDecodeError as error:
                        raise InputError(f"manifest {path} line {number}: invalid JSON ({error})") from error
                else:
                    yield line.strip(), number
    except UnicodeDecodeError as error:
        raise InputError(f"manifest {path} line {number + 1}: cannot be read ({error})") from error
    except OSError as error:
        raise InputError(f"manifest {path}: cannot be read ({error})") from error


def iter_manifest(manifest: Manifest) -> Iterator[dict]:
    """The items of a manifest one at a time, as :func:`read_manifest` describes them; the InputError of a
    malformed entry is raised when iteration reaches it."""
    if isinstance(manifest, (str, os.PathLike)):
        path = Path(manifest)
        entries, folder, place = _file_entries(path), str(path.resolve().parent), f"{path} line {{}}"
    elif isinstance(manifest, Sequence):
        entries, folder, place = ((entry, index) for index, entry in enumerate(manifest)), os.getcwd(), "item {}"
    else:
        raise InputError(f"manifest must be a file or a list, got {type(manifest).__name__}")
    seen: dict[str, int] = {}
    for entry, number in entries:
        item = _item(entry, place.format(number), folder)
        if item["key"] in seen:
            raise InputError(f"manifest {place.format(number)}: {item['key']!r} is listed twice (first at "
                             f"{place.format(seen[item['key']])}); give each entry an 'id'")
        seen[item["key"]] = number
        yield item


def read_manifest(manifest: Manifest) -> list[dict]:
    """The items of a manifest, checked for structure (each video's settings are checked when it is processed).

    Args:
        manifest: a ``.jsonl`` file with one object per line, ``{"video": path, "id"?: str,
            "intrinsics"?: 3x3 | [fx, fy, cx, cy] | {fx, fy, cx, cy}, "bounds"?: [start_s, end_s]}``
            (other keys are ignored); any other text file with one video path per line (blank lines
            and ``#`` comments skipped); or a list of paths and such objects. Relative paths in a file
            are relative to the file's folder.

    Returns:
        the items, each with its ``key`` (``id``, else ``video``) and resolved ``path``; for a manifest too
        large to hold as a list, :func:`iter_manifest` gives them one at a time.

    Raises:
        InputError: an unreadable manifest, a malformed line, or two items with the same key.
    """
    return list(iter_manifest(manifest))

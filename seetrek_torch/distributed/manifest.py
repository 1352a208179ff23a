"""Manifests: the videos of a dataset, one per line of a text or JSONL file, or a list, checked for structure."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence, Union

from ..errors import InputError

__all__ = ["read_manifest"]

_ITEM_KEYS = ("video", "id", "intrinsics", "bounds")


def _item(entry: Any, where: str, folder: Path) -> dict:
    if isinstance(entry, (str, os.PathLike)):
        entry = {"video": os.fspath(entry)}
    if not isinstance(entry, dict) or not isinstance(entry.get("video"), str) or not entry["video"]:
        raise InputError(f"manifest {where}: expected a path or an object with a 'video' path, got {entry!r}")
    if entry.get("id") is not None and not isinstance(entry["id"], str):
        raise InputError(f"manifest {where}: 'id' must be a string, got {entry['id']!r}")
    item = {key: entry[key] for key in _ITEM_KEYS if entry.get(key) is not None}
    item["key"] = item.get("id", item["video"])
    item["path"] = os.fspath(folder / item["video"])  # absolute paths stay as they are
    return item


def read_manifest(manifest: Union[str, os.PathLike, Sequence]) -> list[dict]:
    """The items of a manifest, checked for structure (each video's settings are checked when it is processed).

    Args:
        manifest: a ``.jsonl`` file with one object per line, ``{"video": path, "id"?: str,
            "intrinsics"?: 3x3 | [fx, fy, cx, cy] | {fx, fy, cx, cy}, "bounds"?: [start_s, end_s]}``
            (other keys are ignored); any other text file with one video path per line (blank lines
            and ``#`` comments skipped); or a list of paths and such objects. Relative paths in a file
            are relative to the file's folder.

    Returns:
        the items, each with its ``key`` (``id``, else ``video``) and resolved ``path``.

    Raises:
        InputError: an unreadable manifest, a malformed line, or two items with the same key.
    """
    if isinstance(manifest, (str, os.PathLike)):
        path = Path(manifest)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as error:
            raise InputError(f"manifest {path}: cannot be read ({error})") from error
        entries = []
        for number, line in enumerate(lines, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            if path.suffix == ".jsonl":
                try:
                    line = json.loads(line)
                except json.JSONDecodeError as error:
                    raise InputError(f"manifest {path} line {number}: invalid JSON ({error})") from error
            entries.append((line if isinstance(line, dict) else line.strip(), f"{path} line {number}"))
        folder = path.resolve().parent
    elif isinstance(manifest, Sequence):
        entries = [(entry, f"item {index}") for index, entry in enumerate(manifest)]
        folder = Path.cwd()
    else:
        raise InputError(f"manifest must be a file or a list, got {type(manifest).__name__}")
    items, seen = [], {}
    for entry, where in entries:
        item = _item(entry, where, folder)
        if item["key"] in seen:
            raise InputError(f"manifest {where}: {item['key']!r} is listed twice (first at {seen[item['key']]}); "
                             "give each entry an 'id'")
        seen[item["key"]] = where
        items.append(item)
    return items

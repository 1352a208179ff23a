"""Batch output: one record per video, as whole fsynced JSONL lines or whole Parquet part files, read back to resume.

A record is ``{"video", "id"?, "status": "ok" | "error", "error"?, "analysis"?: VideoAnalysis.to_dict(),
"images"?: PNG paths relative to the output folder, "warnings"?: [str], "seconds"}``; in Parquet,
``analysis`` is its JSON text. The latest record of an item (its ``id``, else its ``video``) wins.
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path
from typing import Union

from ..errors import ConfigError, MissingDependencyError
from ..runtime.files import write_atomically

__all__ = ["open_store", "read_records", "record_key", "FORMATS"]

FORMATS = ("jsonl", "parquet")
_PARQUET_FLUSH = 32  # records per Parquet part file: a killed run redoes at most this many


def record_key(record: dict) -> str:
    """The item a record belongs to: its ``id``, else its ``video``."""
    return record.get("id") or record["video"]


def _read_jsonl(path: Path) -> tuple[list[dict], int]:
    """The complete records of a JSONL file and the byte length they span (a torn last line is left out)."""
    data = path.read_bytes() if path.exists() else b""
    records, end = [], 0
    for line in data.splitlines(keepends=True):
        try:
            if not line.endswith(b"\n"):
                raise ValueError("no line end")
            records.append(json.loads(line))
        except ValueError:
            break  # lines are appended whole and fsynced, so only the last one can be torn
        end += len(line)
    return records, end


class _JsonlStore:
    """``records.jsonl``: each record appended as one line and fsynced; a torn last line (a run killed while
    writing it) is cut off when a run resumes, so the file holds only complete records."""

    def __init__(self, out_dir: Path) -> None:
        self.path = out_dir / "records.jsonl"
        self._file = None

    def resume(self) -> list[dict]:
        """The records so far; opens the file for appending."""
        records, end = _read_jsonl(self.path)
        if self.path.exists() and end < self.path.stat().st_size:
            os.truncate(self.path, end)
        self._file = open(self.path, "ab")
        return records

    def append(self, record: dict) -> None:
        self._file.write(json.dumps(record, allow_nan=False).encode() + b"\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


def _parquet():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError as error:
        raise MissingDependencyError(f"format='parquet' needs pyarrow: pip install 'seetrek_torch[ray]' ({error})") \
            from error
    return pyarrow, pyarrow.parquet


def _parquet_schema(pa):
    return pa.schema([("video", pa.string()), ("id", pa.string()), ("status", pa.string()), ("error", pa.string()),
                      ("analysis", pa.string()), ("images", pa.list_(pa.string())),
                      ("warnings", pa.list_(pa.string())), ("seconds", pa.float64())])


def _read_parquet(folder: Path) -> list[dict]:
    """Records of every part file, oldest first; ``analysis`` is stored as its JSON text."""
    _, pq = _parquet()
    records = []
    for part in sorted(folder.glob("part-*.parquet")):
        for row in pq.read_table(part).to_pylist():
            record = {key: value for key, value in row.items() if value is not None}
            if "analysis" in record:
                record["analysis"] = json.loads(record["analysis"])
            records.append(record)
    return records


class _ParquetStore:
    """``records/part-<run>-<n>.parquet``: records buffered and written every few dozen as one file, through a
    temporary file and a rename, so a part file is complete or absent."""

    def __init__(self, out_dir: Path) -> None:
        self.pa, self.pq = _parquet()
        self.folder = out_dir / "records"
        self.folder.mkdir(exist_ok=True)
        self.run = time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
        self.buffer: list[dict] = []
        self.parts = 0

    def resume(self) -> list[dict]:
        """The records so far."""
        return _read_parquet(self.folder)

    def append(self, record: dict) -> None:
        row = dict(record)
        if "analysis" in row:
            row["analysis"] = json.dumps(row["analysis"], allow_nan=False)
        self.buffer.append(row)
        if len(self.buffer) >= _PARQUET_FLUSH:
            self._flush()

    def _flush(self) -> None:
        if not self.buffer:
            return
        table = self.pa.Table.from_pylist(self.buffer, schema=_parquet_schema(self.pa))
        sink = io.BytesIO()
        self.pq.write_table(table, sink)
        write_atomically(self.folder / f"part-{self.run}-{self.parts:05d}.parquet", sink.getvalue())
        self.buffer, self.parts = [], self.parts + 1

    def close(self) -> None:
        self._flush()


def open_store(out_dir: Path, format: str):
    """The record store of ``out_dir`` in ``format``: ``resume()`` -> records so far, ``append(record)``, ``close()``."""
    if format not in FORMATS:
        raise ConfigError(f"format must be one of {FORMATS}, got {format!r}")
    return (_JsonlStore if format == "jsonl" else _ParquetStore)(out_dir)


def read_records(out_dir: Union[str, os.PathLike]) -> dict[str, dict]:
    """The latest record of each item under ``out_dir`` (JSONL and Parquet), keyed by :func:`record_key`."""
    out_dir = Path(out_dir)
    records = _read_jsonl(out_dir / "records.jsonl")[0]
    if (out_dir / "records").is_dir():
        records += _read_parquet(out_dir / "records")
    return {record_key(record): record for record in records}

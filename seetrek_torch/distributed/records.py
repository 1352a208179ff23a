"""Batch output: one record per video, as whole fsynced JSONL lines or whole Parquet part files, read back to resume.

A record is ``{"video", "id"?, "status": "ok" | "error" | "lost", "error"?, "images"?: PNG paths relative to the
output folder, "warnings"?: [str], "seconds", "analysis"?: VideoAnalysis.to_dict()}``; in Parquet, ``analysis``
is its JSON text. The latest record of an item (its ``id``, else its ``video``) wins. ``"error"`` is the video's
own failure; ``"lost"`` is the infrastructure's (its worker process, actor or node died every time it was
tried), never final: a rerun tries the item again.

Resuming reads the records without their analyses: a JSONL record is written with ``analysis`` last, after
fields that hold no objects, so the text before it is a record of its own; Parquet reads the columns it needs.
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path
from typing import Iterator, Union

from ..errors import ConfigError, MissingDependencyError
from ..runtime.files import write_atomically

__all__ = ["open_store", "read_records", "record_key", "outcome", "FORMATS"]

FORMATS = ("jsonl", "parquet")
_PARQUET_FLUSH = 32  # records per Parquet part file: a killed run redoes at most this many
_ANALYSIS = b', "analysis": '
_HEADER_COLUMNS = ["video", "id", "status", "error", "images", "warnings", "seconds"]  # all but analysis


def record_key(record: dict) -> str:
    """The item a record belongs to: its ``id``, else its ``video``."""
    return record.get("id") or record["video"]


def outcome(record: dict) -> str:
    """``"ok"``, ``"error"`` (the video's own) or ``"lost"`` (its worker's); a ``WorkerLost`` error of a run made
    before losses had a status of their own counts as lost."""
    if record["status"] == "error" and record.get("error", "").startswith("WorkerLost:"):
        return "lost"
    return record["status"]


def _line(record: dict) -> bytes:
    """A record as one JSONL line, ``analysis`` last."""
    fields = {key: value for key, value in record.items() if key != "analysis"}
    if "analysis" in record:
        fields["analysis"] = record["analysis"]
    return json.dumps(fields, allow_nan=False).encode() + b"\n"


def _header(line: bytes) -> dict:
    """A record's fields but ``analysis``, without parsing the analysis when it comes last (the line then ends
    with the analysis object's ``}`` and the record's). A ``"`` in a JSON string is escaped, so
    ``, "analysis": `` outside one starts the field. A record written in another order (by an earlier
    version: ``seconds`` last) is parsed whole. Raises ValueError for a bad line."""
    cut = line.find(_ANALYSIS)
    if cut >= 0 and line.endswith(b"}}\n"):
        try:
            return json.loads(line[:cut] + b"}")
        except ValueError:
            pass
    record = json.loads(line)
    record.pop("analysis", None)
    return record


def _scan_jsonl(path: Path, analyses: bool) -> Iterator[tuple[dict, int]]:
    """The complete records of a JSONL file, a line at a time, each with the byte offset where it ends; a torn
    last line is left out (lines are appended whole and fsynced, so only the last one can be torn)."""
    if not path.exists():
        return
    end = 0
    with open(path, "rb") as lines:
        for line in lines:
            if not line.endswith(b"\n"):
                return
            try:
                record = json.loads(line) if analyses else _header(line)
            except ValueError:
                return
            end += len(line)
            yield record, end


class _JsonlStore:
    """``records.jsonl``: each record appended as one line and fsynced; a torn last line (a run killed while
    writing it) is cut off when a run resumes, so the file holds only complete records."""

    def __init__(self, out_dir: Path) -> None:
        self.path = out_dir / "records.jsonl"
        self._file = None

    def resume(self) -> dict[str, str]:
        """Each recorded item's :func:`outcome`, read without the analyses; opens the file for appending."""
        outcomes, end = {}, 0
        for record, end in _scan_jsonl(self.path, analyses=False):
            outcomes[record_key(record)] = outcome(record)
        if self.path.exists() and end < self.path.stat().st_size:
            os.truncate(self.path, end)
        self._file = open(self.path, "ab")
        return outcomes

    def append(self, record: dict) -> None:
        self._file.write(_line(record))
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


def _scan_parquet(folder: Path, analyses: bool) -> Iterator[dict]:
    """Records of every part file, oldest first; ``analysis`` is stored as its JSON text (not read without
    ``analyses``)."""
    _, pq = _parquet()
    for part in sorted(folder.glob("part-*.parquet")):
        for row in pq.read_table(part, columns=None if analyses else _HEADER_COLUMNS).to_pylist():
            record = {key: value for key, value in row.items() if value is not None}
            if "analysis" in record:
                record["analysis"] = json.loads(record["analysis"])
            yield record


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

    def resume(self) -> dict[str, str]:
        """Each recorded item's :func:`outcome`, read without the analyses."""
        return {record_key(record): outcome(record) for record in _scan_parquet(self.folder, analyses=False)}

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
    """The record store of ``out_dir`` in ``format``: ``resume()`` -> {key: outcome}, ``append(record)``,
    ``close()``."""
    if format not in FORMATS:
        raise ConfigError(f"format must be one of {FORMATS}, got {format!r}")
    return (_JsonlStore if format == "jsonl" else _ParquetStore)(out_dir)


def read_records(out_dir: Union[str, os.PathLike], analyses: bool = True) -> dict[str, dict]:
    """The latest record of each item under ``out_dir`` (JSONL and Parquet), keyed by :func:`record_key`.

    Args:
        analyses: False leaves ``analysis`` out of every record, and out of what is parsed: statuses and errors
            of a dataset's records in seconds.
    """
    out_dir = Path(out_dir)
    records = {record_key(record): record for record, _ in _scan_jsonl(out_dir / "records.jsonl", analyses)}
    if (out_dir / "records").is_dir():
        records.update((record_key(record), record) for record in _scan_parquet(out_dir / "records", analyses))
    return records

"""Resuming a large run: a 100,000-entry manifest with 99,990 records done; how soon the driver works, its peak RSS.

Run from the repository root with the venv's python::

    python benchmarks/bench_resume.py [--entries 100000] [--missing 10] [--seconds 3] [--size 240x320]
                                      [--format jsonl|parquet] [--json PATH]

Every entry is the same rendered walk of ``--seconds`` (``bench_batch.render_videos``) under an id of its own.
One real record of it is made first; the records of the first ``entries - missing`` ids are copies of that
record (analysis and all, so the records file has a real dataset's bytes per record) written straight to the
store, as a run killed near its end leaves them. Then a fresh driver process resumes with ``preprocess``
(local engine, one worker) and reports ``scan_s`` (the manifest checked and the records read, before any
worker: BatchSummary.scan_seconds), ``first_record_s`` (the call to the first new record on disk, a worker's
start and one video included; JSONL only: Parquet writes its part at the end), the driver's RSS before the
call (its imports and a SeeTrek built, the check ``preprocess`` makes first) and its peak (``ru_maxrss``:
workers are other processes), the same for its anonymous memory (``RssAnon``, sampled every 10 ms: what
the driver allocates; the whole RSS also counts the mapped pages of torch's and onnxruntime's libraries,
which came out 240 MB apart between otherwise equal runs here, the anonymous part not), and how long
``read_records(analyses=False)`` takes over all the records.
Results are named by CPU (default ``benchmarks/results/resume-<format>-<cpu>.json``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench_batch import render_videos, results_path
from seetrek_torch import SeeTrek
from seetrek_torch.distributed import preprocess, read_records
from seetrek_torch.distributed.records import open_store
from seetrek_torch.runtime.cpu import machine_record


def item_id(number: int) -> str:
    return f"item-{number:06d}"


def make_run(folder: Path, video: Path, entries: int, missing: int, format: str) -> int:
    """The manifest and the records of a run done but for its last ``missing`` entries; the bytes per record."""
    with open(folder / "manifest.jsonl", "w") as manifest:
        manifest.writelines(json.dumps({"video": str(video), "id": item_id(n)}) + "\n" for n in range(entries))
    seed = folder / "seed"
    summary = preprocess([{"video": str(video), "id": item_id(0)}], seed, format=format)
    assert summary.ok == 1, summary.failed
    out = folder / "out"
    out.mkdir()
    if format == "jsonl":  # the store's own line, with each id in turn (an fsync per line would take minutes)
        line = (seed / "records.jsonl").read_bytes()
        with open(out / "records.jsonl", "wb") as records:
            records.writelines(line.replace(item_id(0).encode(), item_id(n).encode(), 1)
                               for n in range(entries - missing))
        return len(line)
    record = read_records(seed)[item_id(0)]
    store = open_store(out, format)
    store.resume()
    for n in range(entries - missing):
        store.append({**record, "id": item_id(n)})
    store.close()
    return len(json.dumps(record))


def memory() -> dict[str, float]:
    """This process's resident memory now, MB: all of it and its anonymous part (what it allocated itself)."""
    with open("/proc/self/status") as status:
        fields = dict(line.split(":", 1) for line in status)
    return {name: int(fields[name].split()[0]) / 1024 for name in ("VmRSS", "RssAnon")}


def watch(path: Path, size: int, seen: dict) -> None:
    """Until ``seen["stop"]``: the peak anonymous RSS (sampled every 10 ms) and when ``path`` first grew past
    ``size`` bytes."""
    while not seen.get("stop"):
        seen["peak_anon"] = max(seen.get("peak_anon", 0.0), memory()["RssAnon"])
        if "grew" not in seen and path.exists() and path.stat().st_size > size:
            seen["grew"] = time.perf_counter()
        time.sleep(0.01)


def drive(folder: Path, format: str) -> dict:
    """The resuming driver, in a process of its own: its figures."""
    SeeTrek()  # what preprocess builds first, as a check
    before = memory()
    records = folder / "out" / "records.jsonl"
    seen: dict = {}
    watcher = threading.Thread(target=watch, args=(records, records.stat().st_size if records.exists() else 0, seen),
                               daemon=True)
    watcher.start()
    start = time.perf_counter()
    summary = preprocess(folder / "manifest.jsonl", folder / "out", workers=1, format=format)
    seen["stop"] = True
    watcher.join()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    begin = time.perf_counter()
    headers = read_records(folder / "out", analyses=False)
    headers_s = time.perf_counter() - begin
    assert len(headers) == summary.total and not any("analysis" in record for record in headers.values())
    return {"total": summary.total, "done_before": summary.done_before, "ok": summary.ok,
            "failed": summary.failed, "lost": summary.lost, "scan_s": summary.scan_seconds,
            "first_record_s": round(seen["grew"] - start, 3) if "grew" in seen else None, "total_s": summary.seconds,
            "driver_rss_before_mb": round(before["VmRSS"], 1), "driver_peak_rss_mb": round(peak, 1),
            "driver_anon_before_mb": round(before["RssAnon"], 1), "driver_peak_anon_mb": round(seen["peak_anon"], 1),
            "read_headers_s": round(headers_s, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--entries", type=int, default=100_000)
    parser.add_argument("--missing", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--size", default="240x320", help="HxW")
    parser.add_argument("--format", choices=("jsonl", "parquet"), default="jsonl")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--drive", type=Path, default=None, help=argparse.SUPPRESS)  # the driver, in a child
    args = parser.parse_args()
    if args.drive:
        print(json.dumps(drive(args.drive, args.format)))
        return
    size = tuple(int(s) for s in args.size.split("x"))
    (video,) = render_videos(1, args.seconds, size)
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        record_bytes = make_run(Path(folder), video, args.entries, args.missing, args.format)
        setup_s = time.perf_counter() - start
        child = subprocess.run([sys.executable, __file__, "--drive", folder, "--format", args.format],
                               capture_output=True, text=True)
        if child.returncode:
            sys.exit(child.stderr[-3000:])
        row = json.loads(child.stdout.strip().splitlines()[-1])
        records_mb = sum(p.stat().st_size for p in (Path(folder) / "out").rglob("*") if p.is_file()) / 2**20
    row.update(entries=args.entries, missing=args.missing, format=args.format, bytes_per_record=record_bytes,
               records_mb=round(records_mb, 1), setup_s=round(setup_s, 1))
    print(f"{args.entries} entries, {args.entries - args.missing} recorded ({record_bytes} bytes a record, "
          f"{row['records_mb']} MB of {args.format}): scan {row['scan_s']} s, first new record "
          f"{row['first_record_s']} s, run {row['total_s']} s; driver RSS {row['driver_rss_before_mb']} MB "
          f"before, {row['driver_peak_rss_mb']} MB at peak (anonymous: {row['driver_anon_before_mb']} -> "
          f"{row['driver_peak_anon_mb']} MB); read_records(analyses=False) {row['read_headers_s']} s")
    path = args.json or results_path(f"resume-{args.format}")
    settings = {key: value for key, value in vars(args).items() if key not in ("json", "drive")}
    path.write_text(json.dumps({"settings": settings, "machine_record": machine_record(), "results": [row]},
                               indent=1))


if __name__ == "__main__":
    main()

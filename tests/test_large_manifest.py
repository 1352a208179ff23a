"""A 100,000-entry manifest resumed with 99,990 records done (``benchmarks/bench_resume.py``): the driver streams
the manifest and reads the records without their analyses, so it starts in seconds and its memory stays flat."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_resuming_a_100k_manifest(built_detector, tmp_path):
    results = tmp_path / "resume.json"
    run = subprocess.run([sys.executable, "benchmarks/bench_resume.py", "--entries", "100000", "--missing", "10",
                          "--seconds", "1", "--size", "120x160", "--json", str(results)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    (row,) = json.loads(results.read_text())["results"]
    print("\n" + run.stdout.strip())
    assert (row["total"], row["done_before"], row["ok"], row["failed"], row["lost"]) == (100_000, 99_990, 10, {}, {})
    assert row["records_mb"] > 150  # real records, analyses and all (about 2 KB each)
    # bounds for a loaded 2-core machine; measured here: 1.3-2.4 s, 5.3-9 s, +33 MB, 0.7-1.4 s
    assert row["scan_s"] < 15 and row["first_record_s"] < 40
    assert row["driver_peak_anon_mb"] - row["driver_anon_before_mb"] < 100  # the driver's own allocations
    assert row["read_headers_s"] < 15

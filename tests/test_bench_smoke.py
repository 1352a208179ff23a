"""CI's smoke run of the odometry benchmark: two tiny rendered sequences, every method, scored with evo."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from seetrek_torch import PROFILES

pytest.importorskip("evo")
pytest.importorskip("cv2")

ROOT = Path(__file__).resolve().parents[1]
METHODS = {"ours", "ours jitter 1", "ours unit-scale", "ours fast profile", "ours f+30%", "ours f-30%", "reference", "reference KITTI-K"}
METRICS = {"ate_rmse", "ate_over_spread", "rpe_rot_median_deg", "rpe_rot_p90_deg", "rot_over_5deg_share",
           "dir_median_deg", "dir_p90_deg", "nan_poses", "path_length", "ms_per_frame", "decode_ms_per_frame"}


def test_benchmark_smoke_run(tmp_path):
    results = tmp_path / "odometry.json"
    env = {**os.environ, "SEETREK_CACHE_DIR": str(tmp_path / "cache")}
    run = subprocess.run([sys.executable, "benchmarks/bench_odometry.py", "--smoke", "--jitter", "1", "--json", str(results)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "ATE/sprd" in run.stdout and "spread of ours over the plain run and 1 jittered ones" in run.stdout
    first = run.stdout.splitlines()[0]  # what ran, on which CPU and commit
    assert first.startswith("rendered sequences (python benchmarks/bench_odometry.py --smoke") and "commit" in first
    assert results.with_suffix(".txt").read_text().strip() == run.stdout.strip()
    data = json.loads(results.read_text())
    assert set(data) >= {"settings", "environment", "sequences", "results", "total_s"}
    assert set(data["sequences"]) == {"tum_fr1_xyz", "smooth"}
    assert all(entry["frames"] == 40 and entry["size"] == [240, 320] for entry in data["sequences"].values())
    rows = data["results"]
    assert {(row["sequence"], row["method"]) for row in rows} == {(s, m) for s in data["sequences"] for m in METHODS}
    for row in rows:
        assert {"ms_per_frame", "decode_ms_per_frame", "sampled", "dropped"} <= set(row)
        if row["method"].startswith("ours") or not row["dropped"]:  # OpenCV may throw on the reference
            assert METRICS <= set(row), (row["method"], sorted(METRICS - set(row)))
        if row["method"].startswith("ours"):
            interval = PROFILES["fast"]["interval"] if row["method"] == "ours fast profile" else 4
            sampled = -(-40 // interval)
            assert row["nan_poses"] == 0 and row["steps"] == sampled - 1 and row["sampled"] == sampled
    by_run = {(row["sequence"], row["method"]): row for row in rows}
    assert any(by_run[s, "ours"]["ate_rmse"] != by_run[s, "ours jitter 1"]["ate_rmse"] for s in data["sequences"])
    # renders are cached outside the repository, under the given cache dir
    assert len(list((tmp_path / "cache" / "bench").glob("*/video.mp4"))) == 2

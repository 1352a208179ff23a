"""The odometry benchmark on real footage (``bench_odometry.py --real``): its clips' checks, and a smoke run.

The clips ship in Debian packages that a fresh machine lacks (``benchmarks/real_clips.py``): the smoke run is
skipped, with the command that gets them, when they are not there; the checks run everywhere.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("evo")
pytest.importorskip("cv2")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_clips  # noqa: E402


def _fake(tmp_path, monkeypatch, content: bytes | None):
    """A clip of the benchmark's package moved to a member that only a fetch into ``tmp_path`` can hold."""
    monkeypatch.setenv("SEETREK_CACHE_DIR", str(tmp_path))
    clip = dataclasses.replace(real_clips.CLIPS["visp_cube"], member="seetrek-test/not-in-any-package.mpeg")
    if content is not None:
        path = real_clips.fetched_root(clip.package) / clip.member
        path.parent.mkdir(parents=True)
        path.write_bytes(content)
    return clip


def test_missing_clip_says_how_to_get_it(tmp_path, monkeypatch):
    clip = _fake(tmp_path, monkeypatch, None)
    with pytest.raises(real_clips.ClipMissing) as missing:
        real_clips.locate(clip)
    message = str(missing.value)
    assert f"apt-get install visp-images-data={clip.version}" in message
    assert "benchmarks/real_clips.py --fetch" in message and str(real_clips.fetched_root(clip.package)) in message


def test_clip_of_other_bytes_is_refused(tmp_path, monkeypatch):
    clip = _fake(tmp_path, monkeypatch, b"not the clip")
    with pytest.raises(real_clips.ClipMismatch, match="sha256"):
        real_clips.locate(clip)
    import hashlib

    good = dataclasses.replace(clip, sha256=hashlib.sha256(b"not the clip").hexdigest())
    assert real_clips.locate(good) == [real_clips.fetched_root(clip.package) / clip.member]


def test_real_benchmark_smoke_run(tmp_path):
    for name in ("vtest", "visp_cube"):
        try:
            real_clips.locate(real_clips.CLIPS[name])
        except real_clips.ClipMissing as exc:
            pytest.skip(f"real clips not installed: {exc}")
    results = tmp_path / "odometry-real.json"
    run = subprocess.run([sys.executable, "benchmarks/bench_odometry.py", "--real", "--smoke", "--threads", "1",
                          "--json", str(results)], cwd=ROOT, env=dict(os.environ), capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    first = run.stdout.splitlines()[0]
    assert "targets for ours:" in run.stdout and "cores" in first and "commit" in first
    assert results.with_suffix(".txt").read_text().strip() == run.stdout.strip()
    data = json.loads(results.read_text())
    assert set(data["clips"]) == {"vtest", "visp_cube"}
    methods = {"ours", "reference", "reference skip-throw"}
    assert {row["method"] for row in data["static"]} == methods == {row["method"] for row in data["reverse"]}
    ours = next(row for row in data["static"] if row["method"] == "ours")
    # 40 frames of a camera on a tripod, every 4th: 10 poses, none of them translated
    assert ours["poses"] == 10 and ours["translated_steps"] == 0 and ours["drift_deg"] < 1.0
    ours = next(row for row in data["reverse"] if row["method"] == "ours")
    assert ours["common_poses"] == 10 and 0.0 <= ours["ate_over_spread"] < 1.0

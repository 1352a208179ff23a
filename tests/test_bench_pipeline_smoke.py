"""CI's smoke runs of the pipeline and objects benchmarks: short renders, one run of every method."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cv2")
pytest.importorskip("ultralytics")

ROOT = Path(__file__).resolve().parents[1]


def _smoke_run(script: str, tmp_path: Path, timeout: float) -> tuple[str, dict]:
    """A benchmark's ``--smoke`` run: its printed table and its JSON. The render goes to its own cache dir;
    SEETREK_CACHE_DIR stays as it is, so the built detector is found."""
    results = tmp_path / f"{script}.json"
    command = [sys.executable, f"benchmarks/{script}.py", "--smoke", "--cache-dir", str(tmp_path / "cache"),
               "--json", str(results)]
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert run.returncode == 0, run.stderr[-3000:]
    return run.stdout, json.loads(results.read_text())


def test_pipeline_benchmark_smoke_run(tmp_path, built_detector):
    printed, data = _smoke_run("bench_pipeline", tmp_path, timeout=900)
    assert "reference / ours paper" in printed
    assert printed.startswith("python benchmarks/bench_pipeline.py --smoke") and "commit" in printed.splitlines()[0]
    assert (tmp_path / "bench_pipeline.txt").read_text().strip() == printed.strip()  # the report beside the JSON
    assert "speed probe before each job" in printed
    assert set(data) >= {"settings", "environment", "video", "results", "floor", "ratios", "agreement", "runs", "total_s"}
    rows = data["results"]
    assert {"reference", "ours paper", "ours fast", "ours paper images"} <= set(rows)  # --smoke runs every method
    for kind in ("decode", "scan", "detector"):
        assert any(name.startswith(kind) for name in rows), kind
    for name, row in rows.items():
        assert row["wall_s"] > 0 and row["peak_rss_mb"] > 0 and row["stages"] is not None, name
        assert len(data["runs"][name]) == 1 and data["runs"][name][0]["probe_ms"] > 0
    reference = rows["reference"]
    assert reference["error"] is None and reference["frames"] == 90 and reference["sampled"] == 23
    assert len(reference["keyframes"]) == 8 and len(reference["keyframe_classes"]) == 8
    assert {"decode", "orb_matching", "essential_pose", "yolo", "selection"} <= set(reference["stages"])
    assert rows["ours paper images"]["frames"] == 90 and len(rows["ours paper images"]["keyframes"]) == 8
    assert len(list((tmp_path / "cache").glob("frames-*/*.jpg"))) == 90  # the walk's frames, as images
    for name in ("ours paper", "ours fast"):
        assert len(rows[name]["keyframes"]) == 8 and rows[name]["outputs"]["keyframes"][0] == 8
        assert {"setup", "analyze", "encode"} <= set(rows[name]["stages"])
        agreement = data["agreement"][name]
        assert agreement["of"] == 8 and 0 <= agreement["matched"] <= 8
    assert set(data["floor"]) == {"paper", "fast"}
    assert all(value is not None and value > 0 for value in data["ratios"].values())
    assert len(list((tmp_path / "cache").glob("walk-*/video.mp4"))) == 1
    machine = data["environment"]["machine"]  # every result names the CPU and the kernels chosen for it
    assert machine["cpu"]["model"] and machine["cpu"]["cores"] >= 1 and machine["kernels_requested"] == "auto"
    kernels = data["environment"]["job_kernels"]
    assert "reference" not in kernels and kernels["ours paper"]["matcher_dtype"] in ("float32", "bfloat16")


def test_selection_benchmark_smoke_run(tmp_path, built_detector):
    printed, data = _smoke_run("bench_selection", tmp_path, timeout=300)
    assert "the two rules on the same detections" in printed
    assert len(data["frames"]) == 23 and data["frames"][:2] == [0, 4]
    rows = {(row["size"], row["interval"]): row for row in data["rows"]}
    assert set(rows) == {(640, 4), (640, 8), (320, 4), (320, 8)}
    for rule in ("ours", "authors"):
        base = rows[640, 4][rule]
        assert base["keyframes"] == data["base"][rule] and len(base["keyframes"]) == 8
        # the authors' rule can pick its richest frame twice: then fewer distinct frames match
        assert base["agreement_pm4"]["matched"] == base["agreement_pm4"]["reference_distinct"]
        assert base["classes_jaccard"] == 1.0
        assert all(frame % 8 == 0 for frame in rows[320, 8][rule]["keyframes"])
        assert {"agreement_pm4", "agreement_pm8"} <= set(rows[320, 8][rule])
    assert rows[640, 4]["class_sets_equal_to_base"] == 1.0
    assert data["authors_against_ours_at_base"]["agreement_pm4"]["of"] == 8


def _bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_pipeline
    finally:
        sys.path.pop(0)
    return bench_pipeline


def test_authors_selection_keeps_their_quirks():
    select = _bench().authors_selection
    # frame 32 has the most detections; its own segment scores it against the whole pool and takes it again
    counts = [(4 * i, ["cup"] if i % 2 else ["chair", "tv"]) for i in range(10)]
    counts[8] = (32, ["person"] * 4)
    assert select(counts, 30.0, 36, num_segments=3) == [0, 32, 32]
    # frames past max_frame are left out (their call site passes the number of detected frames); on equal
    # scores the earliest frame wins, here the richest one again
    assert select(counts, 30.0, 20, num_segments=3) == [0, 0, 12]
    # fewer frames in range than keyframes: evenly spaced over every detected frame, as np.linspace(dtype=int)
    assert select(counts, 30.0, 4, num_segments=4) == [0, 12, 24, 36]


def test_keyframe_agreement_matches_one_to_one():
    found = _bench().keyframe_agreement([0, 8, 50], [["tv"], [], ["cup", "tv"]], [4, 4, 52],
                                        [["tv", "cup"], ["tv", "cup"], ["cup"]], tolerance=4)
    assert found["matched"] == 2 and found["reference_distinct"] == 2
    assert [(pair["ours"], pair["reference"]) for pair in found["pairs"]] == [(0, 4), (50, 52)]
    assert found["mean_jaccard"] == 0.5


def test_objects_benchmark_smoke_run(tmp_path, built_detector):
    """bench_objects.py --smoke: one short scene, scored against its truth in every mode, with the wall times."""
    printed, data = _smoke_run("bench_objects", tmp_path, timeout=600)
    assert "issue 21 targets" in printed and "localisation" in printed
    assert json.dumps(data)  # the results are plain JSON
    assert len(list((tmp_path / "cache").glob("objects-*/video.mp4"))) == 1

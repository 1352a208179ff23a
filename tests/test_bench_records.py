"""Where benchmark results go: files named by the CPU kind they ran on, and a partial run never replaces a full one."""

import sys
from pathlib import Path

import pytest

pytest.importorskip("evo")
pytest.importorskip("cv2")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_odometry  # noqa: E402
import bench_pipeline  # noqa: E402
from run_record import cpu_kind  # noqa: E402

from seetrek_torch.runtime.cpu import cpu_info  # noqa: E402


def test_cpu_kind_tells_apart_cpus_of_one_name():
    # under KVM both AMD EPYCs of these machines are "AMD EPYC": only the vector unit differs
    assert cpu_kind({"model": "AMD EPYC", "flags": ["avx2", "fma"]}) == "amd-epyc-avx2"
    assert cpu_kind({"model": "AMD EPYC", "flags": ["avx2", "fma", "avx512f", "avx512_bf16"]}) == "amd-epyc-avx512"
    assert cpu_kind({"model": "Intel(R) Xeon(R) Platinum 8480+", "flags": ["avx2", "avx512f", "amx_tile"]}) \
        == "intel-xeon-platinum-amx"
    assert cpu_kind({"model": "AMD EPYC 7763 64-Core Processor", "flags": []}) == "amd-epyc"


def test_pipeline_results_are_named_by_cpu_and_kernels():
    kind = cpu_kind(cpu_info().to_dict())
    assert bench_pipeline.parse_args([]).json.name == f"pipeline-{kind}.json"
    assert bench_pipeline.parse_args(["--kernels", "avx2"]).json.name == f"pipeline-{kind}-kernels-avx2.json"


def test_partial_odometry_runs_go_to_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SEETREK_CACHE_DIR", str(tmp_path))
    assert bench_odometry.parse_args([]).json == bench_odometry.DEFAULT_JSON
    assert bench_odometry.parse_args(["--real", "--jitter", "2"]).json == bench_odometry.DEFAULT_REAL_JSON
    for argv in (["--sequences", "smooth"], ["--methods", "ours"], ["--frames", "60"], ["--no-reference"],
                 ["--real", "--clips", "box"], ["--real", "--frames", "60"], ["--real", "--no-reference"]):
        assert bench_odometry.parse_args(argv).json.parent == tmp_path / "bench", argv
    assert bench_odometry.parse_args(["--sequences", "smooth", "--json", "x.json"]).json == Path("x.json")

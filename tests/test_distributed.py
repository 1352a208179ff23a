"""seetrek_torch.distributed: manifests, the local and Ray engines, records, resuming, the batch CLI."""

import ipaddress
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from seetrek_torch import ConfigError, InputError, SeeTrek, VideoAnalysis
from seetrek_torch.cli import main
from seetrek_torch.distributed import preprocess, read_manifest, read_records, start_local_ray
from seetrek_torch.testing import write_video

INTRINSICS = [140.0, 140.0, 80.0, 60.0]


def analysis_content(analysis: dict) -> dict:
    """A VideoAnalysis dict without its stage timings, which differ from run to run."""
    return {key: value for key, value in analysis.items() if key != "timings"}


def without_timing(records: dict) -> dict:
    """Records without the seconds they took."""
    return {key: {k: analysis_content(v) if k == "analysis" else v for k, v in record.items() if k != "seconds"}
            for key, record in records.items()}


@pytest.fixture(scope="module")
def manifest(room_frames, corrupt_video, tmp_path_factory) -> Path:
    """Two 1-second clips (one with its own intrinsics, one with bounds) and a corrupt file, as JSONL."""
    folder = tmp_path_factory.mktemp("dataset")
    write_video(room_frames[:30], folder / "a.mp4")
    write_video(room_frames[30:], folder / "b.mp4")
    path = folder / "manifest.jsonl"
    entries = [{"video": "a.mp4", "intrinsics": INTRINSICS}, {"video": "b.mp4", "bounds": [0.2, 0.9], "id": "b"},
               {"video": str(corrupt_video)}]
    path.write_text("".join(json.dumps(entry) + "\n" for entry in entries))
    return path


@pytest.fixture(scope="module")
def local_run(built_detector, manifest, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local")
    summary = preprocess(manifest, out, workers=2, images=True, keyframes=4)
    assert (summary.total, summary.done_before, summary.ok, len(summary.failed)) == (3, 0, 2, 1)
    return out


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    start_local_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def socket_addresses(processes) -> set[str]:
    """The local and remote addresses of every inet socket of ``processes`` (psutil), IPv4-mapped ones unmapped."""
    import psutil

    found = set()
    for process in processes:
        try:
            connections = process.net_connections(kind="inet")
        except psutil.NoSuchProcess:
            continue
        for connection in connections:
            for end in (connection.laddr, connection.raddr):
                if end:
                    ip = ipaddress.ip_address(end.ip)
                    found.add(str(getattr(ip, "ipv4_mapped", None) or ip))
    return found


def ray_addresses(ray) -> dict[str, set[str]]:
    """Every address the running Ray reports for itself (the driver's and a worker's view), and the addresses of
    every socket this process and its descendants (GCS, raylet, agents, workers) hold."""
    import psutil

    @ray.remote
    def worker_view() -> list[str]:
        return [ray.util.get_node_ip_address(), ray._private.services.get_node_ip_address()]

    found = {"nodes": {node["NodeManagerAddress"] for node in ray.nodes()},
             "node_ip": {ray.util.get_node_ip_address(), ray._private.services.get_node_ip_address()},
             "gcs": {ray.get_runtime_context().gcs_address.rsplit(":", 1)[0]},
             "worker": set(ray.get(worker_view.remote()))}
    me = psutil.Process()
    found["sockets"] = socket_addresses([me, *me.children(recursive=True)])
    return found


def test_ray_runs_on_loopback_only(ray_session):
    found = ray_addresses(ray_session)
    assert all(found.values()), found
    assert {name: addresses - {"127.0.0.1"} for name, addresses in found.items()} == dict.fromkeys(found, set()), found


def test_the_ray_engine_starts_ray_on_loopback_itself(built_detector, corrupt_video, tmp_path):
    """preprocess(engine="ray") with no session and no address starts its own Ray, on loopback, in a process
    without the variable conftest sets: the engine sets it itself."""
    script = tmp_path / "engine.py"
    script.write_text(f"""
import json
from seetrek_torch import distributed
from seetrek_torch.distributed import ray_session

seen = {{}}
start = ray_session.start_local_ray

def observed(**options):
    start(**options)
    import ray
    seen["nodes"] = sorted(node["NodeManagerAddress"] for node in ray.nodes())
    seen["gcs"] = ray.get_runtime_context().gcs_address.rsplit(":", 1)[0]

ray_session.start_local_ray = observed  # where the engine looks it up
if __name__ == "__main__":
    summary = distributed.preprocess([{str(corrupt_video)!r}], {str(tmp_path / "out")!r}, engine="ray", keyframes=4)
    print(json.dumps({{**seen, "failed": len(summary.failed)}}))
""")
    env = {key: value for key, value in os.environ.items()
           if key not in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_ADDRESS")}
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, env=env)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.splitlines()[-1]) == {"nodes": ["127.0.0.1"], "gcs": "127.0.0.1", "failed": 1}


def test_records_hold_lossless_analyses_and_images(local_run, manifest, corrupt_video):
    records = read_records(local_run)
    assert set(records) == {"a.mp4", "b", str(corrupt_video)}
    bad = records[str(corrupt_video)]
    assert bad["status"] == "error" and bad["error"].startswith("VideoReadError: ") and "corrupt.mp4" in bad["error"]
    analysis = VideoAnalysis.from_dict(records["a.mp4"]["analysis"])
    assert len(analysis) == 8 and analysis.num_frames == 30
    assert torch.allclose(analysis.intrinsics[0, 0], torch.tensor(INTRINSICS[0], dtype=torch.float64))
    # the module's own analysis in this process, with the item's intrinsics
    direct = SeeTrek(intrinsics=INTRINSICS).analyze(manifest.parent / "a.mp4")
    assert analysis_content(direct.to_dict()) == analysis_content(records["a.mp4"]["analysis"])
    # K keyframes (inside the bounds for b) + BEV + 3D, relative to the output folder
    for key in ("a.mp4", "b"):
        names = [Path(image).name for image in records[key]["images"]]
        assert [n[:9] for n in names[:4]] == ["keyframe_"] * 4 and names[4:] == ["bev.png", "trajectory_3d.png"]
        assert all((local_run / image).stat().st_size > 0 for image in records[key]["images"])
    numbers = [int(Path(image).stem[-6:]) for image in records["b"]["images"][:4]]
    assert all(0.2 * 30 <= n <= 0.9 * 30 for n in numbers)
    summary = json.loads((local_run / "summary.json").read_text())
    assert summary["ok"] == 2 and len(summary["failed"]) == 1


def test_rerun_skips_done_items_and_retries_errors_on_request(local_run, manifest):
    before = (local_run / "records.jsonl").read_bytes()
    again = preprocess(manifest, local_run, workers=2, images=True, keyframes=4)
    assert (again.done_before, again.processed) == (3, 0)
    assert (local_run / "records.jsonl").read_bytes() == before
    retried = preprocess(manifest, local_run, images=True, keyframes=4, retry_errors=True)
    assert (retried.done_before, retried.processed, retried.ok) == (2, 1, 0)
    assert len((local_run / "records.jsonl").read_text().splitlines()) == 4  # the failed item twice
    assert len(read_records(local_run)) == 3


def test_ray_engine_equals_the_local_engine(ray_session, local_run, manifest, tmp_path):
    summary = preprocess(manifest, tmp_path, engine="ray", workers=2, images=True, keyframes=4)
    assert (summary.ok, len(summary.failed), summary.engine) == (2, 1, "ray")
    local, remote = read_records(local_run), read_records(tmp_path)
    assert without_timing(remote) == without_timing(local)
    for record in local.values():
        for image in record.get("images", []):
            assert (tmp_path / image).read_bytes() == (local_run / image).read_bytes()
    assert preprocess(manifest, tmp_path, engine="ray", workers=1, keyframes=4).processed == 0


def test_ray_engine_with_one_worker_and_parquet(ray_session, local_run, manifest, tmp_path):
    summary = preprocess(manifest, tmp_path, engine="ray", workers=1, format="parquet", keyframes=4)
    assert (summary.ok, len(summary.failed)) == (2, 1)
    assert [p.name.startswith("part-") for p in (tmp_path / "records").iterdir()] == [True]
    parquet = without_timing(read_records(tmp_path))
    jsonl = without_timing(read_records(local_run))
    assert {k: {f: v for f, v in r.items() if f != "images"} for k, r in jsonl.items()} == parquet


def test_torn_last_line_is_cut_off_on_resume(built_detector, manifest, local_run, tmp_path):
    first, second = (local_run / "records.jsonl").read_bytes().splitlines(keepends=True)[:2]
    (tmp_path / "records.jsonl").write_bytes(first + second[: len(second) // 2])  # a run killed mid-line
    summary = preprocess(manifest, tmp_path, keyframes=4)
    assert (summary.done_before, summary.processed) == (1, 2)
    records = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert len(records) == 3 and len(read_records(tmp_path)) == 3


def test_records_are_read_without_their_analyses(local_run, tmp_path):
    records = read_records(local_run)
    headers = read_records(local_run, analyses=False)
    assert headers == {key: {k: v for k, v in r.items() if k != "analysis"} for key, r in records.items()}
    # a record as earlier versions wrote it, the analysis before the fields that follow it, reads the same
    earlier = {key: records["a.mp4"][key] for key in ("video", "status", "analysis", "images", "seconds")}
    (tmp_path / "records.jsonl").write_text(json.dumps(earlier) + "\n")
    assert read_records(tmp_path, analyses=False) == {"a.mp4": headers["a.mp4"]}


def test_lost_items_are_retried_by_default(built_detector, manifest, local_run, corrupt_video, tmp_path):
    """An item lost with its worker is not final, whether recorded as "lost" or, by earlier versions, as a
    WorkerLost error: a plain rerun processes it again, and leaves the video's own errors alone."""
    records = read_records(local_run)
    lines = [{"video": "a.mp4", "status": "lost", "error": "WorkerLost: its worker process died (exit code -9) "
              "(tried 3 times)", "seconds": 0.0},
             {"video": "b.mp4", "id": "b", "status": "error", "error": "WorkerLost: its worker process died "
              "(exit code -9)", "seconds": 0.0},
             records[str(corrupt_video)]]
    (tmp_path / "records.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    summary = preprocess(manifest, tmp_path, workers=2, images=True, keyframes=4)  # as local_run: 1 thread each
    assert (summary.done_before, summary.processed, summary.ok) == (1, 2, 2)
    assert without_timing(read_records(tmp_path)) == without_timing(records)


def test_an_actor_larger_than_every_node_is_refused(ray_session, manifest, tmp_path):
    with pytest.raises(ConfigError, match="threads=3: each Ray actor reserves that many CPUs on one node"):
        preprocess(manifest, tmp_path, engine="ray", workers=1, threads=3, keyframes=4)


def test_manifest_forms_and_errors(tmp_path):
    (tmp_path / "list.txt").write_text("# scans\nx.mp4\n\n/data/y.mp4\n")
    items = read_manifest(tmp_path / "list.txt")
    assert [i["key"] for i in items] == ["x.mp4", "/data/y.mp4"]
    assert items[0]["path"] == str(tmp_path / "x.mp4") and items[1]["path"] == "/data/y.mp4"
    assert [i["key"] for i in read_manifest(["x.mp4", {"video": "x.mp4", "id": "x2", "extra": 1}])] == ["x.mp4", "x2"]
    for text, message in (('{"video": "a.mp4"}\n{"video": "a.mp4"}\n', "listed twice"),
                          ('{"video": "a.mp4"\n', "line 1: invalid JSON"),
                          ('{"path": "a.mp4"}\n', "'video'"),
                          ('{"video": "a.mp4", "id": 3}\n', "'id' must be a string")):
        (tmp_path / "m.jsonl").write_text(text)
        with pytest.raises(InputError, match=message):
            read_manifest(tmp_path / "m.jsonl")
    with pytest.raises(InputError, match="cannot be read"):
        read_manifest(tmp_path / "missing.jsonl")


def test_bad_options_fail_before_any_work(manifest, tmp_path):
    for options in ({"engine": "spark"}, {"workers": 0}, {"format": "csv"}, {"threads": 1.5}, {"keyframes": 0}):
        with pytest.raises(ConfigError):
            preprocess(manifest, tmp_path, **options)
    assert not (tmp_path / "records.jsonl").exists()


def test_a_script_without_a_main_guard_gets_a_clear_error(built_detector, manifest, tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text("from seetrek_torch.distributed import preprocess\n"
                      f"preprocess({str(manifest)!r}, {str(tmp_path / 'out')!r}, workers=1, keyframes=4)\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 1
    assert "a worker process died while starting" in run.stderr and "if __name__ ==" in run.stderr


def test_batch_command(built_detector, manifest, tmp_path, capsys):
    code = main(["batch", str(manifest), "--out", str(tmp_path), "--keyframes", "4", "--format", "parquet"])
    captured = capsys.readouterr()
    assert code == 1  # the corrupt file
    assert "2 ok, 1 failed" in captured.out and "failed: " in captured.err and "corrupt.mp4" in captured.err
    assert "per worker: worker 1 3 (" in captured.out
    progress = [line for line in captured.err.splitlines() if line.startswith("seetrek batch: ") and " done, " in line]
    assert progress[0].startswith("seetrek batch: 1/3 done, ") and " videos/s, ETA " in progress[0]
    assert progress[-1].startswith("seetrek batch: 3/3 done, 1 failed, 0 lost, ")
    assert main(["batch", str(manifest), "--out", str(tmp_path), "--keyframes", "4", "--format", "parquet"]) == 0
    assert "0 video(s) processed" in capsys.readouterr().out
    assert main(["batch", str(manifest), "--out", str(tmp_path), "--engine", "local", "--workers", "0"]) == 2


def test_start_local_ray_refuses_an_address_of_its_own():
    from seetrek_torch.distributed import start_local_ray

    for option in ({"address": "auto"}, {"_node_ip_address": "10.0.0.1"}):
        with pytest.raises(ConfigError, match="cannot be given"):
            start_local_ray(**option)

"""The Ray engine on a real two-node cluster on this machine: a node dies mid-run, the driver is killed mid-run.

The nodes are ``ray start`` processes (seetrek_torch.distributed.LocalRayCluster), one CPU each, every address
127.0.0.1; the drivers are ``seetrek batch`` processes, as a user runs them, joined through ``--ray-address``.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from seetrek_torch.distributed import LocalRayCluster, preprocess, read_records
from seetrek_torch.testing import write_video

from test_distributed import socket_addresses, without_timing

pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")

ROOT = Path(__file__).resolve().parents[1]
VIDEOS = 7
# the head's GCS declares a silent node dead after 3 missed checks 0.5 s apart (Ray's default: 5 x 3 s)
FAST_NODE_DEATH = {"RAY_health_check_period_ms": "500", "RAY_health_check_timeout_ms": "1000",
                   "RAY_health_check_failure_threshold": "3"}


def processes_of(cluster: LocalRayCluster) -> list:
    """Every process of the cluster's nodes now."""
    found = []
    for node in cluster.nodes:
        try:
            root = psutil.Process(node.pid)
            found += [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            pass
    return found


@pytest.fixture(scope="module")
def cluster():
    """Two nodes of one CPU each; every process they had while it ran (sampled every 0.2 s) is gone at the end."""
    seen, stop = set(), threading.Event()

    def sample() -> None:
        while not stop.wait(0.2):
            seen.update(processes_of(started))

    with LocalRayCluster((1, 1), env=FAST_NODE_DEATH) as started:
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            yield started
        finally:
            stop.set()
            sampler.join()
            seen.update(processes_of(started))
    assert not [p for p in seen if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


@pytest.fixture(scope="module")
def videos(room_frames, tmp_path_factory) -> Path:
    """A manifest of seven 1-second clips."""
    folder = tmp_path_factory.mktemp("cluster_videos")
    for n in range(VIDEOS):
        clip = room_frames[n * 5:n * 5 + 30]
        write_video(clip.flip(0) if n % 2 else clip, folder / f"clip{n}.mp4")
    manifest = folder / "manifest.txt"
    manifest.write_text("".join(f"clip{n}.mp4\n" for n in range(VIDEOS)))
    return manifest


@pytest.fixture(scope="module")
def local_records(built_detector, videos, tmp_path_factory) -> dict:
    """The local engine's records of the same clips."""
    out = tmp_path_factory.mktemp("local_engine")
    assert preprocess(videos, out, threads=1, keyframes=4).ok == VIDEOS
    return read_records(out)


def ray_batch(cluster: LocalRayCluster, manifest: Path, out: Path) -> subprocess.Popen:
    """``seetrek batch`` on the cluster with 2 actors of 1 CPU, in a process group of its own, its stdout and
    stderr to files beside ``out``."""
    log = out.parent / f"{out.name}-{time.monotonic_ns()}"
    with open(f"{log}.out", "w") as stdout, open(f"{log}.err", "w") as stderr:
        run = subprocess.Popen([sys.executable, "-m", "seetrek_torch.cli", "batch", str(manifest), "--out", str(out),
                                "--keyframes", "4", "--threads", "1", "--engine", "ray", "--workers", "2",
                                "--ray-address", cluster.address], cwd=ROOT, start_new_session=True,
                               stdout=stdout, stderr=stderr)
    run.logs = (Path(stdout.name), Path(stderr.name))
    return run


def kill(run: subprocess.Popen) -> None:
    """SIGKILL to the process group of ``run``: the driver and every process it started."""
    try:
        os.killpg(run.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    run.wait()


def finish(run: subprocess.Popen, timeout: float = 240) -> tuple[str, str]:
    """Wait for ``run`` (killed if it takes too long); its exit code checked, its stdout and stderr."""
    try:
        run.wait(timeout=timeout)
    finally:
        kill(run)
    stdout, stderr = run.logs[0].read_text(), run.logs[1].read_text()
    assert run.returncode == 0, stderr[-3000:]
    return stdout, stderr


def wait_until(condition, run: subprocess.Popen, what: str, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert run.poll() is None, f"the run ended before {what}"
        assert time.monotonic() < deadline, f"not {what} after {timeout} s"
        time.sleep(0.05)


def busy_on(cluster: LocalRayCluster, index: int) -> bool:
    """Whether an actor of node ``index`` is running a video (Ray titles its process ``ray::<class>.<method>``)."""
    for process in psutil.Process(cluster.nodes[index].pid).children(recursive=True):
        try:
            if "_RayWorker.process" in " ".join(process.cmdline()):
                return True
        except psutil.Error:
            pass
    return False


def one_record_each(out: Path) -> list[dict]:
    lines = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert sorted(r["video"] for r in lines) == [f"clip{n}.mp4" for n in range(VIDEOS)]
    return lines


def assert_progress(stderr: str) -> None:
    """``seetrek batch`` showed done / failed / lost, the rate and the ETA as it went."""
    lines = [line for line in stderr.splitlines() if line.startswith("seetrek batch: ") and " done, " in line]
    assert lines and lines[-1].startswith(f"seetrek batch: {VIDEOS}/{VIDEOS} done, 0 failed, 0 lost, ")
    assert all(" videos/s, ETA " in line for line in lines)


def test_the_nodes_are_two_and_on_loopback_only(cluster):
    processes = processes_of(cluster)
    assert sum(p.name() == "raylet" for p in processes) == 2
    found = socket_addresses(processes)
    assert found and found <= {"127.0.0.1"}, found


def test_the_driver_is_killed_mid_run_then_rerun(cluster, videos, local_records, tmp_path):
    """SIGKILL to the driver's process group: the records so far stay whole, the rerun does only the rest."""
    out = tmp_path / "out"
    run = ray_batch(cluster, videos, out)
    try:
        wait_until(lambda: len(read_records(out, analyses=False)) >= 2, run, "2 records")
    finally:
        kill(run)
    recorded = read_records(out)
    assert 2 <= len(recorded) < VIDEOS and all(r["status"] == "ok" for r in recorded.values())
    stdout, stderr = finish(ray_batch(cluster, videos, out))
    assert_progress(stderr)
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["done_before"], summary["ok"], summary["lost"]) == (len(recorded), VIDEOS - len(recorded), {})
    assert sum(summary["by_worker"].values()) == summary["ok"] and "per node: node " in stdout, stdout
    one_record_each(out)
    assert without_timing(read_records(out)) == without_timing(local_records)


def test_a_node_dies_mid_run(cluster, videos, local_records, tmp_path):
    """The second node is killed while its actor runs a video: that video is done again by the head's actor in
    the same run, and every clip ends with exactly one ok record, equal to the local engine's."""
    out = tmp_path / "out"
    run = ray_batch(cluster, videos, out)
    try:
        wait_until(lambda: busy_on(cluster, 1), run, "an actor of the second node was at work")
        cluster.remove_node(1)  # the last test of the module: the node stays gone
        stdout, stderr = finish(run)
    finally:
        kill(run)
    assert_progress(stderr)
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["ok"], summary["failed"], summary["lost"]) == (VIDEOS, {}, {}), summary
    assert summary["retried"] == 1, summary  # the clip the lost node's actor held
    assert all(r["status"] == "ok" for r in one_record_each(out))
    assert without_timing(read_records(out)) == without_timing(local_records)
    print(f"\nnode lost: {summary['retried']} video(s) retried, {summary['seconds']} s, per node "
          f"{summary['by_worker']}")

"""A bad-input corpus made here, in batch mode and directly; the decode watchdog; faults (SIGKILL) mid-write."""

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import av
import pytest
import torch
import torch.nn.functional as F

from seetrek_torch import SeeTrek, SeeTrekCollator, VideoAnalysis, VideoReadError
from seetrek_torch.distributed import preprocess, read_records
from seetrek_torch.geometry.intrinsics import default_intrinsics
from seetrek_torch.testing import pan_path, render_room, smooth_path, static_path, write_video
from seetrek_torch.video import DECODE_TIMEOUT_ENV, open_video, stalled_decoders
from seetrek_torch.video.pyav_reader import PyAVVideo

ROOT = Path(__file__).resolve().parents[1]
SIZE = (120, 160)
TIME_BOUND = 60.0  # seconds per video on 2 busy cores; each case takes a few
SEETREK_ERRORS = ("SeeTrekError", "InputError", "VideoReadError", "DetectorError", "ConfigError")

# case -> expected outcome: "ok", or the SeeTrekError subclass and a phrase of its message
EXPECTED = {
    "zero_byte": ("VideoReadError", "empty (0 bytes)"),
    "random_bytes": ("VideoReadError", "cannot be read"),
    "truncated_moov_lost": ("VideoReadError", "cannot be read"),
    "truncated_mid_stream": "ok",
    "over_reported_count": "ok",
    "av1": "ok",
    "variable_frame_rate": "ok",
    "one_frame": "ok",
    "two_frames": "ok",
    "fewer_sampled_than_k": "ok",
    "all_black": "ok",
    "static_camera": "ok",
    "pure_rotation_pan": "ok",
    "hard_cut": "ok",
    "4k": "ok",
    "odd_size_641x479": "ok",
    "grey": "ok",
    "zero_focal": ("InputError", "focal lengths must be positive"),
    "negative_focal": ("InputError", "focal lengths must be positive"),
    "bounds_outside": ("InputError", "hold no sampled frame"),
}


def remux_faststart(source: Path, target: Path) -> None:
    """The same stream with the index (moov) in front, as web downloads have it."""
    with av.open(str(source)) as original, av.open(str(target), "w", options={"movflags": "faststart"}) as copy:
        stream = copy.add_stream_from_template(original.streams.video[0])
        for packet in original.demux(original.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                copy.mux(packet)


def variable_rate_times(count: int) -> torch.Tensor:
    """(count,) seconds of frames 50 ms and 20 ms apart in alternating runs of ten (a phone's variable frame rate)."""
    steps = torch.tensor([0.02 if (number // 10) % 2 else 0.05 for number in range(count - 1)], dtype=torch.float64)
    return torch.cat([torch.zeros(1, dtype=torch.float64), steps.cumsum(0)])


def over_report_duration(source: Path, target: Path) -> None:
    """An MKV whose header states ten times its real duration (so ten times its frame count)."""
    data = bytearray(source.read_bytes())
    at = data.find(b"\x44\x89\x88")  # EBML Duration element, an 8-byte float
    (duration,) = struct.unpack(">d", data[at + 3:at + 11])
    data[at + 3:at + 11] = struct.pack(">d", duration * 10)
    target.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def corpus(room_frames, tmp_path_factory) -> dict:
    """case -> manifest entry; 160x120 and 1-2 s unless the case is about size."""
    folder = tmp_path_factory.mktemp("corpus")
    intrinsics = default_intrinsics(*SIZE).float()
    walk = room_frames
    other = render_room(*(t[700:730] for t in smooth_path(900)), intrinsics, SIZE, chunk_size=16)
    pan = render_room(*pan_path(45, sweep_degrees=60), intrinsics, SIZE, chunk_size=16)
    static = render_room(*static_path(1), intrinsics, SIZE).expand(45, -1, -1, -1).contiguous()

    def video(name: str, frames: torch.Tensor, **options) -> str:
        write_video(frames, folder / name, **options)
        return str(folder / name)

    (folder / "zero.mp4").write_bytes(b"")
    noise = torch.randint(0, 256, (65536,), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    (folder / "random.mp4").write_bytes(noise.numpy().tobytes())
    full = Path(video("walk.mp4", walk))
    (folder / "moov_lost.mp4").write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    remux_faststart(full, folder / "faststart.mp4")
    data = (folder / "faststart.mp4").read_bytes()
    (folder / "cut_mid_stream.mp4").write_bytes(data[: len(data) // 2])
    over_report_duration(Path(video("walk.mkv", walk)), folder / "over_reported.mkv")
    write_video(walk, folder / "vfr.mp4", times=variable_rate_times(len(walk)))
    big = F.interpolate(walk[:6].float(), size=(2160, 3840), mode="bilinear").round().byte()
    odd = F.interpolate(walk[:20].float(), size=(479, 641), mode="bilinear").round().byte()
    videos = {
        "zero_byte": str(folder / "zero.mp4"),
        "random_bytes": str(folder / "random.mp4"),
        "truncated_moov_lost": str(folder / "moov_lost.mp4"),
        "truncated_mid_stream": str(folder / "cut_mid_stream.mp4"),
        "over_reported_count": str(folder / "over_reported.mkv"),
        "av1": video("av1.mkv", walk, codec="libsvtav1", crf=35),
        "variable_frame_rate": str(folder / "vfr.mp4"),
        "one_frame": video("one.mp4", walk[:1]),
        "two_frames": video("two.mp4", walk[:2]),
        "fewer_sampled_than_k": video("twenty.mp4", walk[:20]),
        "all_black": video("black.mp4", torch.zeros_like(walk[:45])),
        "static_camera": video("static.mp4", static),
        "pure_rotation_pan": video("pan.mp4", pan),
        "hard_cut": video("cut.mp4", torch.cat([walk[:30], other])),
        "4k": video("4k.mp4", big),
        "odd_size_641x479": video("odd.mp4", odd, pix_fmt="yuv444p"),
        "grey": video("grey.mp4", walk, pix_fmt="gray"),
    }
    entries = {case: {"video": path, "id": case} for case, path in videos.items()}
    entries["zero_focal"] = {"video": str(full), "id": "zero_focal", "intrinsics": [0.0, 140.0, 80.0, 60.0]}
    entries["negative_focal"] = {"video": str(full), "id": "negative_focal", "intrinsics": [[-140, 0, 80], [0, 140, 60],
                                                                                              [0, 0, 1]]}
    entries["bounds_outside"] = {"video": str(full), "id": "bounds_outside", "bounds": [100.0, 200.0]}
    assert set(entries) == set(EXPECTED)
    return entries


@pytest.fixture(scope="module")
def corpus_run(built_detector, corpus, tmp_path_factory) -> tuple[dict, float]:
    """The whole corpus in one batch, with images: the records and the run's wall time."""
    out = tmp_path_factory.mktemp("corpus_run")
    start = time.perf_counter()
    summary = preprocess(list(corpus.values()), out, workers=2, images=True)
    seconds = time.perf_counter() - start
    records = read_records(out)
    assert summary.total == len(corpus) == len(records) == summary.processed
    print("\ncase | outcome | seconds")
    for case in corpus:
        r = records[case]
        print(f"{case} | {r['status']}{': ' + r['error'] if 'error' in r else ''} | {r['seconds']}")
    return records, seconds


@pytest.mark.parametrize("case", list(EXPECTED))
def test_corpus_case_in_batch_mode(corpus_run, case):
    records, _ = corpus_run
    record = records[case]
    assert record["seconds"] < TIME_BOUND
    expected = EXPECTED[case]
    if expected != "ok":
        kind, phrase = expected
        assert record["status"] == "error" and record["error"].startswith(kind + ": ") and phrase in record["error"]
        return
    assert record["status"] == "ok", record.get("error")
    analysis = VideoAnalysis.from_dict(record["analysis"])  # json has no NaN: the driver writes allow_nan=False
    assert torch.isfinite(analysis.positions).all() and torch.isfinite(analysis.rotations).all()
    assert len(record["images"]) == min(8, len(analysis)) + 2
    assert analysis.frame_indices.tolist() == list(range(0, analysis.num_frames, 4))


def test_corpus_details(corpus_run):
    records, seconds = corpus_run
    analysis = {case: VideoAnalysis.from_dict(r["analysis"]) for case, r in records.items() if r["status"] == "ok"}
    assert 0 < analysis["truncated_mid_stream"].num_frames < 60  # the decoded count, not the header's 60
    assert analysis["over_reported_count"].num_frames == 60  # not the 600 its header implies
    assert analysis["4k"].size == (2160, 3840) and analysis["odd_size_641x479"].size == (479, 641)
    assert analysis["variable_frame_rate"].num_frames == 60
    vfr = analysis["variable_frame_rate"]
    assert torch.allclose(vfr.frame_times, variable_rate_times(60)[vfr.frame_indices], atol=1e-3)
    assert not analysis["all_black"].step_ok[1:].any()  # nothing to track: every pose held
    assert analysis["static_camera"].positions.abs().max() < 1e-6
    assert analysis["pure_rotation_pan"].positions.abs().max() < 1e-6  # rotation only: the centre holds
    assert "falling back to uniform" in " ".join(records["fewer_sampled_than_k"]["warnings"])
    assert seconds < TIME_BOUND * 3


def test_one_sampled_frame_directly(built_detector, corpus):
    """The reproducer: SeeTrek on a one-frame video."""
    with pytest.warns(UserWarning, match="falling back to uniform"):
        result = SeeTrek()(corpus["one_frame"]["video"])
    assert result.keyframes.shape[0] == 1 and len(result.images()) == 3


def test_more_keyframes_than_frames(built_detector, corpus):
    with pytest.warns(UserWarning, match="falling back to uniform"):
        result = SeeTrek(keyframes=100, interval=1)(corpus["fewer_sampled_than_k"]["video"])
    assert result.keyframe_indices.tolist() == list(range(20))


# --------------------------------------------------------------------------- the decode watchdog


@pytest.fixture
def stalling_decoder(monkeypatch):
    """PyAV decoding of files named ``stall*`` stops for good after 5 frames; released at teardown."""
    release = threading.Event()
    decode = PyAVVideo._decode

    def stalling(self, container, *args):
        for number, frame in enumerate(decode(self, container, *args)):
            if number == 5 and Path(self._path).name.startswith("stall"):
                release.wait()
            yield frame

    monkeypatch.setattr(PyAVVideo, "_decode", stalling)
    # 3 s, not less: on a loaded machine a healthy worker's first frame (decoder open, detector session)
    # can take over a second, and the healthy video must not be abandoned with the stalled one
    monkeypatch.setenv(DECODE_TIMEOUT_ENV, "3")
    yield
    release.set()


@pytest.fixture(scope="module")
def stall_video(room_frames, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stall") / "stall.mp4"
    write_video(room_frames[:30], path)
    return path


def test_watchdog_abandons_a_stalled_decoder(stalling_decoder, stall_video):
    source = open_video(stall_video)  # the first frame decodes
    start = time.perf_counter()
    with pytest.raises(VideoReadError, match="no progress for 3 s"):
        list(source.iter_sampled(4))
    assert time.perf_counter() - start < 5
    assert stalled_decoders() >= 1
    with pytest.raises(VideoReadError, match="stalled earlier"):
        source.read([0])


def test_watchdog_waits_for_a_slow_consumer(monkeypatch, stall_video):
    monkeypatch.setenv(DECODE_TIMEOUT_ENV, "0.5")
    with open_video(stall_video) as source:
        chunks = []
        for indices, _ in source.iter_sampled(4, chunk_size=2):
            time.sleep(0.7)  # longer than the limit: the decoder waits on us, it has not stalled
            chunks.append(indices)
        assert torch.cat(chunks).tolist() == list(range(0, 30, 4))
        assert source.read([29]).shape == (1, 3, *SIZE)


def test_watchdog_in_the_dataloader_path(built_detector, stalling_decoder, stall_video, walk_video):
    collator = SeeTrekCollator(SeeTrek(keyframes=4), on_error="skip")
    items = [{"video": str(stall_video), "question": "q"}, {"video": str(walk_video), "question": "q"}]
    loader = torch.utils.data.DataLoader(items, batch_size=2, collate_fn=collator, num_workers=1)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (batch,) = list(loader)
    assert time.perf_counter() - start < TIME_BOUND
    assert batch.info.names == ["walk.mp4"] and len(batch) == 1
    (skipped,) = batch.info.skipped
    assert skipped.name == "stall.mp4" and "no progress for 3 s" in skipped.error


# --------------------------------------------------------------------------- faults, in a driver process

DRIVER = """
import json, os, signal, sys, threading
from pathlib import Path
# module level: the fork server imports this file too, so every worker has the fault
{fault}

if __name__ == "__main__":
    from seetrek_torch.distributed import preprocess
    summary = preprocess(json.loads(sys.argv[1]), sys.argv[2], workers=1, cache_dir=sys.argv[3])
    print(json.dumps({{"ok": summary.ok, "failed": summary.failed, "lost": summary.lost, "retried": summary.retried}}))
"""

KILL_IN_CACHE_WRITE = """
import seetrek_torch.runtime.files as atomic_writes  # the cache writes its entries through write_atomically

class KillingOs:
    '''The atomic writer's os: its first rename (an entry written, not yet in place) kills the worker.'''
    def __getattr__(self, name):
        return getattr(os, name)
    def replace(self, source, target):
        mark = Path(os.environ["KILL_MARK"])
        if not mark.exists():
            mark.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        os.replace(source, target)

atomic_writes.os = KillingOs()
"""

KILL_ON_CLIP0 = """
from seetrek_torch.distributed.worker import VideoWorker
process = VideoWorker._process

def killing(self, item):
    # a video that kills its worker every time (a crash in native code, the OOM killer)
    if item["path"].endswith("clip0.mp4"):
        os.kill(os.getpid(), signal.SIGKILL)
    return process(self, item)

VideoWorker._process = killing
"""

STALL = """
from seetrek_torch.video.pyav_reader import PyAVVideo
decode = PyAVVideo._decode

def stalling(self, container, *args):
    for number, frame in enumerate(decode(self, container, *args)):
        if number == 5 and Path(self._path).name.startswith("stall"):
            threading.Event().wait()  # forever
        yield frame

PyAVVideo._decode = stalling
"""


def run_driver(tmp_path: Path, fault: str, videos: list, env: dict, timeout: float = 240) -> dict:
    script = tmp_path / "driver.py"
    script.write_text(DRIVER.format(fault=textwrap.dedent(fault)))
    run = subprocess.run([sys.executable, str(script), json.dumps([str(v) for v in videos]), str(tmp_path / "out"),
                          str(tmp_path / "cache")], capture_output=True, text=True, timeout=timeout,
                         env={**os.environ, **env}, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def assert_cache_entries_whole(folder: Path) -> int:
    """Every entry of an AnalysisCache folder loads; returns their number (temporary files are not entries)."""
    entries = [path for path in folder.glob("*.json") if not path.name.startswith(".")]
    for entry in entries:
        VideoAnalysis.from_dict(json.loads(entry.read_text())["analysis"])
    return len(entries)


@pytest.fixture(scope="module")
def clips(room_frames, tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("clips")
    paths = []
    for number, start in enumerate((0, 20, 40)):
        paths.append(folder / f"clip{number}.mp4")
        write_video(room_frames[start:start + 20], paths[-1])
    return paths


def test_worker_killed_in_a_cache_write(built_detector, clips, tmp_path):
    """The worker dies once, mid-write: its video is tried again by a fresh worker in the same run."""
    mark = tmp_path / "killed"
    result = run_driver(tmp_path, KILL_IN_CACHE_WRITE, clips, {"KILL_MARK": str(mark)})
    assert mark.exists() and (result["ok"], result["failed"], result["lost"], result["retried"]) == (3, {}, {}, 1)
    assert assert_cache_entries_whole(tmp_path / "cache") == 3  # the killed write left no entry, only a temp file
    lines = (tmp_path / "out" / "records.jsonl").read_text().splitlines()
    assert sorted(json.loads(line)["video"] for line in lines) == sorted(map(str, clips))  # one record each
    assert all(r["status"] == "ok" for r in read_records(tmp_path / "out").values())


def test_a_video_that_kills_its_worker_every_time_is_lost_not_failed(built_detector, clips, tmp_path):
    """Three tries, then a "lost" record: the infrastructure's, not the video's, so a plain rerun tries it again."""
    result = run_driver(tmp_path, KILL_ON_CLIP0, clips, {})
    assert (result["ok"], result["failed"], result["retried"]) == (2, {}, 2)
    assert list(result["lost"]) == [str(clips[0])] and "-9" in result["lost"][str(clips[0])]
    assert "tried 3 times" in result["lost"][str(clips[0])]
    record = read_records(tmp_path / "out")[str(clips[0])]
    assert record["status"] == "lost" and record["error"].startswith("WorkerLost: ")
    summary = preprocess(clips, tmp_path / "out", cache_dir=tmp_path / "cache")  # no retry_errors
    assert (summary.done_before, summary.processed, summary.ok) == (2, 1, 1)
    assert all(r["status"] == "ok" for r in read_records(tmp_path / "out").values())


def test_stalled_decoder_in_batch_mode(built_detector, clips, stall_video, tmp_path):
    start = time.perf_counter()
    result = run_driver(tmp_path, STALL, [stall_video, *clips[:2]], {DECODE_TIMEOUT_ENV: "2"})
    assert time.perf_counter() - start < TIME_BOUND * 2
    assert result["ok"] == 2 and "no progress for 2 s" in result["failed"][str(stall_video)]


def test_whole_run_killed_then_resumed(built_detector, clips, room_frames, tmp_path):
    videos = [*clips, *(tmp_path / f"more{n}.mp4" for n in range(3))]
    for n, path in enumerate(videos[3:]):
        write_video(room_frames[n * 10:n * 10 + 20].flip(0), path)
    manifest = tmp_path / "manifest.txt"
    manifest.write_text("\n".join(str(v) for v in videos))
    out, cache = tmp_path / "out", tmp_path / "cache"
    run = subprocess.Popen([sys.executable, "-m", "seetrek_torch.cli", "batch", str(manifest), "--out", str(out),
                            "--cache-dir", str(cache)], start_new_session=True, cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and run.poll() is None:
            if (out / "records.jsonl").exists() and len((out / "records.jsonl").read_bytes().splitlines()) >= 2:
                break
            time.sleep(0.05)
        assert run.poll() is None, "the run ended before it could be killed"
    finally:
        os.killpg(run.pid, signal.SIGKILL)  # the driver, its fork server and its worker
        run.wait()
    recorded = read_records(out)
    assert 2 <= len(recorded) < len(videos) and all(r["status"] == "ok" for r in recorded.values())
    entries = assert_cache_entries_whole(cache)
    assert entries >= len(recorded)
    summary = preprocess(manifest, out, cache_dir=cache)
    assert (summary.done_before, summary.processed, summary.ok) == (len(recorded), len(videos) - len(recorded),
                                                                    len(videos) - len(recorded))
    lines = (out / "records.jsonl").read_text().splitlines()
    assert len(lines) == len(videos) and {json.loads(line)["video"] for line in lines} == {str(v) for v in videos}

"""End to end: the SeeTrek module on the sample video, tensor input, fallbacks and bad input."""

import gc
import json
import math

import pytest
import torch

from conftest import SAMPLE
from seetrek_torch import InputError, SeeTrek, SeeTrekResult, VideoAnalysis, VideoReadError, analyze_video
from seetrek_torch.encoding.colors import trajectory_colors
from seetrek_torch.encoding.markers import marker_geometry
from seetrek_torch.pipeline import analysis
from seetrek_torch.semantics.selection import select_keyframes, valid_mask
from seetrek_torch.testing import read_tum_trajectory
from seetrek_torch.video import VideoSource

INTRINSICS = json.loads((SAMPLE.parent / "room_intrinsics.json").read_text())


@pytest.fixture(scope="module")
def sample_result(built_detector):
    return SeeTrek(intrinsics=INTRINSICS)(SAMPLE, question="Where is the cat?")


def test_sample_video_end_to_end(sample_result):
    r = sample_result
    a = r.analysis
    assert a.num_frames == 600 and a.size == (480, 640) and math.isclose(a.fps, 30.0)
    assert torch.equal(a.frame_indices, torch.arange(0, 600, 4))
    assert r.keyframes.shape == (8, 3, 480, 640) and r.keyframes.dtype == torch.uint8
    assert r.bev.shape == (3, 480, 640) and r.trajectory_3d.shape == (3, 480, 640)
    k = r.keyframe_indices.tolist()
    assert len(set(k)) == 8 and k == sorted(k)
    assert torch.isfinite(a.positions).all() and torch.isfinite(a.rotations).all()
    assert a.step_ok.float().mean() > 0.9
    # the detector sees the posters: a person, the cat
    seen = set().union(*a.class_sets)
    assert {"person", "cat"} <= seen
    # the keyframes are exactly Balanced-TopK over the valid frames
    expected = select_keyframes(a.class_sets, 8, "balanced", valid_mask(a.frame_times, None, a.step_ok))
    assert torch.equal(a.frame_indices[expected], r.keyframe_indices)
    # markers carry the colour of the keyframe's place on the trajectory
    cx, cy, radius = marker_geometry(480, 640)
    colours = (trajectory_colors(expected, len(a)) * 255).round().to(torch.uint8)
    for frame, colour in zip(r.keyframes, colours):
        patch = frame[:, cy, cx - radius + 3]  # inside the disc, left of the digits
        assert torch.equal(patch, colour)
    assert r.prompt.endswith("\nWhere is the cat?")
    assert f"Frame {k[0]}: (" in r.prompt and len(r.images()) == 10


def test_sample_trajectory_matches_ground_truth_steps(sample_result):
    """Per sampled step against the ground truth: rotation median < 0.3 deg, p90 < 1 deg; translation
    direction median < 5 deg (true intrinsics, compressed video)."""
    a = sample_result.analysis
    _, gt_rotations, gt_centers = read_tum_trajectory(SAMPLE.parent / "room_groundtruth.txt")
    gt_r, gt_c = gt_rotations[a.frame_indices].double(), gt_centers[a.frame_indices].double()
    est_r, est_c = a.rotations.double(), a.positions.double()
    rotation, direction = [], []
    for i in range(1, len(a)):
        rel = (est_r[i - 1].T @ est_r[i]).T @ (gt_r[i - 1].T @ gt_r[i])
        rotation.append(math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(rel)) - 1) / 2)))))
        d_est, d_gt = est_r[i - 1].T @ (est_c[i] - est_c[i - 1]), gt_r[i - 1].T @ (gt_c[i] - gt_c[i - 1])
        if d_est.norm() > 0:
            cos = float(d_est @ d_gt / (d_est.norm() * d_gt.norm()))
            direction.append(math.degrees(math.acos(max(-1.0, min(1.0, cos)))))
    rotation, direction = torch.tensor(rotation), torch.tensor(direction)
    assert rotation.median() < 0.3 and rotation.quantile(0.9) < 1.0, rotation
    assert len(direction) > 0.8 * len(rotation) and direction.median() < 5.0, direction


def test_analysis_round_trip_and_encode_with_bounds(sample_result):
    seetrek = SeeTrek(intrinsics=INTRINSICS)
    a = VideoAnalysis.from_dict(json.loads(json.dumps(sample_result.analysis.to_dict())))
    r = seetrek.encode(SAMPLE, a, question="q", bounds=(5.0, 15.0))
    assert ((r.keyframe_indices >= 150) & (r.keyframe_indices <= 450)).all()
    restored = SeeTrekResult.from_dict(json.loads(json.dumps(r.to_dict())))
    assert torch.equal(restored.keyframes, r.keyframes)


def test_detection_stride_detects_every_nth_sampled_frame_and_picks_among_them(sample_result):
    """Chunks of 5 against a stride of 3: the detected positions run on across chunk boundaries."""
    full = sample_result.analysis
    r = SeeTrek(intrinsics=INTRINSICS, detection_stride=3, chunk_size=5)(SAMPLE)
    a = r.analysis
    assert torch.equal(a.detected, torch.arange(len(a)) % 3 == 0)
    assert torch.equal(a.positions, full.positions)  # odometry still sees every sampled frame
    assert all(a.class_sets[i] == (full.class_sets[i] if i % 3 == 0 else frozenset()) for i in range(len(a)))
    position = {int(f): i for i, f in enumerate(a.frame_indices)}
    assert len(r.keyframe_indices) == 8 and all(position[int(f)] % 3 == 0 for f in r.keyframe_indices)
    restored = VideoAnalysis.from_dict(json.loads(json.dumps(a.to_dict())))
    assert torch.equal(restored.detected, a.detected)
    with pytest.raises(InputError, match="detected"):
        VideoAnalysis(**{**vars(a), "detected": a.detected[1:]})


def test_frames_larger_than_the_chunk_budget_come_in_smaller_chunks(sample_result, monkeypatch):
    """A chunk's RGB stays within CHUNK_BYTES (here 3 of the sample's frames, as 4 full-HD frames bound
    chunks of 3840x2160 video to one frame): the chunks of 8 asked for come as 3, with the same analysis."""
    assert [analysis.frames_per_chunk(8, *size) for size in ((2160, 3840), (1080, 1920), (720, 1280))] == [1, 4, 8]
    full = sample_result.analysis
    height, width = full.size
    monkeypatch.setattr(analysis, "CHUNK_BYTES", 3 * 3 * height * width + 1)
    lengths = []
    scan = VideoSource.iter_sampled_with_grey

    def recorded(source, *args, **kwargs):
        for chunk in scan(source, *args, **kwargs):
            lengths.append(len(chunk[0]))
            yield chunk

    monkeypatch.setattr(VideoSource, "iter_sampled_with_grey", recorded)
    a = SeeTrek(intrinsics=INTRINSICS, chunk_size=8).analyze(SAMPLE)
    assert set(lengths[:-1]) == {3} and sum(lengths) == len(full)
    assert torch.equal(a.positions, full.positions) and a.class_sets == full.class_sets


def test_feature_thread_gives_the_same_analysis(sample_result):
    """Keypoints extracted a chunk ahead in their own thread: the same poses and class sets, timed apart."""
    full = sample_result.analysis
    a = SeeTrek(intrinsics=INTRINSICS, feature_thread=True, detector_threads=1)(SAMPLE).analysis
    assert torch.equal(a.positions, full.positions) and torch.equal(a.rotations, full.rotations)
    assert torch.equal(a.step_status, full.step_status) and a.class_sets == full.class_sets
    assert a.timings["features"] > 0 and a.timings["odometry"] > 0


@pytest.mark.parametrize("feature_thread", [False, True])
def test_an_analysis_that_fails_midway_leaves_autograd_as_it_was(built_detector, monkeypatch, feature_thread):
    """A stage that raises must not leave inference mode on in the caller's thread (a training loop's
    next forward pass would then build no graph)."""
    from seetrek_torch.geometry.odometry import Odometry

    update, calls = Odometry.update, []

    def failing_update(self, *args):
        calls.append(1)
        if len(calls) == 20:
            raise RuntimeError("odometry failed")
        return update(self, *args)

    monkeypatch.setattr(Odometry, "update", failing_update)
    with pytest.raises(RuntimeError, match="odometry failed"):
        SeeTrek(intrinsics=INTRINSICS, feature_thread=feature_thread).analyze(SAMPLE)
    gc.collect()  # a generator left suspended restores its modes when it is collected
    assert torch.is_grad_enabled() and not torch.is_inference_mode_enabled()


def test_tensor_video_and_k_larger_than_frames(built_detector, walk_video):
    from seetrek_torch.video import open_video

    with open_video(walk_video) as source:
        frames = source.read(list(range(source.info.num_frames)))
    analysis = analyze_video(frames, interval=4)
    assert len(analysis) == math.ceil(frames.shape[0] / 4)
    assert analysis.intrinsics[0, 0] == pytest.approx(160 / math.tan(math.radians(30)))
    with pytest.warns(UserWarning, match="falling back to uniform"):
        r = SeeTrek(keyframes=40).encode(frames, analysis)
    assert r.keyframes.shape[0] == len(analysis)


def test_a_folder_of_frames_is_analysed_as_its_frames_and_cached_by_them(built_detector, walk_video, tmp_path):
    from PIL import Image

    from seetrek_torch.pipeline.cache import AnalysisCache, content_hash, encode_cached
    from seetrek_torch.video import open_video

    with open_video(walk_video) as source:
        frames = source.read(list(range(source.info.num_frames)))
    color = tmp_path / "scene0000_00" / "color"  # ScanNet's layout: color/0.png, color/1.png, ...
    color.mkdir(parents=True)
    for index, frame in enumerate(frames):
        Image.fromarray(frame.permute(1, 2, 0).numpy()).save(color / f"{index}.png")
    seetrek = SeeTrek(interval=4)
    from_tensor, from_folder = seetrek.analyze(frames), seetrek.analyze(color)
    assert from_folder.frame_indices.tolist() == from_tensor.frame_indices.tolist()
    assert from_folder.class_sets == from_tensor.class_sets
    assert torch.equal(from_folder.positions, from_tensor.positions)
    assert torch.equal(from_folder.rotations, from_tensor.rotations)
    assert (from_folder.size, from_folder.fps, from_folder.num_frames) == ((240, 320), 30.0, frames.shape[0])

    cache = AnalysisCache(tmp_path / "cache")
    first = encode_cached(seetrek, color, "Where is the sofa?", cache=cache)
    again = encode_cached(seetrek, color, "Where is the sofa?", cache=cache)
    assert (cache.misses, cache.hits) == (1, 1)
    assert torch.equal(first.keyframes, again.keyframes)
    before = content_hash(color)
    (color / "0.png").rename(color / "tmp.png")
    (color / "1.png").rename(color / "0.png")
    (color / "tmp.png").rename(color / "1.png")
    assert content_hash(color) != before  # two frames swapped: another video


def test_intrinsics_as_calibration_files_give_them(tmp_path):
    import numpy as np

    from seetrek_torch.geometry.intrinsics import parse_intrinsics

    scannet = tmp_path / "intrinsic_color.txt"  # ScanNet's intrinsic/: the camera matrix padded to 4x4
    scannet.write_text("1169.621094 0.000000 646.295044 0.000000\n0.000000 1167.105103 489.927032 0.000000\n"
                       "0.000000 0.000000 1.000000 0.000000\n0.000000 0.000000 0.000000 1.000000\n")
    matrix = parse_intrinsics(np.loadtxt(scannet), 968, 1296)
    assert matrix.tolist() == [[1169.621094, 0.0, 646.295044], [0.0, 1167.105103, 489.927032], [0.0, 0.0, 1.0]]
    padded = np.eye(4)
    padded[:3, :3], padded[0, 3] = matrix.numpy(), 0.1  # a pose-like 4x4 is not a camera matrix
    with pytest.raises(InputError, match="padded to 4x4"):
        parse_intrinsics(padded, 968, 1296)


def test_frame_rate_times_tensors_and_frames_named_by_number(built_detector, walk_video):
    from seetrek_torch import ConfigError
    from seetrek_torch.video import open_video

    with open_video(walk_video) as source:
        frames = source.read(list(range(24)))
    analysis = SeeTrek(interval=4, frame_rate=10.0).analyze(frames)  # a KITTI-style 10 frames a second
    assert analysis.fps == 10.0 and analysis.frame_times.tolist() == pytest.approx([0.0, 0.4, 0.8, 1.2, 1.6, 2.0])
    assert SeeTrek(interval=4).analyze(frames).fps == 30.0
    assert SeeTrek(frame_rate=10.0).config.analysis_key() != SeeTrek().config.analysis_key()  # cached apart
    for bad in (0, -1.0, True, "30"):
        with pytest.raises(ConfigError, match="frame_rate"):
            SeeTrek(frame_rate=bad)

def test_bad_inputs_raise_clear_errors(built_detector, tmp_path, corrupt_video):
    seetrek = SeeTrek()
    with pytest.raises(VideoReadError, match="missing.mp4"):
        seetrek(tmp_path / "missing.mp4")
    with pytest.raises(VideoReadError, match="corrupt.mp4"):
        seetrek(corrupt_video)
    with pytest.raises(InputError, match="(?i)grey|channel"):
        seetrek(torch.zeros(4, 1, 32, 32, dtype=torch.uint8))
    with pytest.raises(InputError, match="(?i)rgba|channel"):
        seetrek(torch.zeros(4, 4, 32, 32, dtype=torch.uint8))
    with pytest.raises(InputError, match="(?i)uint8|dtype|float"):
        seetrek(torch.zeros(4, 3, 32, 32))
    with pytest.raises(InputError, match="focal"):
        SeeTrek(intrinsics=(0.0, 100.0, 16.0, 16.0)).analyze(torch.zeros(4, 3, 32, 32, dtype=torch.uint8))


def test_blank_video_never_gives_nan(built_detector):
    analysis = analyze_video(torch.zeros(24, 3, 64, 96, dtype=torch.uint8))
    assert torch.isfinite(analysis.positions).all()
    assert analysis.positions.abs().max() == 0
    assert not analysis.step_ok[1:].any()
    with pytest.warns(UserWarning):
        r = SeeTrek(keyframes=3).encode(torch.zeros(24, 3, 64, 96, dtype=torch.uint8), analysis)
    assert r.keyframes.shape[0] == 3 and torch.isfinite(r.points).all()

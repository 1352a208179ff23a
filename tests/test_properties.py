"""Property tests (hypothesis): keyframe selection and the JSON round-trip of the result dataclasses."""

import json
import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from seetrek_torch import InputError, SeeTrekResult, VideoAnalysis
from seetrek_torch.config import SELECTION_METHODS
from seetrek_torch.semantics.selection import select_keyframes, valid_mask

CLASSES = ("person", "chair", "couch", "tv", "bed", "cat", "sink", "book")
class_sets = st.lists(st.frozensets(st.sampled_from(CLASSES)), min_size=1, max_size=60)
finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
finite64 = st.floats(allow_nan=False, allow_infinity=False)
PROPERTIES = settings(max_examples=150, deadline=None)
keyframe_counts = st.integers(1, 12)
# "authors" also needs detection counts and can give K - 1 frames: its properties are in test_selection.py
methods = st.sampled_from([method for method in SELECTION_METHODS if method != "authors"])


def select(sets, k, method, valid):
    """select_keyframes and whether it warned (its uniform fallback)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        chosen = select_keyframes(sets, k, method, valid)
    return chosen, bool(caught)


@PROPERTIES
@given(sets=class_sets, k=keyframe_counts, method=methods, data=st.data())
def test_selection_gives_k_distinct_sorted_valid_frames_deterministically(sets, k, method, data):
    m = len(sets)
    valid = torch.tensor(data.draw(st.lists(st.booleans(), min_size=m, max_size=m)), dtype=torch.bool)
    chosen, fell_back = select(sets, k, method, valid)
    picked = chosen.tolist()
    assert chosen.dtype == torch.long and picked == sorted(set(picked)) and all(0 <= i < m for i in picked)
    if int(valid.sum()) >= k:
        assert len(picked) == k and bool(valid[chosen].all()) and not fell_back
    else:  # too few valid frames: K uniform frames over all sampled ones, with a warning
        assert len(picked) == min(k, m) and fell_back
    assert torch.equal(select(sets, k, method, valid)[0], chosen)


@PROPERTIES
@given(sets=class_sets, k=keyframe_counts, method=methods,
       interval=st.integers(1, 8), fps=st.floats(1.0, 120.0), start=st.floats(0.0, 20.0), length=st.floats(0.0, 20.0))
def test_keyframes_lie_inside_the_time_bounds(sets, k, method, interval, fps, start, length):
    indices = torch.arange(len(sets)) * interval
    times = indices.double() / fps
    inside = (times >= start) & (times <= start + length)
    try:
        valid = valid_mask(times, (start, start + length))
    except InputError:
        assert not inside.any()
        return
    assert torch.equal(valid, inside)
    chosen, fell_back = select(sets, k, method, valid)
    if not fell_back:
        assert bool(inside[chosen].all())


def test_balanced_topk_with_one_keyframe():
    sets = [frozenset({"tv"}), frozenset({"tv", "chair"}), frozenset()]
    assert select_keyframes(sets, 1, "balanced").tolist() == [1]  # the richest frame (eq. 1)


@st.composite
def analyses(draw) -> VideoAnalysis:
    m = draw(st.integers(1, 12))
    floats = lambda shape: torch.from_numpy(draw(arrays("float32", shape, elements=finite32)))  # noqa: E731
    return VideoAnalysis(
        frame_indices=torch.tensor(sorted(draw(st.sets(st.integers(0, 10**6), min_size=m, max_size=m)))),
        positions=floats((m, 3)),
        rotations=floats((m, 3, 3)),
        step_status=torch.tensor(draw(st.lists(st.integers(0, 3), min_size=m, max_size=m)), dtype=torch.int8),
        class_sets=draw(st.lists(st.frozensets(st.text(min_size=1, max_size=12)), min_size=m, max_size=m)),
        fps=draw(st.floats(0.1, 1000.0)),
        num_frames=draw(st.integers(1, 10**7)),
        size=(draw(st.integers(1, 5000)), draw(st.integers(1, 5000))),
        intrinsics=torch.from_numpy(draw(arrays("float64", (3, 3), elements=finite64))),
    )


def assert_same_analysis(a: VideoAnalysis, b: VideoAnalysis) -> None:
    for name in ("frame_indices", "positions", "rotations", "step_status", "intrinsics", "frame_times"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), name
    assert a.class_sets == b.class_sets and (a.fps, a.num_frames, a.size) == (b.fps, b.num_frames, b.size)


@PROPERTIES
@given(analysis=analyses())
def test_video_analysis_json_round_trip_is_exact(analysis):
    text = json.dumps(analysis.to_dict(), allow_nan=False)
    assert_same_analysis(VideoAnalysis.from_dict(json.loads(text)), analysis)


@settings(max_examples=40, deadline=None)
@given(analysis=analyses(), data=st.data())
def test_seetrek_result_json_round_trip_is_exact(analysis, data):
    k = data.draw(st.integers(1, 4))
    h, w = data.draw(st.integers(1, 12)), data.draw(st.integers(1, 12))
    image = lambda *shape: torch.from_numpy(data.draw(arrays("uint8", shape)))  # noqa: E731
    result = SeeTrekResult(
        keyframes=image(k, 3, h, w),
        keyframe_indices=torch.tensor(data.draw(st.lists(st.integers(0, 10**6), min_size=k, max_size=k))),
        bev=image(3, h, w),
        trajectory_3d=image(3, w, h),
        points=torch.from_numpy(data.draw(arrays("float32", (k, 3), elements=finite32))),
        prompt=data.draw(st.text()),
        analysis=analysis,
    )
    back = SeeTrekResult.from_dict(json.loads(json.dumps(result.to_dict(), allow_nan=False)))
    for name in ("keyframes", "keyframe_indices", "bev", "trajectory_3d", "points"):
        x, y = getattr(back, name), getattr(result, name)
        assert x.dtype == y.dtype and torch.equal(x, y), name
    assert back.prompt == result.prompt
    assert_same_analysis(back.analysis, result.analysis)

"""Balanced-TopK, the other selections and the authors' code's rule on hand-built class sets."""

import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from seetrek_torch import SeeTrek, VideoAnalysis
from seetrek_torch.errors import InputError
from seetrek_torch.semantics.selection import (authors_balanced_topk, balanced_topk, select_keyframes, temporal_topk, topk,
                                     uniform, valid_mask)


def sets(*names):
    return [frozenset(n.split()) if n else frozenset() for n in names]


def test_balanced_topk_follows_equations_1_and_2():
    c = sets("a", "a b c", "a b", "d", "a", "e f", "a", "b")
    # global: frame 1 (3 classes). rest = [0,2,3,4,5,6,7] -> 3 segments [0,2,3] [4,5] [6,7]
    # seg1: overlaps with {a,b,c}: 0->1, 2->2, 3->0 -> 3; pool {a,b,c,d}
    # seg2: 4->1, 5->0 -> 5; pool += {e,f}; seg3: 6->1, 7->1, tie on overlap and count -> earliest 6
    assert balanced_topk(c, 4) == [1, 3, 5, 6]


def test_balanced_topk_ties_pick_earliest_global_frame():
    c = sets("a b", "c d", "e", "f")
    assert balanced_topk(c, 2)[0] == 0  # global frame: first of the two 2-class frames
    assert balanced_topk(c, 2) == [0, 1]  # one segment [1,2,3]: 1 has no overlap and 2 classes


def test_balanced_topk_distinct_even_when_global_frame_would_win_its_segment():
    # the authors' code segments all frames and can pick the global frame twice
    c = sets("a b c", "a", "a", "b")
    picked = balanced_topk(c, 3)
    assert len(set(picked)) == 3 and picked == sorted(picked)


def test_balanced_topk_remainders_and_empty_sets():
    c = sets(*([""] * 10))
    picked = balanced_topk(c, 4)
    # empty sets everywhere: global is frame 0, segments of [1..9] are [1,2,3] [4,5,6] [7,8,9]
    assert picked == [0, 1, 4, 7]
    c = sets(*([""] * 11))
    # rest [1..10] split 4/3/3
    assert balanced_topk(c, 4) == [0, 1, 5, 8]


def test_k_larger_than_frames_returns_all():
    c = sets("a", "b")
    for method in (balanced_topk, topk, temporal_topk, uniform):
        assert method(c, 5) == [0, 1]


def test_topk_temporal_uniform():
    c = sets("a", "a b c", "a b", "d", "x y z w", "e f", "a", "b")
    assert topk(c, 3) == [1, 2, 4]  # 4 (4 classes), 1 (3), then 2 and 5 tie at 2 -> earliest 2
    assert temporal_topk(c, 4) == [1, 2, 4, 6]
    assert uniform(c, 3) == [0, 4, 7]


def test_select_keyframes_respects_valid_interval():
    c = sets(*["a"] * 20)
    valid = torch.zeros(20, dtype=torch.bool)
    valid[5:15] = True
    for method in ("balanced", "topk", "temporal", "uniform"):
        chosen = select_keyframes(c, 4, method, valid)
        assert chosen.dtype == torch.long and len(chosen) == 4
        assert bool(((chosen >= 5) & (chosen < 15)).all())
        assert torch.equal(chosen, chosen.sort().values) and len(set(chosen.tolist())) == 4


def test_fewer_valid_frames_than_k_falls_back_to_uniform_with_warning():
    c = sets(*["a"] * 10)
    valid = torch.zeros(10, dtype=torch.bool)
    valid[:3] = True
    with pytest.warns(UserWarning, match="falling back to uniform"):
        chosen = select_keyframes(c, 5, "balanced", valid)
    assert chosen.tolist() == uniform(c, 5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        select_keyframes(c, 3, "balanced", valid)  # exactly K valid frames: no fallback


def test_valid_mask_bounds_in_seconds():
    idx = torch.arange(0, 120, 4)
    mask = valid_mask(idx.double() / 30.0, bounds=(1.0, 2.0))
    assert idx[mask].min() >= 30 and idx[mask].max() <= 60
    with pytest.raises(InputError, match=r"hold no sampled frame \(sampled span 0-3.87 s\)"):
        valid_mask(idx.double() / 30.0, bounds=(100.0, 200.0))
    with pytest.raises(InputError, match="start must not exceed end"):
        valid_mask(idx.double() / 30.0, bounds=(3.0, 1.0))


def test_bad_arguments():
    with pytest.raises(InputError):
        select_keyframes(sets("a"), 2, "nope")
    with pytest.raises(InputError):
        select_keyframes([], 2)
    with pytest.raises(InputError):
        select_keyframes(sets("a", "b"), 0)


def test_authors_rule_ranks_by_detections_not_classes():
    c = sets("tv", "chair", "chair tv", "person", "person chair", "cup book", "sink")
    n = [1, 2, 2, 5, 2, 5, 1]
    # K = 3: K - 1 = 2 segments of 7 // 2 = 3 frames over all frames, the last taking the remainder: [0,1,2] [3..6]
    # global: most detections, earliest: 3 (five boxes of one class; 5 has five too but comes later); pool {person}
    # seg [0,1,2]: |C & pool| - 2n = 0-2, 0-4, 0-4: 1 and 2 tie, the earliest wins: 1; pool {person, chair}
    # seg [3..6]: 3, the global frame, overlaps the whole pool: 2-10 = -8; 4: 2-4; 5: 0-10 = -10; 6: 0-2 -> 5
    assert authors_balanced_topk(c, n, 3) == [1, 3, 5]
    assert balanced_topk(c, 3) == [2, 3, 5]  # the paper's eq. 1-2 on the same frames: global 2 (two classes)
    assert authors_balanced_topk(c, n, 1) == [3]
    # frames out of range are left out (frame 7's nine boxes); positions stay those of all the frames
    assert authors_balanced_topk(c + sets("bed"), n + [9], 3, [True] * 7 + [False]) == [1, 3, 5]


def test_authors_rule_can_take_its_global_frame_twice():
    c = sets("person", "person", "chair tv book", "tv", "person cup", "sink")
    n = [1, 4, 3, 1, 3, 1]
    # K = 3: segments [0,1,2] [3,4,5]; global 1 (four boxes; 2 has the most classes); pool {person}
    # seg [0,1,2]: 0: 1-2 = -1; 1, the global frame: |pool| - 8 = -7; 2: 0-6 = -6 -> 1 a second time
    # seg [3,4,5]: 3: 0-2; 4: 1-6 = -5; 5: 0-2 -> 4
    assert authors_balanced_topk(c, n, 3) == [1, 1, 4]
    # select_keyframes returns distinct frames: K - 1 of them here
    assert select_keyframes(c, 3, "authors", detection_counts=n).tolist() == [1, 4]
    assert balanced_topk(c, 3) == [0, 2, 5]


def test_authors_rule_with_fewer_frames_than_k():
    # their fallback: K positions over all M frames, truncated as np.linspace(0, M - 1, K, dtype=int),
    # so they repeat when M < K
    assert authors_balanced_topk(sets("a", "b", "c"), [1, 1, 1], 5) == [0, 0, 1, 1, 2]
    assert authors_balanced_topk(sets(*"abcdef"), [1] * 6, 3, [True, True] + [False] * 4) == [0, 2, 5]
    assert authors_balanced_topk([], [], 2) == []
    with pytest.raises(InputError, match="detection counts"):
        authors_balanced_topk(sets("a", "b"), [1], 1)
    # select_keyframes falls back as for every method: a warning and uniform selection, distinct frames
    c = sets(*"abcdefghij")
    valid = torch.zeros(10, dtype=torch.bool)
    valid[:3] = True
    with pytest.warns(UserWarning, match="falling back to uniform"):
        chosen = select_keyframes(c, 5, "authors", valid, detection_counts=[1] * 10)
    assert chosen.tolist() == uniform(c, 5)


def test_authors_selection_needs_detection_counts():
    with pytest.raises(InputError, match="needs 2 detection counts"):
        select_keyframes(sets("a", "b"), 1, "authors")
    with pytest.raises(InputError, match="needs 2 detection counts"):
        select_keyframes(sets("a", "b"), 1, "authors", detection_counts=[1])


@settings(max_examples=150, deadline=None)
@given(data=st.data(), k=st.integers(1, 12))
def test_authors_selection_gives_k_or_k_minus_1_distinct_valid_frames(data, k):
    m = data.draw(st.integers(1, 40))
    c = [frozenset(s) for s in data.draw(st.lists(st.sets(st.sampled_from("abcdef")), min_size=m, max_size=m))]
    n = [len(s) + extra for s, extra in zip(c, data.draw(st.lists(st.integers(0, 3), min_size=m, max_size=m)))]
    valid = torch.tensor(data.draw(st.lists(st.booleans(), min_size=m, max_size=m)), dtype=torch.bool)
    if int(valid.sum()) < k:
        return  # the uniform fallback, as for every method (tests/test_properties.py)
    chosen = select_keyframes(c, k, "authors", valid, n).tolist()
    candidates = torch.nonzero(valid).flatten().tolist()
    raw = authors_balanced_topk([c[i] for i in candidates], [n[i] for i in candidates], k)
    assert chosen == [candidates[i] for i in sorted(set(raw))] and all(valid[i] for i in chosen)
    assert len(raw) == k and raw == sorted(raw)
    if len(chosen) < k:  # only the global frame (most detections, earliest) can come twice
        global_frame = min(range(len(candidates)), key=lambda i: (-n[candidates[i]], i))
        assert len(chosen) == k - 1 and raw.count(global_frame) == 2
    assert select_keyframes(c, k, "authors", valid, n).tolist() == chosen


def test_pipeline_selects_by_the_authors_rule_on_its_detection_counts(built_detector, walk_video):
    seetrek = SeeTrek(selection="authors", keyframes=4)
    analysis = seetrek.analyze(walk_video)
    counts = analysis.detection_counts
    assert counts.dtype == torch.long and counts.shape == (len(analysis),)
    assert all(int(n) >= len(s) and (int(n) == 0) == (not s) for n, s in zip(counts, analysis.class_sets))
    assert torch.equal(VideoAnalysis.from_dict(analysis.to_dict()).detection_counts, counts)
    result = seetrek.encode(walk_video, analysis)
    positions = select_keyframes(analysis.class_sets, 4, "authors", analysis.step_ok & analysis.detected, counts)
    assert torch.equal(result.keyframe_indices, analysis.frame_indices[positions])

"""Balanced-TopK and the other selections on hand-built class sets."""

import warnings

import pytest
import torch

from seetrek_torch.errors import InputError
from seetrek_torch.selection import balanced_topk, select_keyframes, temporal_topk, topk, uniform, valid_mask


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
    mask = valid_mask(idx, fps=30.0, bounds=(1.0, 2.0))
    assert idx[mask].min() >= 30 and idx[mask].max() <= 60
    with pytest.raises(InputError, match="hold no sampled frame"):
        valid_mask(idx, fps=30.0, bounds=(100.0, 200.0))
    with pytest.raises(InputError, match="start must not exceed end"):
        valid_mask(idx, fps=30.0, bounds=(3.0, 1.0))


def test_bad_arguments():
    with pytest.raises(InputError):
        select_keyframes(sets("a"), 2, "nope")
    with pytest.raises(InputError):
        select_keyframes([], 2)
    with pytest.raises(InputError):
        select_keyframes(sets("a", "b"), 0)

"""Prompt text, presets and the JSON round-trip of the result dataclasses."""

import json

import pytest
import torch

from seetrek_torch.errors import ConfigError, InputError
from seetrek_torch.encoding.presets import available_presets, load_preset
from seetrek_torch.encoding.prompt import build_prompt, normalized_points
from seetrek_torch.pipeline.results import SeeTrekResult, VideoAnalysis


def analysis(m=6):
    g = torch.Generator().manual_seed(0)
    return VideoAnalysis(
        frame_indices=torch.arange(0, 4 * m, 4),
        positions=torch.randn(m, 3, generator=g),
        rotations=torch.linalg.qr(torch.randn(m, 3, 3, generator=g)).Q.float(),
        step_status=torch.tensor([3] + [0] * (m - 2) + [2], dtype=torch.int8),
        class_sets=[frozenset({"person", "cup"})] + [frozenset()] * (m - 1),
        fps=29.97,
        num_frames=4 * m + 1,
        size=(48, 64),
        intrinsics=torch.tensor([[55.4, 0, 32.0], [0, 55.4, 24.0], [0, 0, 1]], dtype=torch.float64),
    )


def test_default_preset_ships_and_validates(tmp_path):
    assert "default" in available_presets()
    preset = load_preset("default")
    assert preset["frames_as"] == "images"
    with pytest.raises(ConfigError, match="unknown preset"):
        load_preset("no_such_model")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"prompt": {"universal": "x"}}))
    with pytest.raises(ConfigError, match="prompt"):
        load_preset(bad)


def test_prompt_has_the_papers_sentences_points_and_question():
    preset = load_preset("default")
    positions = torch.tensor([[0.0, 0, 0], [1.0, 0, 2.0], [-4.0, 0.5, 1.0]])
    points = normalized_points(positions, torch.tensor([0, 2]))
    assert torch.allclose(points, torch.tensor([[0.0, 0, 0], [-1.0, 0.125, 0.25]]))
    text = build_prompt(points, [0, 8], "Where is the cup?", preset)
    assert text.startswith("Each video frame has its serial number in the top-right corner.")
    assert "Both 2D (bird's-eye) and 3D views illustrate the camera's spatial trajectory" in text
    assert "Points represent the camera's relative positions" in text
    assert "Frame 0: (0.00, 0.00, 0.00); Frame 8: (-1.00, 0.12, 0.25)" in text
    assert text.endswith("\nWhere is the cup?")
    assert normalized_points(torch.zeros(3, 3), torch.tensor([1])).abs().sum() == 0


def test_video_analysis_json_round_trip_is_lossless():
    a = analysis()
    b = VideoAnalysis.from_dict(json.loads(json.dumps(a.to_dict())))
    for name in ("frame_indices", "positions", "rotations", "step_status", "intrinsics"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
        assert getattr(a, name).dtype == getattr(b, name).dtype
    assert a.class_sets == b.class_sets and a.fps == b.fps and a.size == b.size
    assert b.step_ok.tolist() == [True] * 5 + [False]
    with pytest.raises(InputError, match="version"):
        VideoAnalysis.from_dict({**a.to_dict(), "version": 999})


def test_seetrek_result_json_round_trip():
    g = torch.Generator().manual_seed(1)
    img = lambda *s: torch.randint(0, 256, s, dtype=torch.uint8, generator=g)
    r = SeeTrekResult(img(2, 3, 48, 64), torch.tensor([0, 8]), img(3, 48, 64), img(3, 48, 64),
                      torch.rand(2, 3), "prompt", analysis())
    s = SeeTrekResult.from_dict(json.loads(json.dumps(r.to_dict())))
    assert torch.equal(r.keyframes, s.keyframes) and torch.equal(r.bev, s.bev)
    assert torch.equal(r.points, s.points) and s.prompt == "prompt"
    assert len(s.images()) == 4 and torch.equal(s.images()[-1], r.trajectory_3d)

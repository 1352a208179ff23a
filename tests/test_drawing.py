"""Spatiotemporal markers: the colormap colour and a legible frame number, drawn on tensors."""

import pytest
import torch

from seetrek_torch.encoding.colors import trajectory_colors, viridis
from seetrek_torch.encoding.markers import draw_markers, marker_geometry, text_mask
from seetrek_torch.errors import InputError


def test_viridis_matches_matplotlib():
    from matplotlib import colormaps

    t = torch.linspace(0, 1, 11)
    expected = torch.tensor(colormaps["viridis"](t.numpy())[:, :3], dtype=torch.float64)
    assert torch.equal(viridis(t), expected)


def test_marker_carries_colormap_colour_and_label():
    frames = torch.full((3, 3, 480, 640), 90, dtype=torch.uint8)
    positions = torch.tensor([0, 40, 99])
    colors = trajectory_colors(positions, 100)
    out = draw_markers(frames, [12, 345, 3600], colors)
    cx, cy, r = marker_geometry(480, 640)
    expected = (colors * 255).round().to(torch.uint8)
    for i, label in enumerate(["12", "345", "3600"]):
        disc = out[i, :, cy - r : cy + r, cx - r : cx + r]
        # inside the disc: the colour (most pixels), white ink and a dark outline
        colour_px = (disc == expected[i][:, None, None]).all(0).sum()
        white_px = (disc == 255).all(0).sum()
        assert colour_px > 0.4 * (2 * r) ** 2
        assert white_px > 40
        # the white pixels spell the label: compare with the bitmap at the same scale
        ink = (disc == 255).all(0)
        ys, xs = torch.nonzero(ink, as_tuple=True)
        box = ink[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
        scale = box.shape[0] // 7
        bitmap = text_mask(label, scale)
        cols = torch.nonzero(bitmap.any(0)).flatten()
        assert torch.equal(box, bitmap[:, cols.min() : cols.max() + 1])
        assert scale >= 2, "labels of up to four digits must be drawn at least 2 px per font pixel at 640x480"
    # outside the marker nothing changed
    assert (out[:, :, 200:, :400] == 90).all()
    assert torch.equal(frames, torch.full_like(frames, 90)), "input must not be modified"


def test_marker_inputs_are_checked():
    with pytest.raises(InputError):
        draw_markers(torch.zeros(1, 3, 50, 50), [1], torch.zeros(1, 3))
    with pytest.raises(InputError):
        draw_markers(torch.zeros(2, 3, 50, 50, dtype=torch.uint8), [1], torch.zeros(2, 3))
    with pytest.raises(InputError):
        text_mask("-3", 1)


def test_marker_radius_follows_the_preset_setting(tmp_path):
    import json

    from seetrek_torch.errors import ConfigError
    from seetrek_torch.encoding.presets import load_preset

    frames = torch.zeros(1, 3, 200, 300, dtype=torch.uint8)
    colour = torch.tensor([[1.0, 0.0, 0.0]])
    small = (draw_markers(frames, [7], colour)[0, 0] == 255).sum()
    large = (draw_markers(frames, [7], colour, radius_fraction=0.14)[0, 0] == 255).sum()
    assert large > 3 * small  # the red disc's area grows with the radius squared
    preset = json.loads(json.dumps(load_preset("default")))
    preset["marker"] = {"radius_fraction": 0.5}
    path = tmp_path / "big.json"
    path.write_text(json.dumps(preset))
    with pytest.raises(ConfigError, match="marker"):
        load_preset(path)

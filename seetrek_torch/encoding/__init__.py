"""Stage 3, spatiotemporal encoding: trajectory colours, frame markers, BEV and 3D plots, the prompt and its presets."""

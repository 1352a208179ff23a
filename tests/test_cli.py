"""The seetrek command line on real files."""

import argparse
import json
import subprocess
import sys

import pytest

from seetrek_torch import PROFILES, ConfigError, SeeTrekConfig
from seetrek_torch.cli import _add_settings, _settings, main


def test_cli_writes_outputs_and_reports_bad_files(built_detector, walk_video, corrupt_video, tmp_path, capsys):
    out = tmp_path / "out"
    code = main([str(corrupt_video), str(walk_video), "--out", str(out), "--keyframes", "4", "--question", "Where?",
                 "--profile", "fast"])
    assert code == 1
    err = capsys.readouterr().err
    assert "corrupt.mp4" in err and "error" in err
    produced = sorted(p.name for p in (out / "walk").iterdir())
    assert len([p for p in produced if p.startswith("keyframe_")]) == 4
    for name in ("bev.png", "trajectory_3d.png", "prompt.txt", "analysis.json", "contact_sheet.png"):
        assert name in produced
    assert (out / "walk" / "prompt.txt").read_text().rstrip().endswith("Where?")
    analysis = json.loads((out / "walk" / "analysis.json").read_text())
    assert analysis["frame_indices"][:3] == [0, 8, 16] and all(analysis["detected"])  # the fast profile's interval


def test_cli_reads_folders_of_frames_each_into_a_folder_of_its_own(built_detector, walk_video, tmp_path):
    from PIL import Image

    from seetrek_torch.video import open_video

    with open_video(walk_video) as source:
        frames = source.read(list(range(0, 48)))
    scenes = [tmp_path / scene / "color" for scene in ("scene0000_00", "scene0001_00")]  # ScanNet's layout
    for color, part in zip(scenes, (frames[:24], frames[24:])):
        color.mkdir(parents=True)
        for index, frame in enumerate(part):
            Image.fromarray(frame.permute(1, 2, 0).numpy()).save(color / f"{index}.jpg")
    out = tmp_path / "out"
    assert main([*map(str, scenes), "--out", str(out), "--keyframes", "3", "--profile", "fast"]) == 0
    for name in ("scene0000_00_color", "scene0001_00_color"):  # not both "color"
        assert len(list((out / name).glob("keyframe_*.png"))) == 3


def test_cli_options_given_override_the_profile_and_the_others_keep_it():
    parser = argparse.ArgumentParser()
    _add_settings(parser)
    assert _settings(parser.parse_args(["--profile", "fast"])) == PROFILES["fast"]
    explicit = _settings(parser.parse_args(["--profile", "fast", "--interval", "4", "--keyframes", "6"]))
    assert explicit == {**PROFILES["fast"], "interval": 4, "keyframes": 6}
    assert SeeTrekConfig(**_settings(parser.parse_args([]))) == SeeTrekConfig()


def test_profiles_are_configs_with_overrides_on_top():
    assert SeeTrekConfig.profile("paper") == SeeTrekConfig()
    fast = SeeTrekConfig.profile("fast", keyframes=4)
    assert fast == SeeTrekConfig(**PROFILES["fast"], keyframes=4) and fast.interval == 8
    with pytest.raises(ConfigError, match="unknown profile 'slow'"):
        SeeTrekConfig.profile("slow")
    with pytest.raises(ConfigError, match="detection_stride"):
        SeeTrekConfig(detection_stride=0)


def test_cli_console_script_fails_on_corrupt_file(built_detector, corrupt_video, tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "seetrek_torch.cli", str(corrupt_video), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode != 0
    lines = [line for line in run.stderr.splitlines() if "corrupt.mp4" in line]
    assert lines and "Traceback" not in run.stderr


def test_help_names_the_other_commands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    printed = " ".join(capsys.readouterr().out.split())
    assert "seetrek batch MANIFEST --out DIR" in printed and "seetrek build-detector" in printed


def test_a_plain_script_finds_the_detector_that_make_built(walk_video, tmp_path):
    """README's "Use" as a script, run with the venv's python and no variable set, after make's set-up."""
    import os
    from pathlib import Path

    venv = Path(__file__).resolve().parents[1] / ".venv"
    if "SEETREK_CACHE_DIR" in os.environ or not (venv / ".installed").is_file():
        pytest.skip("not run by make's set-up (SEETREK_CACHE_DIR is set, or make has not installed the venv)")
    script = tmp_path / "use.py"
    script.write_text("import sys\nfrom seetrek_torch import SeeTrek\n"
                      "result = SeeTrek(keyframes=2)(sys.argv[1], question='Where?')\n"
                      "print(tuple(result.keyframes.shape))\n")
    environment = {key: value for key, value in os.environ.items() if not key.startswith("SEETREK_")}
    run = subprocess.run([str(venv / "bin" / "python"), str(script), str(walk_video)], capture_output=True,
                         text=True, cwd=tmp_path, env=environment, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "(2, 3, 240, 320)"

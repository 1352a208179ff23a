"""The examples, run end to end on a tiny checkpoint saved to disk, and VSI-Bench's metrics."""

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("transformers")

from tiny_hf import build  # noqa: E402
from seetrek_torch import SeeTrek  # noqa: E402
from seetrek_torch.hf import SeeTrekProcessor  # noqa: E402
from seetrek_torch.encoding.presets import config_from_preset  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _example(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, built_detector):
    """A tiny Qwen2.5-VL saved with from_pretrained files, the See&Trek preset and settings (K=4)."""
    path = tmp_path_factory.mktemp("tiny_qwen2_5_vl")
    processor, model = build("qwen2_5_vl")
    model.save_pretrained(path)
    SeeTrekProcessor(processor, SeeTrek(config_from_preset("qwen2_5_vl", keyframes=4, detector_size=320))).save_pretrained(path)
    return path


def test_run_checkpoint(checkpoint, short_videos, capsys):
    answer = _example("run_checkpoint").main(["--model", str(checkpoint), "--video", str(short_videos[0]),
                                              "--question", "How many chairs?", "--max-new-tokens", "3"])
    assert isinstance(answer, str) and "Frame " in capsys.readouterr().out


def test_train_loop(checkpoint, short_videos, analysis_cache_dir, tmp_path):
    data = tmp_path / "train.jsonl"
    data.write_text("".join(json.dumps({"video": str(v), "question": "How many chairs?", "answer": "3"}) + "\n"
                            for v in short_videos))
    losses = _example("train_loop").main(["--model", str(checkpoint), "--data", str(data), "--batch-size", "2",
                                          "--workers", "0", "--cache-dir", str(analysis_cache_dir)])
    assert len(losses) == 1 and losses[0] > 0


def test_eval_vsibench(checkpoint, short_videos, analysis_cache_dir, tmp_path):
    rows = [
        {"id": 1, "video": short_videos[0].name, "question_type": "object_counting",
         "question": "How many chair(s) are in this room?", "ground_truth": "2", "options": None},
        {"id": 2, "video": short_videos[1].name, "question_type": "object_rel_direction_easy",
         "question": "Is the sofa left or right of the table?", "ground_truth": "A", "options": ["A. left", "B. right"]},
    ]
    data = tmp_path / "vsibench.jsonl"
    data.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "predictions.jsonl"
    summary = _example("eval_vsibench").main(["--model", str(checkpoint), "--data", str(data), "--video-root",
                                              str(short_videos[0].parent), "--workers", "0", "--batch-size", "2",
                                              "--cache-dir", str(analysis_cache_dir), "--out", str(out)])
    assert set(summary) == {"object_counting", "object_rel_direction", "overall"}
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["id"] for r in records] == [1, 2] and all(r["see_trek"] for r in records)


def test_vsibench_metrics():
    vsi = _example("eval_vsibench")
    assert vsi.mean_relative_accuracy(10.0, 10.0) == 1.0
    assert vsi.mean_relative_accuracy(12.0, 10.0) == 0.6  # 20% off: within 1 - t for t = 0.50 ... 0.75
    assert vsi.mean_relative_accuracy(30.0, 10.0) == 0.0
    assert vsi.score("room_size_estimation", "12.", 10) == 0.6 and vsi.score("object_counting", "many", 3) == 0.0
    assert vsi.score("route_planning", "B. Turn left", "B") == 1.0 and vsi.score("route_planning", "C", "B") == 0.0
    assert vsi.vsibench_question({"question_type": "route_planning", "question": "Q?", "options": ["A. x", "B. y"]}) \
        == "Q?\nOptions:\nA. x\nB. y\nAnswer with the option's letter from the given choices directly."
    summary = vsi.summarize([{"question_type": "object_rel_direction_hard", "score": 1.0},
                             {"question_type": "object_rel_direction_easy", "score": 0.0},
                             {"question_type": "object_counting", "score": 1.0}])
    assert summary == {"object_counting": 1.0, "object_rel_direction": 0.5, "overall": 0.75}

"""SeeTrekProcessor with real transformers processors and tiny random models, per model family."""

import importlib
import json
import re
import sys

import pytest
import torch
from PIL import Image

pytest.importorskip("transformers")

from tiny_hf import FAMILIES, build, end_of_turn, make_tokenizer, model_type, placeholder_count, placeholder_ids  # noqa: E402
from seetrek_torch import SeeTrek  # noqa: E402
from seetrek_torch.errors import ConfigError, InputError, MissingDependencyError  # noqa: E402
from seetrek_torch.hf import SeeTrekProcessor, answer_labels, build_messages, openai_messages, preset_for_processor  # noqa: E402
from seetrek_torch.hf.timing import seconds_per_temporal_patch  # noqa: E402
from seetrek_torch.encoding.presets import config_from_preset, load_preset  # noqa: E402

QUESTIONS = ["How many chairs are in the room?", "What is the distance between the sofa and the table?"]
# small test settings: K=4 as in the tests of the pipeline, the detector at 320 for 160x120 frames
SETTINGS = dict(keyframes=4, detector_size=320)


@pytest.fixture(scope="module", params=FAMILIES)
def family(request):
    processor, model = build(request.param)
    return request.param, processor, model


@pytest.fixture(scope="module")
def wrapped(family, built_detector, analysis_cache_dir):
    name, processor, _ = family
    return SeeTrekProcessor(processor, SeeTrek(config_from_preset(name, **SETTINGS)), cache_dir=analysis_cache_dir)


@pytest.fixture(scope="module")
def results(wrapped, short_videos):
    return [wrapped.encode(video) for video in short_videos]


def _pil(image: torch.Tensor) -> Image.Image:
    return Image.fromarray(image.permute(1, 2, 0).numpy())


def test_family_presets_are_chosen_from_the_model_type_and_the_processor(family, wrapped):
    name, processor, model = family
    assert model.config.model_type == model_type(name)
    assert preset_for_processor(processor, model.config.model_type) == name
    by_class = load_preset(name)["processor_classes"]
    assert preset_for_processor(processor) == (name if by_class else "default")  # a shared class claims nothing
    assert wrapped.preset == load_preset(name)
    chosen = SeeTrekProcessor(processor, model_type=model.config.model_type)
    assert chosen.preset == load_preset(name) and chosen.seetrek.config.keyframes == 8  # the paper's K


def test_batch_runs_forward_and_generate(family, wrapped, short_videos):
    name, processor, model = family
    # the prompts' point lists differ by a few tokens: a much longer second question makes padding certain
    long_question = QUESTIONS[1] + " Answer in metres and name the objects that set the scale."
    batch = wrapped(videos=short_videos, text=[QUESTIONS[0], long_question])
    mask = batch["attention_mask"]
    assert batch["input_ids"].shape[0] == 2 and (mask[:, 0] == 0).any() and mask[:, -1].all()  # left-padded
    placeholders = sum(int((batch["input_ids"] == i).sum()) for i in placeholder_ids(processor))
    assert placeholders == placeholder_count(name, processor, batch)
    with torch.no_grad():
        logits = model(**batch).logits
    assert logits.shape[:2] == batch["input_ids"].shape and torch.isfinite(logits).all()
    generated = model.generate(**batch, max_new_tokens=3, do_sample=False)
    assert generated.shape == (2, batch["input_ids"].shape[1] + 3)


def test_pixels_are_the_processors_own_on_the_same_images(family, wrapped, results):
    """The K + 2 uint8 images reach the processor unchanged: the same pixels as the processor's own call on PIL
    images, with the same text and timing arguments."""
    name, processor, _ = family
    result = results[0]
    batch = wrapped([result], [QUESTIONS[0]])
    messages = wrapped.messages(result, QUESTIONS[0])
    text = processor.apply_chat_template([messages], tokenize=False, add_generation_prompt=True)
    blocks = messages[0]["content"]
    images = [_pil(b["image"]) for b in blocks if b["type"] == "image"]
    videos = [[_pil(frame) for frame in b["video"]] for b in blocks if b["type"] == "video"]
    reference = processor(text=text, images=[images], videos=videos or None, return_tensors="pt",
                          **wrapped.processor_kwargs([result]))
    pixel_keys = [k for k in reference if k.startswith("pixel_values")]
    assert pixel_keys and sorted(pixel_keys) == sorted(k for k in batch if k.startswith("pixel_values"))
    for key in pixel_keys:
        assert torch.equal(batch[key], reference[key]), key
    expected = len(result.images()) if wrapped.preset["frames_as"] == "images" else 2
    assert len(images) == expected
    if videos:
        assert len(videos[0]) == len(result.keyframes) * wrapped.preset.get("frames_per_keyframe", 1)


def test_messages_give_the_same_inputs_through_apply_chat_template(family, wrapped, results):
    _, processor, _ = family
    ours = wrapped([results[1]], [QUESTIONS[1]])
    theirs = processor.apply_chat_template(
        wrapped.messages(results[1], QUESTIONS[1]), tokenize=True, return_dict=True, add_generation_prompt=True,
        return_tensors="pt", processor_kwargs=wrapped.processor_kwargs([results[1]]))
    assert sorted(ours) == sorted(theirs)
    for key in ours:
        if key != "second_per_grid_ts":  # set from the keyframes' times (test_qwen2_5_vl_positions_follow...)
            assert torch.equal(ours[key], theirs[key]), key


def test_answers_become_labels_on_the_answer_tokens_only(family, wrapped, results):
    _, processor, model = family
    batch = wrapped(results, QUESTIONS, answers=["3", "2.5 meters"])
    for row, answer in enumerate(["3", "2.5 meters"]):
        kept = batch["labels"][row][batch["labels"][row] != -100]
        # a generation prompt may end before the space its template writes ("ASSISTANT: 3")
        assert processor.tokenizer.decode(kept).lstrip().startswith(answer + end_of_turn(family[0]))
    assert torch.isfinite(model(**batch).loss)


def test_prompt_holds_points_and_question(wrapped, results):
    result = results[0]
    text = wrapped.messages(result, "Where is the cat?")[0]["content"][-1]["text"]
    assert text.endswith("\nWhere is the cat?") and f"Frame {int(result.keyframe_indices[0])}: (" in text
    assert wrapped.messages(result)[0]["content"][-1]["text"] == result.prompt


def test_save_and_load_keep_the_processor_and_preset(family, wrapped, results, tmp_path):
    wrapped.save_pretrained(tmp_path)
    loaded = SeeTrekProcessor.from_pretrained(tmp_path)
    assert type(loaded.processor) is type(wrapped.processor) and loaded.preset == wrapped.preset
    assert loaded.seetrek.config.keyframes == 4 and loaded.seetrek.config.detector_size == 320
    a, b = wrapped([results[0]], [QUESTIONS[0]]), loaded([results[0]], [QUESTIONS[0]])
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_generic_processor_takes_images(built_detector, results):
    """A processor without a preset of its own (LLaVA-1.5) gets the default preset: K + 2 images."""
    from transformers import CLIPImageProcessor, LlavaProcessor

    tokenizer = make_tokenizer(["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<image>"])
    processor = LlavaProcessor(image_processor=CLIPImageProcessor(size={"shortest_edge": 28}, crop_size=28),
                               tokenizer=tokenizer, patch_size=14, vision_feature_select_strategy="full",
                               chat_template=build("internvl3")[0].chat_template.replace("<IMG_CONTEXT>", "<image>"))
    wrapped = SeeTrekProcessor(processor, SeeTrek(**SETTINGS))
    assert wrapped.preset == load_preset("default")
    batch = wrapped([results[0]], [QUESTIONS[0]])
    assert batch["pixel_values"].shape == (len(results[0].images()), 3, 28, 28)
    assert int((batch["input_ids"] == processor.image_token_id).sum()) == len(results[0].images()) * 4


def test_bad_arguments_raise_clear_errors(built_detector, results):
    processor, _ = build("qwen2_5_vl")
    with pytest.raises(ConfigError, match="ProcessorMixin"):
        SeeTrekProcessor(processor.tokenizer)
    with pytest.raises(ConfigError, match="preset 'default'"):
        SeeTrekProcessor(processor, SeeTrek(**SETTINGS), preset="qwen2_5_vl")
    from transformers import CLIPImageProcessor, LlavaProcessor

    images_only = LlavaProcessor(image_processor=CLIPImageProcessor(), tokenizer=make_tokenizer(["<|endoftext|>", "<image>"]),
                                 chat_template="{{ messages }}")
    with pytest.raises(ConfigError, match="no video processor"):
        SeeTrekProcessor(images_only, preset="qwen2_5_vl")
    images_only.chat_template = None
    with pytest.raises(ConfigError, match="chat template"):
        SeeTrekProcessor(images_only)
    wrapped = SeeTrekProcessor(processor, SeeTrek(config_from_preset("qwen2_5_vl", **SETTINGS)))
    with pytest.raises(InputError, match="2 videos need as many questions"):
        wrapped(results, ["only one question"])
    with pytest.raises(InputError, match="do not match"):
        answer_labels(torch.ones(2, 5, dtype=torch.long), torch.ones(2, 5), [[1]])


def test_answer_labels_follow_the_attention_mask():
    ids = torch.tensor([[0, 0, 5, 6, 7], [5, 8, 9, 0, 0]])
    mask = torch.tensor([[0, 0, 1, 1, 1], [1, 1, 1, 0, 0]])
    labels = answer_labels(ids, mask, [[6, 7], [9]])
    assert labels.tolist() == [[-100, -100, -100, 6, 7], [-100, -100, 9, -100, -100]]
    with pytest.raises(Exception, match="does not end with its answer"):
        answer_labels(ids, mask, [[7, 7], [9]])


def test_messages_put_images_before_the_text(results):
    preset = load_preset("internvl3")
    content = build_messages(results[0], preset, "q")[0]["content"]
    assert [b["type"] for b in content] == ["image"] * 6 + ["text"]
    assert content[0]["image"] is not None and content[0]["image"].dtype == torch.uint8
    video = build_messages(results[0], load_preset("qwen2_5_vl"))[0]["content"]
    assert [b["type"] for b in video] == ["video", "image", "image", "text"]
    assert video[0]["video"] is results[0].keyframes


def test_importing_without_transformers_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)
    for name in [name for name in sys.modules if name == "seetrek_torch.hf" or name.startswith("seetrek_torch.hf.")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(MissingDependencyError, match=r"seetrek_torch\[hf\]"):
        importlib.import_module("seetrek_torch.hf")


def test_presets_ship_validate_and_size_the_images(built_detector, short_videos, analysis_cache_dir, tmp_path):
    from seetrek_torch.pipeline.cache import AnalysisCache, encode_cached
    from seetrek_torch.encoding.presets import available_presets

    assert set(FAMILIES) | {"default"} <= set(available_presets())
    for name in available_presets():
        preset = load_preset(name)
        assert config_from_preset(name).preset == name and preset["frames_as"] in ("images", "video")
    small = {**load_preset("default"), "frame_size": 96, "plot_size": [64, 80]}
    path = tmp_path / "small.json"
    path.write_text(json.dumps(small))
    result = encode_cached(SeeTrek(config_from_preset(path, **SETTINGS)), short_videos[0], "q",
                           cache=AnalysisCache(analysis_cache_dir))
    assert result.keyframes.shape[-2:] == (72, 96) and result.bev.shape == (3, 64, 80)
    for bad, match in [({"frame_size": 8}, "frame_size"), ({"plot_size": [64]}, "plot_size"),
                       ({"selection": {"keyframes": 0}}, "selection"), ({"selection": {"k": 4}}, "selection"),
                       ({"frames": "video"}, "unknown key"), ({"processor_kwargs": []}, "processor_kwargs"),
                       ({"frames_per_keyframe": 0}, "frames_per_keyframe"), ({"model_types": "qwen3_vl"}, "model_types")]:
        path.write_text(json.dumps({**small, **bad}))
        with pytest.raises(ConfigError, match=match):
            load_preset(path)
    assert config_from_preset("qwen2_5_vl", keyframes=16).keyframes == 16


def _family_run(name, short_videos, analysis_cache_dir):
    """(wrapped processor, model, results, batch) of both short videos through a family's preset."""
    processor, model = build(name)
    wrapped = SeeTrekProcessor(processor, SeeTrek(config_from_preset(name, **SETTINGS)), cache_dir=analysis_cache_dir)
    results = [wrapped.encode(video) for video in short_videos]
    return wrapped, model, results, wrapped(results, QUESTIONS)


def test_qwen2_5_vl_temporal_positions_follow_the_keyframes_times(built_detector, short_videos, analysis_cache_dir):
    """The model's temporal positions of the keyframes' video, read back in seconds, are the keyframes' times."""
    wrapped, model, results, batch = _family_run("qwen2_5_vl", short_videos, analysis_cache_dir)
    patch = wrapped.processor.video_processor.temporal_patch_size
    expected = [seconds_per_temporal_patch(result, patch) for result in results]
    assert batch["second_per_grid_ts"].tolist() == pytest.approx(expected)
    positions, _ = model.model.get_rope_index(
        batch["input_ids"], batch["mm_token_type_ids"], batch.get("image_grid_thw"), batch["video_grid_thw"],
        batch["second_per_grid_ts"], batch["attention_mask"])
    per_second = model.config.vision_config.tokens_per_second
    for row, result in enumerate(results):
        video = batch["input_ids"][row] == wrapped.processor.video_token_id
        temporal = positions[0, row][video].unique()
        assert temporal.numel() == len(result.keyframes) // patch
        times = result.keyframe_indices.double() / result.analysis.fps
        centres = times.reshape(-1, patch).mean(dim=1)  # the patches' times, first to last
        span = float(temporal[-1] - temporal[0]) / per_second
        assert abs(span - float(centres[-1] - centres[0])) <= 1 / per_second  # positions are whole steps


def test_qwen3_vl_writes_each_keyframes_timestamp(built_detector, short_videos, analysis_cache_dir):
    """Each keyframe is a temporal patch of its own, preceded by its time in seconds as the processor writes it."""
    wrapped, _, results, batch = _family_run("qwen3_vl", short_videos, analysis_cache_dir)
    assert wrapped.preset["frames_per_keyframe"] == wrapped.processor.video_processor.temporal_patch_size
    for row, result in enumerate(results):
        text = wrapped.tokenizer.decode(batch["input_ids"][row])
        seconds = (result.keyframe_indices.double() / result.analysis.fps).tolist()
        assert re.findall(r"<(\d+\.\d) seconds>", text) == [f"{t:.1f}" for t in seconds]
        assert float(seconds[-1]) > 0.5  # the walk's keyframes lie apart in time, not 1/24 s


def test_video_presets_pass_the_keyframes_times_and_image_presets_none(family, wrapped, results):
    name, _, _ = family
    kwargs = wrapped.processor_kwargs(results)
    if wrapped.preset["frames_as"] == "video":
        assert kwargs["do_sample_frames"] is False
        metadata = kwargs["video_metadata"]
        assert [m["frames_indices"] for m in metadata] == [
            r.keyframe_indices.repeat_interleave(wrapped.preset.get("frames_per_keyframe", 1)).tolist() for r in results]
        assert all(m["fps"] == r.analysis.fps and m["total_num_frames"] == r.analysis.num_frames
                   for m, r in zip(metadata, results))
    else:
        assert "video_metadata" not in kwargs and "do_sample_frames" not in kwargs


def test_openai_messages_hold_the_images_as_png_data_urls_then_the_prompt(results):
    import base64

    from seetrek_torch.encoding.png import decode_png

    result = results[0]
    (message,) = openai_messages(result, "Where is the cat?")
    parts = message["content"]
    assert message["role"] == "user" and [p["type"] for p in parts] == ["image_url"] * len(result.images()) + ["text"]
    for part, image in zip(parts, result.images()):
        prefix, data = part["image_url"]["url"].split(",", 1)
        assert prefix == "data:image/png;base64" and torch.equal(decode_png(base64.b64decode(data)), image)  # lossless
    assert parts[-1]["text"] == build_messages(result, load_preset("default"), "Where is the cat?")[0]["content"][-1]["text"]
    assert openai_messages(result)[0]["content"][-1]["text"] == result.prompt


def test_kimi_k25_writes_each_keyframes_timestamp(built_detector, short_videos, analysis_cache_dir):
    """Each keyframe is a 4-frame chunk of its own, preceded by its time as HH:MM:SS.mmm."""
    wrapped, _, results, batch = _family_run("kimi_k25", short_videos, analysis_cache_dir)
    for row, result in enumerate(results):
        text = wrapped.tokenizer.decode(batch["input_ids"][row])
        stamps = re.findall(r"(\d\d):(\d\d):(\d\d)\.(\d{3})<\|media_begin\|>video", text)
        seconds = [3600 * int(h) + 60 * int(m) + int(s) + int(ms) / 1000 for h, m, s, ms in stamps]
        truth = (result.keyframe_indices.double() / result.analysis.fps).tolist()
        assert seconds == pytest.approx(truth, abs=0.0011)  # the processor truncates to milliseconds

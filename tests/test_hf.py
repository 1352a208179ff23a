"""SeeTrekProcessor with real transformers processors and tiny random models, per model family."""

import importlib
import json
import sys

import pytest
import torch
from PIL import Image

pytest.importorskip("transformers")

from tiny_hf import FAMILIES, build, make_tokenizer, placeholder_count, placeholder_ids  # noqa: E402
from seetrek_torch import SeeTrek  # noqa: E402
from seetrek_torch.errors import ConfigError, InputError, MissingDependencyError  # noqa: E402
from seetrek_torch.hf import SeeTrekProcessor, answer_labels, build_messages, preset_for_processor  # noqa: E402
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


def test_family_presets_are_chosen_from_the_processor(family, wrapped):
    name, processor, _ = family
    assert preset_for_processor(processor) == name
    assert wrapped.preset == load_preset(name)
    assert SeeTrekProcessor(processor).seetrek.config.keyframes == 8  # the preset's selection: the paper's K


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
    """The K + 2 uint8 images reach the processor unchanged: the same pixels as from PIL images."""
    name, processor, _ = family
    result = results[0]
    batch = wrapped([result], [QUESTIONS[0]])
    images = [_pil(image) for image in result.images()]
    kwargs = dict(wrapped.preset.get("processor_kwargs", {}), return_tensors="pt")
    if wrapped.preset["frames_as"] == "video":
        text = processor.video_token + processor.image_token * 2
        reference = processor(text=[text], images=[images[-2:]], videos=[images[:-2]], **kwargs)
    else:
        reference = processor(text=[processor.image_token * len(images)], images=[images], **kwargs)
    pixel_keys = [k for k in reference if k.startswith("pixel_values")]
    assert pixel_keys and sorted(pixel_keys) == sorted(k for k in batch if k.startswith("pixel_values"))
    for key in pixel_keys:
        assert torch.equal(batch[key], reference[key]), key
    expected = len(result.images()) if wrapped.preset["frames_as"] == "images" else 2
    assert sum(1 for b in wrapped.messages(result)[0]["content"] if b["type"] == "image") == expected


def test_messages_give_the_same_inputs_through_apply_chat_template(family, wrapped, results):
    _, processor, _ = family
    ours = wrapped([results[1]], [QUESTIONS[1]])
    theirs = processor.apply_chat_template(
        wrapped.messages(results[1], QUESTIONS[1]), tokenize=True, return_dict=True, add_generation_prompt=True,
        return_tensors="pt", processor_kwargs=dict(wrapped.preset.get("processor_kwargs", {})))
    assert sorted(ours) == sorted(theirs)
    for key in ours:
        assert torch.equal(ours[key], theirs[key]), key


def test_answers_become_labels_on_the_answer_tokens_only(family, wrapped, results):
    _, processor, model = family
    batch = wrapped(results, QUESTIONS, answers=["3", "2.5 meters"])
    for row, answer in enumerate(["3", "2.5 meters"]):
        kept = batch["labels"][row][batch["labels"][row] != -100]
        assert processor.tokenizer.decode(kept).startswith(answer + "<|im_end|>")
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
                       ({"frames": "video"}, "unknown key"), ({"processor_kwargs": []}, "processor_kwargs")]:
        path.write_text(json.dumps({**small, **bad}))
        with pytest.raises(ConfigError, match=match):
            load_preset(path)
    assert config_from_preset("qwen2_5_vl", keyframes=16).keyframes == 16

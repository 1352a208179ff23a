"""Real transformers processors and randomly initialised tiny models, built offline in-process.

Each family gets a byte-level BPE tokenizer trained with ``tokenizers`` on a few sentences plus the
special tokens its processor needs, a chat template shaped like the checkpoint's own (vision blocks
first, as See&Trek sends them), small image and video processors, and a model of one or two layers.
"""

from __future__ import annotations

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    GotOcr2ImageProcessor,
    InternVLConfig,
    InternVLForConditionalGeneration,
    InternVLProcessor,
    InternVLVideoProcessor,
    LlavaOnevisionConfig,
    LlavaOnevisionForConditionalGeneration,
    LlavaOnevisionImageProcessor,
    LlavaOnevisionProcessor,
    LlavaOnevisionVideoProcessor,
    PreTrainedTokenizerFast,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2VLConfig,
    Qwen2VLForConditionalGeneration,
    Qwen2VLImageProcessor,
    Qwen2VLProcessor,
    Qwen2VLVideoProcessor,
)

FAMILIES = ("qwen2_5_vl", "qwen2_vl", "llava_onevision", "internvl3")

_CORPUS = [
    "Each video frame has its serial number in the top-right corner.",
    "The highlight color mark of frame matches the color in the spatial map, indicating its position.",
    "Both 2D (bird's-eye) and 3D views illustrate the camera's spatial trajectory, with color encoding time progression.",
    "Points represent the camera's relative positions; the number of points reflects only spatial relationships.",
    "Frame 12: (0.10, -0.25, 0.80); Frame 40: (1.00, 0.00, -0.50)",
    "How many chairs are in the room? What is the distance between the sofa and the table? 3 2.5 meters",
]
_CHAT = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
_SIZE, _PATCH = 32, 8  # LLaVA-OneVision and InternVL tiles: 32x32 pixels of 8x8 patches


def _template(image: str, video: str) -> str:
    """A ChatML template (Qwen2-style) whose image and video blocks render as ``image`` and ``video``."""
    return (
        "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% if m['content'] is string %}{{ m['content'] }}"
        "{% else %}{% for c in m['content'] %}{% if c['type'] == 'image' %}" + image +
        "{% elif c['type'] == 'video' %}" + video + "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}"
        "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
    )


def make_tokenizer(special: list[str], named: dict[str, str] | None = None) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer trained on a few sentences, with ``special`` as unsplittable tokens."""
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=special, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tokenizer.train_from_iterator(_CORPUS, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, extra_special_tokens=named,
                                   pad_token="<|endoftext|>", eos_token="<|im_end|>")


def _text_config(tokenizer, **extra) -> dict:
    return dict(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=1,
                num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=4096,
                bos_token_id=None, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id, **extra)


def _qwen(processor_cls, config_cls, model_cls, vision: dict):
    tokenizer = make_tokenizer(_CHAT + ["<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"])
    # about 12k pixels per image and frame keep the token count small
    size = {"shortest_edge": 56 * 56, "longest_edge": 28 * 28 * 16}
    processor = processor_cls(
        image_processor=Qwen2VLImageProcessor(size=size),
        video_processor=Qwen2VLVideoProcessor(size=size),
        tokenizer=tokenizer,
        chat_template=_template("<|vision_start|><|image_pad|><|vision_end|>", "<|vision_start|><|video_pad|><|vision_end|>"),
    )
    rope = {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [4, 6, 6]}  # sums to head_dim / 2
    config = config_cls(
        text_config=_text_config(tokenizer, rope_parameters=rope),
        vision_config=vision,
        image_token_id=processor.image_token_id,
        video_token_id=processor.video_token_id,
        vision_start_token_id=tokenizer.convert_tokens_to_ids("<|vision_start|>"),
        vision_end_token_id=tokenizer.convert_tokens_to_ids("<|vision_end|>"),
    )
    return processor, model_cls(config)


def _qwen2_5_vl():
    vision = dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                  fullatt_block_indexes=[0], window_size=112)
    return _qwen(Qwen2_5_VLProcessor, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, vision)


def _qwen2_vl():
    vision = dict(depth=1, embed_dim=32, hidden_size=64, mlp_ratio=2, num_heads=2)
    return _qwen(Qwen2VLProcessor, Qwen2VLConfig, Qwen2VLForConditionalGeneration, vision)


def _llava_onevision():
    tokenizer = make_tokenizer(_CHAT + ["<image>", "<video>"])
    pinpoints = [[_SIZE, _SIZE], [_SIZE, 2 * _SIZE], [2 * _SIZE, _SIZE], [2 * _SIZE, 2 * _SIZE]]
    processor = LlavaOnevisionProcessor(
        image_processor=LlavaOnevisionImageProcessor(size={"height": _SIZE, "width": _SIZE}, image_grid_pinpoints=pinpoints),
        video_processor=LlavaOnevisionVideoProcessor(size={"height": _SIZE, "width": _SIZE}),
        tokenizer=tokenizer,
        num_image_tokens=(_SIZE // _PATCH) ** 2,
        vision_feature_select_strategy="full",
        chat_template=_template("<image>\n", "<video>\n"),
    )
    config = LlavaOnevisionConfig(
        text_config=_text_config(tokenizer, model_type="qwen2"),
        vision_config=dict(model_type="siglip_vision_model", hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, image_size=_SIZE, patch_size=_PATCH),
        image_token_index=processor.image_token_id,
        video_token_index=processor.video_token_id,
        vision_feature_select_strategy="full",
        vision_feature_layer=-1,
        image_grid_pinpoints=pinpoints,
    )
    return processor, LlavaOnevisionForConditionalGeneration(config)


def _internvl3():
    named = {"start_image_token": "<img>", "end_image_token": "</img>", "context_image_token": "<IMG_CONTEXT>",
             "video_token": "<video>"}
    tokenizer = make_tokenizer(_CHAT + list(named.values()), named)
    seq = (_SIZE // _PATCH) ** 2 // 4  # tokens per tile after the 0.5 pixel shuffle
    processor = InternVLProcessor(
        image_processor=GotOcr2ImageProcessor(size={"height": _SIZE, "width": _SIZE}, crop_to_patches=True, max_patches=2),
        video_processor=InternVLVideoProcessor(size={"height": _SIZE, "width": _SIZE}),
        tokenizer=tokenizer,
        image_seq_length=seq,
        chat_template=_template("<IMG_CONTEXT>\n", "<video>\n"),
    )
    config = InternVLConfig(
        text_config=_text_config(tokenizer, model_type="qwen2"),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=[_SIZE, _SIZE], patch_size=[_PATCH, _PATCH]),
        image_token_id=processor.image_token_id,
        image_seq_length=seq,
        downsample_ratio=0.5,
    )
    return processor, InternVLForConditionalGeneration(config)


_BUILDERS = {"qwen2_5_vl": _qwen2_5_vl, "qwen2_vl": _qwen2_vl, "llava_onevision": _llava_onevision, "internvl3": _internvl3}


def build(family: str):
    """``(processor, model)`` of a family in FAMILIES; the model is in eval mode, seeded."""
    torch.manual_seed(0)
    processor, model = _BUILDERS[family]()
    return processor, model.eval()


def placeholder_count(family: str, processor, batch) -> int:
    """The number of image and video placeholder tokens the processor's outputs call for."""
    if family.startswith("qwen"):
        merge = processor.image_processor.merge_size ** 2
        grids = [batch[k] for k in ("image_grid_thw", "video_grid_thw") if k in batch]
        return int(sum(int(g.prod(-1).sum()) for g in grids)) // merge
    if family == "llava_onevision":
        per_image = processor.num_image_tokens + 1  # multi-image: the base features and one newline each
        images = int(batch["batch_num_images"].sum()) if "pixel_values" in batch else 0
        tokens = images * per_image
        if "pixel_values_videos" in batch:
            side = -(-int(processor.num_image_tokens ** 0.5) // 2)  # 2x2 pooling, rounded up
            b, frames = batch["pixel_values_videos"].shape[:2]
            tokens += b * (frames * side * side + 1)
        return tokens
    return int(batch["pixel_values"].shape[0]) * processor.image_seq_length  # InternVL: one row per tile


def placeholder_ids(processor) -> list[int]:
    """Token ids of the image and video placeholders."""
    ids = [processor.image_token_id, getattr(processor, "video_token_id", None)]
    return [i for i in ids if i is not None]

"""Real transformers processors and randomly initialised tiny models, built offline in-process.

Each family gets a byte-level BPE tokenizer trained with ``tokenizers`` on a few sentences plus the
special tokens its processor needs, a chat template shaped like the checkpoint's own (vision blocks
first, as See&Trek sends them, unless the checkpoint's template reorders them), small image and video
processors, and a model of one layer.

The video processors keep their classes' defaults: Qwen3-VL's, GLM-4.1V's and Kimi-K2.5's sample frames
(``do_sample_frames=True``) unless a call passes ``do_sample_frames=False``, as the checkpoints' do.
SmolVLM's processor needs the ``num2words`` package.
"""

from __future__ import annotations

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    Exaone4_5_Processor,
    Gemma3Config,
    Gemma3ForConditionalGeneration,
    Gemma3ImageProcessor,
    Gemma3Processor,
    Glm4vConfig,
    Glm4vForConditionalGeneration,
    Glm4vImageProcessor,
    Glm4vProcessor,
    Glm4vVideoProcessor,
    GotOcr2ImageProcessor,
    InternVLConfig,
    InternVLForConditionalGeneration,
    InternVLProcessor,
    InternVLVideoProcessor,
    Kimi_K25Config,
    Kimi_K25ForConditionalGeneration,
    Kimi_K25ImageProcessor,
    Kimi_K25Processor,
    Kimi_K25VideoProcessor,
    LlavaNextImageProcessor,
    LlavaNextVideoConfig,
    LlavaNextVideoForConditionalGeneration,
    LlavaNextVideoProcessor,
    LlavaNextVideoVideoProcessor,
    LlavaOnevision15Config,
    LlavaOnevision15ForConditionalGeneration,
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
    Qwen3VLConfig,
    Qwen3VLForConditionalGeneration,
    Qwen3VLProcessor,
    Qwen3VLVideoProcessor,
    SmolVLMConfig,
    SmolVLMForConditionalGeneration,
    SmolVLMImageProcessor,
    SmolVLMProcessor,
    SmolVLMVideoProcessor,
)

FAMILIES = ("qwen2_5_vl", "qwen2_vl", "llava_onevision", "internvl3", "qwen3_vl", "llava_next_video",
            "llava_onevision1_5", "glm4v", "smolvlm", "gemma3", "kimi_k25")

_CORPUS = [
    "Each video frame has its serial number in the top-right corner.",
    "The highlight color mark of frame matches the color in the spatial map, indicating its position.",
    "Both 2D (bird's-eye) and 3D views illustrate the camera's spatial trajectory, with color encoding time progression.",
    "Points represent the camera's relative positions; the number of points reflects only spatial relationships.",
    "Frame 12: (0.10, -0.25, 0.80); Frame 40: (1.00, 0.00, -0.50)",
    "How many chairs are in the room? What is the distance between the sofa and the table? 3 2.5 meters",
]
_CHAT = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
_QWEN_VISION = ["<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]
_SIZE, _PATCH = 32, 8  # fixed-size families' tiles and frames: 32x32 pixels of 8x8 patches


def _template(image: str, video: str, system: str | None = None) -> str:
    """A ChatML template (Qwen2-style) whose image and video blocks render as ``image`` and ``video``.

    ``system``: the default system turn written when the conversation has none.
    """
    head = ("{% if messages[0]['role'] != 'system' %}<|im_start|>system\n" + system + "<|im_end|>\n{% endif %}"
            if system else "")
    return head + (
        "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% if m['content'] is string %}{{ m['content'] }}"
        "{% else %}{% for c in m['content'] %}{% if c['type'] == 'image' %}" + image +
        "{% elif c['type'] == 'video' %}" + video + "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}"
        "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
    )


def make_tokenizer(special: list[str], named: dict[str, str] | None = None, pad: str = "<|endoftext|>",
                   eos: str = "<|im_end|>", bos: str | None = None) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer trained on a few sentences, with ``special`` as unsplittable tokens.

    ``named`` become attributes (``tokenizer.image_token``...); a ``bos`` is prepended to every
    encoding, as Gemma's and Llama's tokenizers do.
    """
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=special, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tokenizer.train_from_iterator(_CORPUS, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, extra_special_tokens=named, pad_token=pad,
                                   eos_token=eos, bos_token=bos, add_bos_token=bos is not None)


def _text_config(tokenizer, **extra) -> dict:
    return {**dict(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=1,
                   num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=4096,
                   bos_token_id=None, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id),
            **extra}


def _pixels(factor: int) -> dict:
    """Qwen-style ``size`` (pixel budgets) for ``factor``-pixel tokens: 4 to 16 tokens per image."""
    return {"shortest_edge": (2 * factor) ** 2, "longest_edge": 16 * factor ** 2}


def _qwen(processor_cls, config_cls, model_cls, vision: dict, text: dict | None = None, patch: int = 14,
          temporal: int = 2, video_cls=Qwen2VLVideoProcessor, system: str | None = None):
    """A Qwen-VL style family: grid_thw patches of ``patch`` pixels, 2x2 merged, ``temporal`` frames each."""
    tokenizer = make_tokenizer(_CHAT + _QWEN_VISION)
    grid = dict(size=_pixels(2 * patch), patch_size=patch, merge_size=2, temporal_patch_size=temporal)
    processor = processor_cls(
        image_processor=Qwen2VLImageProcessor(**grid),
        video_processor=video_cls(**grid),
        tokenizer=tokenizer,
        chat_template=_template("<|vision_start|><|image_pad|><|vision_end|>",
                                "<|vision_start|><|video_pad|><|vision_end|>", system),
    )
    if text is None:  # 3D M-RoPE
        text = dict(rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                     "mrope_section": [4, 6, 6]})  # sums to head_dim / 2
    config = config_cls(
        text_config=_text_config(tokenizer, **text),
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


def _qwen3_vl():
    # 16-pixel patches; "<t seconds>" before each temporal patch's tokens, from the video metadata
    vision = dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64, patch_size=16,
                  spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=16, deepstack_visual_indexes=[0])
    text = dict(head_dim=32, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                              "mrope_section": [4, 6, 6], "mrope_interleaved": True})
    return _qwen(Qwen3VLProcessor, Qwen3VLConfig, Qwen3VLForConditionalGeneration, vision, text, patch=16,
                 video_cls=Qwen3VLVideoProcessor)


def _llava_onevision1_5():
    # transformers has no processor of its own for it: AutoProcessor's choice for model_type llava_onevision1_5
    # is Exaone4_5_Processor. Its RICE-ViT embeds 2D patches, so one frame per temporal patch.
    vision = dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64, patch_size=14,
                  spatial_merge_size=2)
    return _qwen(Exaone4_5_Processor, LlavaOnevision15Config, LlavaOnevision15ForConditionalGeneration, vision,
                 dict(model_type="qwen3", head_dim=32), temporal=1, system="You are a helpful assistant.")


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


# LLaVA-NeXT-Video's template (Vicuna turns): all images first, then the videos, then the text
_VICUNA = (
    "{% for m in messages %}{% if m['role'] != 'system' %}{{ m['role'].upper() + ': ' }}{% endif %}"
    "{% for c in m['content'] | selectattr('type', 'equalto', 'image') %}{{ '<image>\n' }}{% endfor %}"
    "{% for c in m['content'] | selectattr('type', 'equalto', 'video') %}{{ '<video>\n' }}{% endfor %}"
    "{% for c in m['content'] | selectattr('type', 'equalto', 'text') %}{{ c['text'] + ' ' }}{% endfor %}{% endfor %}"
    "{% if add_generation_prompt %}{{ 'ASSISTANT:' }}{% endif %}"
)


def _llava_next_video():
    tokenizer = make_tokenizer(["<unk>", "<s>", "</s>", "<image>", "<video>"], pad="<unk>", eos="</s>", bos="<s>")
    pinpoints = [[_SIZE, _SIZE], [_SIZE, 2 * _SIZE], [2 * _SIZE, _SIZE], [2 * _SIZE, 2 * _SIZE]]
    crop = dict(size={"shortest_edge": _SIZE}, crop_size={"height": _SIZE, "width": _SIZE})
    processor = LlavaNextVideoProcessor(
        video_processor=LlavaNextVideoVideoProcessor(**crop),
        image_processor=LlavaNextImageProcessor(**crop, image_grid_pinpoints=pinpoints),
        tokenizer=tokenizer,
        patch_size=_PATCH,
        vision_feature_select_strategy="default",
        num_additional_image_tokens=1,  # CLIP's CLS
        chat_template=_VICUNA,
    )
    config = LlavaNextVideoConfig(
        text_config=_text_config(tokenizer, model_type="llama"),
        vision_config=dict(model_type="clip_vision_model", hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, image_size=_SIZE, patch_size=_PATCH, projection_dim=32),
        image_token_index=processor.image_token_id,
        video_token_index=processor.video_token_id,
        vision_feature_select_strategy="default",
        vision_feature_layer=-2,
        image_grid_pinpoints=pinpoints,
        spatial_pool_stride=2,
        image_seq_length=(_SIZE // _PATCH) ** 2,
        video_seq_length=(_SIZE // _PATCH) ** 2 // 4,
    )
    return processor, LlavaNextVideoForConditionalGeneration(config)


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


# GLM-4.1V's template: "[gMASK]<sop>", role tags, an answer followed by nothing (generation stops at <|user|>)
_GLM = (
    "[gMASK]<sop>{% for m in messages %}<|{{ m['role'] }}|>\n{% if m['content'] is string %}{{ m['content'] }}"
    "{% else %}{% for c in m['content'] %}{% if c['type'] == 'image' %}<|begin_of_image|><|image|><|end_of_image|>"
    "{% elif c['type'] == 'video' %}<|begin_of_video|><|video|><|end_of_video|>"
    "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}<|assistant|>\n{% endif %}"
)


def _glm4v():
    blocks = ["<|begin_of_image|>", "<|end_of_image|>", "<|begin_of_video|>", "<|end_of_video|>"]
    tokenizer = make_tokenizer(["<|endoftext|>", "[gMASK]", "<sop>", "<|system|>", "<|user|>", "<|assistant|>",
                                *blocks, "<|image|>", "<|video|>"], eos="<|endoftext|>")
    processor = Glm4vProcessor(image_processor=Glm4vImageProcessor(size=_pixels(28)),
                               video_processor=Glm4vVideoProcessor(size=_pixels(28)),
                               tokenizer=tokenizer, chat_template=_GLM)
    begin_image, end_image, begin_video, end_video = tokenizer.convert_tokens_to_ids(blocks)
    config = Glm4vConfig(
        text_config=_text_config(tokenizer, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                                             "partial_rotary_factor": 0.5, "mrope_section": [2, 3, 3]}),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                           image_size=28, patch_size=14, spatial_merge_size=2, temporal_patch_size=2),
        image_token_id=processor.image_token_id, video_token_id=processor.video_token_id,
        image_start_token_id=begin_image, image_end_token_id=end_image,
        video_start_token_id=begin_video, video_end_token_id=end_video,
    )
    return processor, Glm4vForConditionalGeneration(config)


def _smolvlm():
    from transformers.models.smolvlm.processing_smolvlm import DEFAULT_CHAT_TEMPLATE  # the checkpoint's template

    scale = 2  # pixel shuffle: 4x4 patches -> 4 tokens per image
    tokenizer = make_tokenizer(["<|endoftext|>", "<|im_start|>", "<end_of_utterance>", "<fake_token_around_image>",
                                "<global-img>", "<image>", "<video>"], eos="<end_of_utterance>")
    side = {"longest_edge": _SIZE}
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(do_image_splitting=False, size=side, max_image_size=side),
        # video_sampling as in the checkpoint's config (its apply_chat_template passes these fps and max_frames)
        video_processor=SmolVLMVideoProcessor(size=side, max_image_size=side,
                                              video_sampling={"max_frames": 64, "fps": 1, "video_size": side}),
        tokenizer=tokenizer,
        image_seq_len=(_SIZE // _PATCH) ** 2 // scale ** 2,
        chat_template=DEFAULT_CHAT_TEMPLATE,
    )
    config = SmolVLMConfig(
        text_config=_text_config(tokenizer, model_type="llama"),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=_SIZE, patch_size=_PATCH),
        scale_factor=scale,
        image_token_id=processor.image_token_id,
    )
    return processor, SmolVLMForConditionalGeneration(config)


# Gemma 3's template: bos, <start_of_turn>user / model turns, one <start_of_image> per image
_GEMMA = (
    "{{ bos_token }}{% for m in messages %}<start_of_turn>{{ 'model' if m['role'] == 'assistant' else m['role'] }}\n"
    "{% if m['content'] is string %}{{ m['content'] | trim }}{% else %}{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<start_of_image>{% elif c['type'] == 'text' %}{{ c['text'] | trim }}{% endif %}"
    "{% endfor %}{% endif %}<end_of_turn>\n{% endfor %}{% if add_generation_prompt %}<start_of_turn>model\n{% endif %}"
)


def _gemma3():
    tokens = 4  # SigLIP's 4x4 patches average-pooled to 2x2
    named = {"boi_token": "<start_of_image>", "eoi_token": "<end_of_image>", "image_token": "<image_soft_token>"}
    tokenizer = make_tokenizer(["<pad>", "<eos>", "<bos>", "<start_of_turn>", "<end_of_turn>", *named.values()], named,
                               pad="<pad>", eos="<end_of_turn>", bos="<bos>")
    processor = Gemma3Processor(image_processor=Gemma3ImageProcessor(size={"height": _SIZE, "width": _SIZE}),
                                tokenizer=tokenizer, image_seq_length=tokens, chat_template=_GEMMA)
    config = Gemma3Config(
        text_config=_text_config(tokenizer, model_type="gemma3_text", head_dim=32, query_pre_attn_scalar=32,
                                 sliding_window=64, layer_types=["full_attention"], bos_token_id=tokenizer.bos_token_id),
        vision_config=dict(model_type="siglip_vision_model", hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, image_size=_SIZE, patch_size=_PATCH),
        mm_tokens_per_image=tokens,
        boi_token_index=tokenizer.boi_token_id,
        eoi_token_index=tokenizer.eoi_token_id,
        image_token_index=tokenizer.image_token_id,  # the soft token, not the processor's image_token_id (boi)
    )
    return processor, Gemma3ForConditionalGeneration(config)


# Kimi's template: <|im_user|>user<|im_middle|> ... <|im_end|>; images as media blocks, a video as one placeholder
_KIMI = (
    "{% for m in messages %}{% if m['role'] == 'user' %}<|im_user|>user<|im_middle|>"
    "{% elif m['role'] == 'assistant' %}<|im_assistant|>assistant<|im_middle|>{% else %}<|im_system|>system<|im_middle|>"
    "{% endif %}{% if m['content'] is string %}{{ m['content'] }}{% else %}{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<|media_begin|>image<|media_content|><|media_pad|><|media_end|>"
    "{% elif c['type'] == 'video' %}<|kimi_k25_video_placeholder|>{% elif c['type'] == 'text' %}{{ c['text'] }}"
    "{% endif %}{% endfor %}{% endif %}<|im_end|>{% endfor %}"
    "{% if add_generation_prompt %}<|im_assistant|>assistant<|im_middle|>{% endif %}"
)


def _kimi_k25():
    tokenizer = make_tokenizer(["<|endoftext|>", "<|im_end|>", "<|im_user|>", "<|im_assistant|>", "<|im_system|>",
                                "<|im_middle|>", "<|media_begin|>", "<|media_content|>", "<|media_end|>", "<|media_pad|>",
                                "<|kimi_k25_video_placeholder|>"])
    size = {"max_height": 8, "max_width": 8}  # in 14-pixel patches per side: at most 4x4 tokens per image
    processor = Kimi_K25Processor(image_processor=Kimi_K25ImageProcessor(size=size), tokenizer=tokenizer,
                                  video_processor=Kimi_K25VideoProcessor(size=size), chat_template=_KIMI)
    text = _text_config(tokenizer, model_type="deepseek_v3", num_key_value_heads=2, kv_lora_rank=16, q_lora_rank=None,
                        qk_rope_head_dim=8, qk_nope_head_dim=16, v_head_dim=16, moe_intermediate_size=32,
                        n_routed_experts=4, num_experts_per_tok=2, n_group=1, topk_group=1, first_k_dense_replace=1,
                        num_mtp_layers=0)  # one dense layer
    config = Kimi_K25Config(
        text_config=text,
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           patch_size=14, pos_emb_height=4, pos_emb_width=4, pos_emb_time=4),
        projection_hidden_size=32,
        image_token_id=processor.image_token_id,
        video_token_id=processor.video_token_id,
        vision_start_token_id=tokenizer.convert_tokens_to_ids("<|media_begin|>"),
        vision_end_token_id=tokenizer.convert_tokens_to_ids("<|media_end|>"),
    )
    return processor, Kimi_K25ForConditionalGeneration(config)


_BUILDERS = {"qwen2_5_vl": _qwen2_5_vl, "qwen2_vl": _qwen2_vl, "llava_onevision": _llava_onevision, "internvl3": _internvl3,
             "qwen3_vl": _qwen3_vl, "llava_next_video": _llava_next_video, "llava_onevision1_5": _llava_onevision1_5,
             "glm4v": _glm4v, "smolvlm": _smolvlm, "gemma3": _gemma3, "kimi_k25": _kimi_k25}


def build(family: str):
    """``(processor, model)`` of a family in FAMILIES; the model is in eval mode, seeded."""
    torch.manual_seed(0)
    processor, model = _BUILDERS[family]()
    return processor, model.eval()


def model_type(family: str) -> str:
    """The ``config.model_type`` of a family's model."""
    return {"internvl3": "internvl"}.get(family, family)


def end_of_turn(family: str) -> str:
    """The text the family's chat template writes right after an answer.

    LLaVA-NeXT-Video's and SmolVLM's also put a space before it: their generation prompts end at
    ``ASSISTANT:`` and ``Assistant:``.
    """
    return {"llava_next_video": " ", "glm4v": "", "smolvlm": "<end_of_utterance>",
            "gemma3": "<end_of_turn>"}.get(family, "<|im_end|>")


# families whose placeholders are one token per merge_size**2 patches of their grid_thw rows
_GRID_FAMILIES = ("qwen2_5_vl", "qwen2_vl", "qwen3_vl", "llava_onevision1_5", "glm4v", "kimi_k25")


def placeholder_count(family: str, processor, batch) -> int:
    """The number of image and video placeholder tokens the processor's outputs call for."""
    if family in _GRID_FAMILIES:
        merge = processor.image_processor.merge_size ** 2
        grids = [batch[k] for k in ("image_grid_thw", "video_grid_thw") if k in batch]
        if family == "kimi_k25":  # a row per 4-frame chunk (images: t = 1), each chunk one frame's worth
            grids = [g[:, 1:] for g in grids]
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
    if family == "llava_next_video":
        tokens = 0
        if "pixel_values" in batch:  # AnyRes: base tile, unpadded tiles and row newlines, less CLS ("default")
            height, width = batch["pixel_values"].shape[-2:]
            cls = int(processor.vision_feature_select_strategy == "default")
            tokens += sum(processor._get_number_of_features(int(h), int(w), height, width) - cls
                          for h, w in batch["image_sizes"])
        if "pixel_values_videos" in batch:  # 2x2-pooled patches per frame
            b, frames, _, height, width = batch["pixel_values_videos"].shape
            tokens += b * frames * ((height // processor.patch_size) * (width // processor.patch_size) // 4)
        return tokens
    if family == "smolvlm":  # (B, images, 3, H, W) padded with empty images; image_seq_len each
        return int(batch["pixel_attention_mask"].flatten(2).any(-1).sum()) * processor.image_seq_len
    return int(batch["pixel_values"].shape[0]) * processor.image_seq_length  # InternVL: a row per tile; Gemma 3: per image


def placeholder_ids(processor) -> list[int]:
    """Token ids of the image and video placeholders.

    A tokenizer's own image token wins: Gemma 3's processor.image_token_id is <start_of_image>, which the
    processor expands to the <image_soft_token> slots the model fills.
    """
    image = getattr(processor.tokenizer, "image_token_id", None) or processor.image_token_id
    ids = [image, getattr(processor, "video_token_id", None)]
    return [i for i in ids if i is not None]

"""transformers delivery: See&Trek results as a model's chat messages and inputs, through its own processor."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import torch

from ..pipeline.cache import AnalysisCache, encode_cached, json_value
from ..config import SeeTrekConfig
from ..errors import ConfigError, InputError, MissingDependencyError, SeeTrekError
from ..pipeline.module import SeeTrek
from ..encoding.presets import config_from_preset, load_preset
from ..pipeline.results import SeeTrekResult
from .families import preset_for_processor
from .messages import build_messages
from .timing import seconds_per_temporal_patch, video_metadata

try:
    from transformers import AutoConfig, AutoProcessor, BatchFeature, ProcessorMixin
except ImportError as _error:
    raise MissingDependencyError(
        "seetrek_torch.hf needs transformers: pip install 'seetrek_torch[hf]'"
    ) from _error

__all__ = ["SeeTrekProcessor", "SeeTrekBatch", "answer_labels", "PRESET_FILE", "CONFIG_FILE"]

PRESET_FILE = "seetrek_preset.json"
CONFIG_FILE = "seetrek_config.json"
IGNORE_INDEX = -100  # the label transformers' losses skip

def answer_labels(input_ids: torch.Tensor, attention_mask: torch.Tensor, answer_ids: Sequence[Sequence[int]]) -> torch.Tensor:
    """Labels for supervised fine-tuning: each row's answer tokens, IGNORE_INDEX (-100) elsewhere.

    The answer is the end of each row's attended tokens, whichever side the batch is padded on.

    Args:
        input_ids: (B, L) long.
        attention_mask: (B, L), 1 on real tokens.
        answer_ids: B token id lists, the tokens of each answer turn.

    Returns:
        (B, L) long.

    Raises:
        SeeTrekError: a row does not end with its answer's tokens (the tokenizer merged the answer
            with the text before it, so the boundary is not at a token).
    """
    if input_ids.shape != attention_mask.shape or input_ids.shape[0] != len(answer_ids):
        raise InputError(f"input_ids {tuple(input_ids.shape)}, attention_mask {tuple(attention_mask.shape)} "
                         f"and {len(answer_ids)} answers do not match")
    labels = torch.full_like(input_ids, IGNORE_INDEX)
    for row, ids in enumerate(answer_ids):
        attended = attention_mask[row].nonzero().flatten()
        positions = attended[max(0, attended.numel() - len(ids)):]
        expected = torch.tensor(list(ids), dtype=input_ids.dtype)
        if positions.numel() != len(ids) or not torch.equal(input_ids[row, positions], expected):
            raise SeeTrekError(f"row {row} does not end with its answer's {len(ids)} tokens; the tokenizer joins the "
                               "answer to the prompt, so labels cannot be placed")
        labels[row, positions] = expected
    return labels


class SeeTrekBatch(BatchFeature):
    """A BatchFeature of model inputs with ``info`` (a :class:`~seetrek_torch.collate.BatchInfo`) beside them.

    ``model(**batch)`` sees only the model inputs; ``info`` survives pickling out of DataLoader workers.
    """

    def __init__(self, data: Optional[dict] = None, info: Any = None) -> None:
        super().__init__(data)
        self.info = info

    def __getstate__(self) -> dict:
        return {"data": self.data, "info": self.info}

    def __setstate__(self, state: dict) -> None:
        self.data, self.info = state["data"], state["info"]


class SeeTrekProcessor:
    """A transformers processor fed with See&Trek: video + question -> the model's inputs.

    Per video it runs See&Trek (or takes a precomputed SeeTrekResult), builds the model's chat
    messages (:func:`build_messages`: keyframes as images or as one video, per the preset, then the
    BEV and 3D images, then the prompt), applies the processor's chat template with the generation
    prompt, and calls the processor on the text and the unchanged uint8 images (it rescales them
    once, itself). Several videos make one padded batch: padded on the left for ``generate()``, on the
    tokenizer's side when answers are given (training).

    Where the keyframes go in as a video, the processor gets their true times: ``video_metadata`` (the source
    fps, the keyframes' source frame numbers, the source's length; for a variable frame rate the same on a
    millisecond clock, :func:`~seetrek_torch.hf.timing.video_metadata`) with ``do_sample_frames=False``, so
    that Qwen3-VL writes each keyframe's timestamp, and a ``second_per_grid_ts`` output (Qwen2.5-VL's seconds
    per temporal patch) is set from the keyframes' times
    (:func:`~seetrek_torch.hf.timing.seconds_per_temporal_patch`).

    Args:
        processor: a transformers ``ProcessorMixin`` with an image processor and a chat template: the
            families in ``transforms/`` have presets; any other processor that takes ``images=`` uses
            ``"default"``.
        seetrek: the SeeTrek module; None builds one from the preset (its ``selection`` defaults).
        preset: a preset name or path; None takes ``seetrek``'s, else the family's
            (:func:`~seetrek_torch.hf.preset_for_processor`).
        cache_dir: keep analyses in an :class:`~seetrek_torch.pipeline.cache.AnalysisCache` there.
        model_type: the checkpoint's ``config.model_type``, which names the family where processor
            classes are shared (LLaVA-OneVision-1.5's); ``from_pretrained`` reads it from the checkpoint.
    """

    def __init__(self, processor: Any, seetrek: Optional[SeeTrek] = None, preset: Optional[Union[str, Path]] = None,
                 cache_dir: Optional[Union[str, os.PathLike]] = None, model_type: Optional[str] = None) -> None:
        if not isinstance(processor, ProcessorMixin) or getattr(processor, "image_processor", None) is None:
            raise ConfigError(f"processor must be a transformers ProcessorMixin with an image processor, "
                              f"got {type(processor).__name__}")
        if getattr(processor, "chat_template", None) is None:
            raise ConfigError(f"{type(processor).__name__} has no chat template; set processor.chat_template")
        if preset is None:
            preset = seetrek.config.preset if seetrek is not None else preset_for_processor(processor, model_type)
        self.preset = load_preset(preset)
        if seetrek is None:
            seetrek = SeeTrek(config_from_preset(preset))
        elif seetrek.preset != self.preset:
            raise ConfigError(f"seetrek uses preset {seetrek.config.preset!r}, not {str(preset)!r}; "
                              f"build it with SeeTrek(config_from_preset({str(preset)!r}))")
        if self.preset.get("frames_as") == "video" and getattr(processor, "video_processor", None) is None:
            raise ConfigError(f"preset {str(preset)!r} sends the keyframes as a video, but "
                              f"{type(processor).__name__} has no video processor")
        self.processor, self.seetrek = processor, seetrek
        self.cache = AnalysisCache(cache_dir) if cache_dir is not None else None

    @property
    def tokenizer(self) -> Any:
        """The wrapped processor's tokenizer."""
        return self.processor.tokenizer

    def batch_decode(self, *args: Any, **kwargs: Any) -> list[str]:
        """The wrapped processor's ``batch_decode`` (generated ids -> text)."""
        return self.processor.batch_decode(*args, **kwargs)

    def encode(self, video: Any, question: Optional[str] = None, bounds: Optional[tuple] = None) -> SeeTrekResult:
        """See&Trek on one video (through the cache when there is one)."""
        return encode_cached(self.seetrek, video, question, bounds, self.cache)

    def messages(self, result: Any, question: Optional[str] = None) -> list[dict]:
        """The chat messages of one result (see :func:`build_messages`), for ``apply_chat_template``."""
        return build_messages(result, self.preset, question)

    def __call__(self, videos: Any, text: Optional[Union[str, Sequence[Optional[str]]]] = None,
                 answers: Optional[Sequence[str]] = None, bounds: Optional[Sequence[Optional[tuple]]] = None,
                 return_tensors: str = "pt", **processor_kwargs: Any) -> BatchFeature:
        """Model inputs for a batch of videos and questions.

        Args:
            videos: paths, uint8 (T, 3, H, W) tensors, or precomputed SeeTrekResults (one or a list).
            text: the questions, one per video (None keeps a precomputed result's prompt).
            answers: optional answers; each becomes the assistant turn and ``labels`` (the answer
                tokens, -100 elsewhere) are returned, for training.
            bounds: optional ``(start, end)`` seconds per video, for videos that are not encoded yet.
            return_tensors: the processor's tensor type; labels need ``"pt"``, the default.
            processor_kwargs: passed to the processor call, over the preset's ``processor_kwargs``.

        Returns:
            The processor's BatchFeature (``input_ids``, ``attention_mask``, ``pixel_values``, ...).
        """
        videos = list(videos) if isinstance(videos, (list, tuple)) else [videos]
        questions = [text] if isinstance(text, str) or text is None else list(text)
        questions = questions * len(videos) if text is None else questions
        bounds = [None] * len(videos) if bounds is None else list(bounds)
        if not (len(questions) == len(bounds) == len(videos)) or (answers is not None and len(answers) != len(videos)):
            raise InputError(f"{len(videos)} videos need as many questions, bounds and answers, got {len(questions)}, "
                             f"{len(bounds)} and {None if answers is None else len(answers)}")
        if answers is not None and return_tensors != "pt":
            raise InputError("labels are built as torch tensors: use return_tensors='pt' with answers")
        results = [self.encode(v, None, b) if isinstance(v, (str, os.PathLike, torch.Tensor)) else v
                   for v, b in zip(videos, bounds)]
        conversations = [self.messages(r, q) for r, q in zip(results, questions)]
        texts = self.processor.apply_chat_template(conversations, tokenize=False, add_generation_prompt=True)
        if answers is not None:
            replies = self._replies(conversations, texts, answers)
            texts = [t + reply for t, reply in zip(texts, replies)]
        blocks = [c[0]["content"] for c in conversations]
        images = [[b["image"] for b in content if b["type"] == "image"] for content in blocks]
        clips = [b["video"] for content in blocks for b in content if b["type"] == "video"]
        # generation prompts are padded on the left, so that generate() continues every row at its end
        padding_side = "left" if answers is None else self.tokenizer.padding_side
        kwargs = {**self.processor_kwargs(results), "padding": True, "padding_side": padding_side, **processor_kwargs}
        bos = self.tokenizer.bos_token
        if bos is not None and texts[0].startswith(bos):  # the template wrote it (Gemma 3): not twice
            kwargs.setdefault("add_special_tokens", False)
        batch = self.processor(text=texts, images=images if any(images) else None, videos=clips or None,
                               return_tensors=return_tensors, **kwargs)
        self._space_temporal_patches(batch, results)
        if answers is not None:
            ids = [self.tokenizer(reply, add_special_tokens=False)["input_ids"] for reply in replies]
            batch["labels"] = answer_labels(batch["input_ids"], batch["attention_mask"], ids)
        return batch

    def processor_kwargs(self, results: Sequence[Any]) -> dict[str, Any]:
        """The processor call's keyword arguments for ``results``: the preset's, then the keyframes' times.

        A fresh dict each call (``apply_chat_template`` adds to the one it is given).
        """
        kwargs = dict(self.preset.get("processor_kwargs", {}))
        if self.preset.get("frames_as") == "video":
            repeat = self.preset.get("frames_per_keyframe", 1)
            kwargs.update(video_metadata=[video_metadata(r, repeat) for r in results], do_sample_frames=False)
        return kwargs

    def _space_temporal_patches(self, batch: BatchFeature, results: Sequence[Any]) -> None:
        """Set ``second_per_grid_ts`` (one value per video) from the keyframes' times, where the processor gives one."""
        if "second_per_grid_ts" not in batch:
            return
        patch = self.processor.video_processor.temporal_patch_size
        repeat = self.preset.get("frames_per_keyframe", 1)
        steps = batch["second_per_grid_ts"]
        ours = [seconds_per_temporal_patch(r, patch, repeat) for r in results]
        values = [float(given) if step is None else step for step, given in zip(ours, steps)]
        batch["second_per_grid_ts"] = torch.tensor(values, dtype=steps.dtype) if torch.is_tensor(steps) else values

    def _replies(self, conversations: list, prompts: list[str], answers: Sequence[str]) -> list[str]:
        """The text the chat template adds for each answer turn: the answer and the end-of-turn tokens."""
        full = self.processor.apply_chat_template(
            [c + [{"role": "assistant", "content": [{"type": "text", "text": str(a)}]}] for c, a in zip(conversations, answers)],
            tokenize=False)
        replies = []
        for prompt, text in zip(prompts, full):
            if not text.startswith(prompt):
                raise SeeTrekError("the chat template writes an answer turn that does not extend its generation prompt; "
                                   "labels cannot be placed")
            replies.append(text[len(prompt):])
        return replies

    def collate(self, results: Sequence[Any], info: Any, labels: bool = True) -> SeeTrekBatch:
        """A SeeTrekBatch of encoded results (the SeeTrekCollator's last step); empty when there are none."""
        if not results:
            return SeeTrekBatch({}, info)
        given = [a is not None for a in info.answers]
        if labels and any(given) and not all(given):
            raise InputError(f"items {[n for n, g in zip(info.names, given) if not g]} have no answer while others "
                             "in the batch do; labels need all or none")
        answers = [str(a) for a in info.answers] if labels and all(given) else None
        return SeeTrekBatch(dict(self(results, answers=answers)), info)

    def save_pretrained(self, directory: Union[str, os.PathLike], **kwargs: Any) -> None:
        """Save the wrapped processor, the preset and the SeeTrek settings in ``directory``."""
        self.processor.save_pretrained(directory, **kwargs)
        directory = Path(directory)
        (directory / PRESET_FILE).write_text(json.dumps(self.preset, indent=2) + "\n", encoding="utf-8")
        settings = {k: v for k, v in dataclasses.asdict(self.seetrek.config).items() if k != "preset"}
        (directory / CONFIG_FILE).write_text(json.dumps(settings, indent=2, default=json_value) + "\n", encoding="utf-8")

    @classmethod
    def from_pretrained(cls, path: Union[str, os.PathLike], seetrek: Optional[SeeTrek] = None,
                        cache_dir: Optional[Union[str, os.PathLike]] = None, **kwargs: Any) -> "SeeTrekProcessor":
        """Load a directory written by :meth:`save_pretrained`, or any checkpoint the processor loads from.

        A checkpoint without See&Trek files gets its family's preset, by its model type where it has a model
        config. ``kwargs`` go to ``AutoProcessor.from_pretrained``.
        """
        processor = AutoProcessor.from_pretrained(path, **kwargs)
        preset_file = Path(path) / PRESET_FILE
        if not preset_file.is_file():
            return cls(processor, seetrek=seetrek, cache_dir=cache_dir, model_type=_model_type(path, kwargs))
        if seetrek is None:
            settings = json.loads((Path(path) / CONFIG_FILE).read_text(encoding="utf-8"))
            seetrek = SeeTrek(SeeTrekConfig(**settings, preset=str(preset_file)))
        return cls(processor, seetrek=seetrek, preset=preset_file, cache_dir=cache_dir)


def _model_type(path: Union[str, os.PathLike], kwargs: dict) -> Optional[str]:
    """The checkpoint's ``config.model_type``; None where it has no model config (a processor saved alone)."""
    try:
        return AutoConfig.from_pretrained(path, **{k: v for k, v in kwargs.items() if k in _CONFIG_KWARGS}).model_type
    except (OSError, ValueError, KeyError):
        return None


_CONFIG_KWARGS = ("revision", "token", "local_files_only", "trust_remote_code", "cache_dir")

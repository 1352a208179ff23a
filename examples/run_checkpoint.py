"""Ask a multimodal LLM checkpoint a question about a video, with See&Trek's spatial prompt.

    python examples/run_checkpoint.py --model /path/to/Qwen2.5-VL-3B-Instruct \\
        --video examples/data/room.mp4 --question "How many chairs are in the room?"

``--model`` is a local ``from_pretrained`` directory (or a hub id where the hub is reachable) of a
Qwen2.5-VL, Qwen2-VL, LLaVA-OneVision or InternVL checkpoint in the transformers format (for InternVL,
the ``-hf`` conversions). The preset of the model's family is chosen from its processor.
"""

from __future__ import annotations

import argparse
from typing import Optional, Sequence

import torch
from transformers import AutoModelForImageTextToText

from seetrek_torch import SeeTrek
from seetrek_torch.hf import SeeTrekProcessor, preset_for_processor
from seetrek_torch.encoding.presets import config_from_preset


def main(argv: Optional[Sequence[str]] = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="checkpoint directory (or hub id)")
    parser.add_argument("--video", required=True)
    parser.add_argument("--question", required=True)
    parser.add_argument("--keyframes", type=int, default=None, help="K (default: the preset's, 8)")
    parser.add_argument("--preset", default=None, help="preset name or JSON path (default: the model family's)")
    parser.add_argument("--max-new-tokens", type=int, default=64)
    args = parser.parse_args(argv)

    processor = SeeTrekProcessor.from_pretrained(args.model)
    if args.preset or args.keyframes:
        preset = args.preset or preset_for_processor(processor.processor)
        overrides = {"keyframes": args.keyframes} if args.keyframes else {}
        processor = SeeTrekProcessor(processor.processor, SeeTrek(config_from_preset(preset, **overrides)), preset)
    model = AutoModelForImageTextToText.from_pretrained(args.model, dtype="auto").eval()

    result = processor.encode(args.video, args.question)
    print(f"keyframes {result.keyframe_indices.tolist()}\nprompt:\n{result.prompt}\n")
    inputs = processor([result]).to(model.device)
    with torch.inference_mode():
        generated = model.generate(**inputs, max_new_tokens=args.max_new_tokens, do_sample=False)
    answer = processor.batch_decode(generated[:, inputs["input_ids"].shape[1]:], skip_special_tokens=True)[0]
    print(f"answer: {answer}")
    return answer


if __name__ == "__main__":
    main()

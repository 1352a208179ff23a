"""Evaluate a multimodal LLM with See&Trek on a VSI-Bench-style JSONL: accuracy (MCA) and MRA (NA).

    python examples/eval_vsibench.py --model /path/to/checkpoint --data vsibench.jsonl --video-root VSI-Bench \\
        [--batch-size 4] [--workers 2] [--cache-dir .cache/seetrek/analyses] [--out predictions.jsonl]

Each line holds VSI-Bench's fields: ``id``, ``question_type``, ``question``, ``ground_truth``, ``options``
(multiple-choice questions), and the video as ``dataset`` + ``scene_name`` (``<video-root>/<dataset>/
<scene_name>.mp4``) or as ``video`` (a path, relative to ``--video-root``). The question is laid out as
VSI-Bench does (the options, then the answer instruction) and follows See&Trek's prompt. Each video is
analysed once (``--cache-dir``) for all its questions; a video See&Trek fails on is answered from
uniformly sampled frames. Multiple-choice answers score exact-match accuracy on the option letter;
numerical answers the Mean Relative Accuracy over the confidence thresholds 0.50, 0.55, ..., 0.95. The
overall score is the mean over question types, the three relative-direction levels counted as one.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any, Optional, Sequence

import torch
from torch.utils.data import DataLoader
from transformers import AutoModelForImageTextToText

from seetrek_torch import SeeTrekCollator
from seetrek_torch.hf import SeeTrekProcessor

NUMERICAL = ("object_counting", "object_abs_distance", "object_size_estimation", "room_size_estimation")
THRESHOLDS = [round(0.5 + 0.05 * i, 2) for i in range(10)]
NA_INSTRUCTION = "Please answer the question using a single word or phrase."
MCA_INSTRUCTION = "Answer with the option's letter from the given choices directly."


def vsibench_question(row: dict) -> str:
    """The question as VSI-Bench lays it out: question, options, answer instruction."""
    if row["question_type"] in NUMERICAL:
        return f"{row['question']}\n{NA_INSTRUCTION}"
    return "\n".join([row["question"], "Options:", *row["options"], MCA_INSTRUCTION])


def first_word(text: str) -> str:
    """VSI-Bench's answer extraction: the first word, without a trailing full stop."""
    words = text.strip().split()
    return words[0].rstrip(".").strip() if words else ""


def mean_relative_accuracy(prediction: float, target: float) -> float:
    """The fraction of thresholds t in 0.50..0.95 with |prediction - target| / target < 1 - t."""
    error = abs(prediction - target) / abs(target)
    return sum(error < 1 - t for t in THRESHOLDS) / len(THRESHOLDS)


def score(question_type: str, prediction: str, ground_truth: Any) -> float:
    """MRA for numerical question types, exact-match accuracy (on the option letter) otherwise."""
    answer = first_word(prediction)
    if question_type not in NUMERICAL:
        return float(answer.lower() == str(ground_truth).strip().lower())
    try:
        return mean_relative_accuracy(float(answer), float(ground_truth))
    except (ValueError, ZeroDivisionError):
        return 0.0


def summarize(records: Sequence[dict]) -> dict[str, float]:
    """Mean score per question type (relative-direction levels merged) and their mean, ``overall``."""
    by_type = defaultdict(list)
    for record in records:
        kind = "object_rel_direction" if record["question_type"].startswith("object_rel_direction") else record["question_type"]
        by_type[kind].append(record["score"])
    summary = {kind: sum(scores) / len(scores) for kind, scores in sorted(by_type.items())}
    summary["overall"] = sum(summary.values()) / len(summary) if summary else 0.0
    return summary


def read_items(path: Path, video_root: Path) -> tuple[list[dict], dict[str, dict]]:
    """Collator items from the JSONL rows, and the rows by item id."""
    items, rows = [], {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        video = row.get("video") or f"{row['dataset']}/{row['scene_name']}.mp4"
        item_id = str(row["id"])
        items.append({"id": item_id, "video": str(video_root / video), "question": vsibench_question(row),
                      "answer": row["ground_truth"]})
        rows[item_id] = row
    return items, rows


def main(argv: Optional[Sequence[str]] = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="checkpoint directory (or hub id)")
    parser.add_argument("--data", type=Path, required=True, help="VSI-Bench-style JSONL")
    parser.add_argument("--video-root", type=Path, default=Path("."))
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path(".cache/seetrek/analyses"))
    parser.add_argument("--max-new-tokens", type=int, default=16)
    parser.add_argument("--out", type=Path, default=None, help="write one prediction per line here")
    args = parser.parse_args(argv)

    processor = SeeTrekProcessor.from_pretrained(args.model)
    model = AutoModelForImageTextToText.from_pretrained(args.model, dtype="auto").eval()
    items, rows = read_items(args.data, args.video_root)
    collate = SeeTrekCollator(None, processor, on_error="uniform", cache_dir=args.cache_dir, labels=False)
    loader = DataLoader(items, batch_size=args.batch_size, num_workers=args.workers, collate_fn=collate)
    records = []
    for batch in loader:
        inputs = batch.to(model.device)
        with torch.inference_mode():
            generated = model.generate(**inputs, max_new_tokens=args.max_new_tokens, do_sample=False)
        predictions = processor.batch_decode(generated[:, inputs["input_ids"].shape[1]:], skip_special_tokens=True)
        for position, (name, prediction) in enumerate(zip(batch.info.names, predictions)):
            row = rows[name]
            records.append({"id": row["id"], "question_type": row["question_type"], "prediction": prediction,
                            "ground_truth": row["ground_truth"], "score": score(row["question_type"], prediction, row["ground_truth"]),
                            "see_trek": position not in batch.info.fallbacks})
    summary = summarize(records)
    for kind, value in summary.items():
        print(f"{kind:28s} {100 * value:6.1f}")
    if args.out:
        args.out.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    return summary


if __name__ == "__main__":
    main()

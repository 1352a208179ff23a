"""Fine-tune a multimodal LLM on See&Trek prompts: a DataLoader with SeeTrekCollator feeding a training loop.

    python examples/train_loop.py --model /path/to/checkpoint --data train.jsonl \\
        [--epochs 1] [--batch-size 2] [--workers 2] [--cache-dir .cache/seetrek/analyses] [--lr 1e-5]

Each JSONL line is ``{"video": path, "question": str, "answer": str, "bounds"?: [start, end]}``. The
collator turns each batch into model inputs with ``labels`` on the answer tokens; each video is
analysed once (``--cache-dir``) however many questions it has; items that fail are skipped and logged.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Optional, Sequence

import torch
from torch.utils.data import DataLoader
from transformers import AutoModelForImageTextToText

from seetrek_torch import SeeTrekCollator
from seetrek_torch.hf import SeeTrekProcessor


def read_jsonl(path: Path) -> list[dict]:
    """The items of a JSONL file; relative video paths are taken from the file's folder."""
    items = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            item = json.loads(line)
            item["video"] = str(path.parent / item["video"])
            items.append(item)
    return items


def main(argv: Optional[Sequence[str]] = None) -> list[float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="checkpoint directory (or hub id)")
    parser.add_argument("--data", type=Path, required=True, help="JSONL of video, question, answer")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path(".cache/seetrek/analyses"))
    parser.add_argument("--lr", type=float, default=1e-5)
    args = parser.parse_args(argv)

    processor = SeeTrekProcessor.from_pretrained(args.model)
    model = AutoModelForImageTextToText.from_pretrained(args.model).train()
    collate = SeeTrekCollator(None, processor, on_error="skip", cache_dir=args.cache_dir)
    loader = DataLoader(read_jsonl(args.data), batch_size=args.batch_size, shuffle=True,
                        num_workers=args.workers, collate_fn=collate)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr)
    losses = []
    for epoch in range(args.epochs):
        for step, batch in enumerate(loader):
            for skipped in batch.info.skipped:
                print(f"skipped {skipped.name}: {skipped.error}")
            if not batch:  # every item of the batch failed
                continue
            loss = model(**batch.to(model.device)).loss
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
            losses.append(loss.item())
            print(f"epoch {epoch} step {step} loss {losses[-1]:.4f} ({', '.join(batch.info.names)})")
    return losses


if __name__ == "__main__":
    main()

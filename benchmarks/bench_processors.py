"""Per-request time of ``SeeTrekProcessor`` for every model family: ``processor([result], [question])``.

Run from the repository root with the venv's python (transformers, the ``hf`` extra; ``num2words`` for SmolVLM)::

    python benchmarks/bench_processors.py [--runs 7] [--families qwen2_5_vl,gemma3] [--threads 1,2]
                                          [--video examples/data/room.mp4] [--json PATH]

What is timed is the processor's share of a request only: the chat messages, the chat template, the family's image
and video processors on the K = 8 marked keyframes and the BEV and 3D plots, the tokenizer and the keyframes' times,
on a precomputed ``SeeTrekResult``. See&Trek's analysis is not timed: ``SeeTrek.analyze`` runs once on the video
(the presets share their selection settings, so one analysis serves them all), then ``SeeTrek.encode`` once per
preset, ``SeeTrek(config_from_preset(family))`` (the paper's N = 4, K = 8), so that the keyframes at the video's
size (room.mp4: 640x480) and the plots at the preset's ``plot_size`` reach the processor.

Each family's processor comes from ``tests/tiny_hf.py`` (real processor classes, an in-process byte-level BPE
tokenizer, tiny image sizes); its image and video processors are then replaced by the same classes built with the
classes' own defaults, so that the pixel work is a released checkpoint's rather than a 32-pixel toy's. That holds
where the processor derives its placeholder tokens from the image processor's outputs alone (the grid families:
Qwen, LLaVA-OneVision-1.5, GLM-4.1V, Kimi-K2.5). Where the processor itself holds the vision tower's geometry
(``num_image_tokens``, ``image_seq_length``, ``image_seq_len``, ``patch_size``, set to the tiny model's), larger
images would get the tiny model's token counts, a request no model takes: those rows keep the tiny processors and
are marked ``tiny sizes``, and a second table times their class-default pixel work alone. Qwen3-VL's image
processor class (``Qwen2VLImageProcessor``) defaults to Qwen2-VL's 14-pixel patches while its video processor
(and the checkpoint) uses 16: its images get the video processor's patch size, marked in the row.

The tokenizer stays the tiny one: tokenizing a request's text is timed on its own (``tok ms``) and is a small part
of the total. It has a 400-token vocabulary, so the text's share of ``input tokens`` is larger than a real
tokenizer's (~350 tokens here); the vision placeholders (``vis``) are the processor's own count.

Medians over ``--runs`` after one warm-up, with ``torch.set_num_threads`` at each of ``--threads`` (DataLoader
workers run with one), the thread settings interleaved run by run. The machine is shared: the run waits up to
5 minutes for a load average below 1.5 and records the load before and after. Results go to
``benchmarks/results/processors-<cpu kind>.json`` and ``.txt`` (the printed report), the CPU kind from its model
name and widest vector unit (``AMD EPYC`` with AVX2 only -> ``amd-epyc-avx2``).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import logging
import os
import statistics
import sys
import time
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tests"))

import torch  # noqa: E402

import tiny_hf  # noqa: E402
from seetrek_torch import SeeTrek  # noqa: E402
from seetrek_torch.encoding.presets import config_from_preset  # noqa: E402
from seetrek_torch.hf import SeeTrekProcessor  # noqa: E402
from seetrek_torch.runtime.cpu import machine_record  # noqa: E402
from run_record import cpu_kind, source_state, versions, wait_for_load  # noqa: E402

DEFAULT_VIDEO = ROOT / "examples" / "data" / "room.mp4"
PACKAGES = ("torch", "torchvision", "transformers", "tokenizers", "pillow", "numpy")  # versions the results record
QUESTION = "How many chairs are in the room?"
# processor attributes that hold the vision tower's geometry: set, the processor's token counts follow the tiny model
GEOMETRY_ATTRIBUTES = ("num_image_tokens", "image_seq_length", "image_seq_len", "patch_size")
LOAD_LIMIT, LOAD_WAIT_S, LOAD_POLL_S = 1.5, 300.0, 15.0


# ---------------------------------------------------------------------------------------------------------------
# Inputs: one analysis, one SeeTrekResult per preset


def _analysis_key(config: Any) -> tuple:
    """The settings the analysis depends on: all but the preset (which only the encoding reads)."""
    return tuple((f.name, repr(getattr(config, f.name))) for f in dataclasses.fields(config) if f.name != "preset")


def encode_all(video: Path, families: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``{family: SeeTrekResult}`` at each family's preset, analysing the video once per distinct setting."""
    analyses: dict[tuple, Any] = {}
    results, info = {}, {"analyze_s": [], "encode_s": {}}
    for family in families:
        seetrek = SeeTrek(config_from_preset(family))
        key = _analysis_key(seetrek.config)
        if key not in analyses:
            began = time.perf_counter()
            analyses[key] = seetrek.analyze(str(video))
            info["analyze_s"].append(round(time.perf_counter() - began, 2))
        began = time.perf_counter()
        results[family] = seetrek.encode(str(video), analyses[key])
        info["encode_s"][family] = round(time.perf_counter() - began, 3)
    info["analyses"] = len(analyses)
    return results, info


# ---------------------------------------------------------------------------------------------------------------
# Processors


def _settings(processor: Any) -> dict[str, Any]:
    """The sizes an image or video processor works at, for the JSON."""
    found = {"class": type(processor).__name__}
    for name in ("size", "crop_size", "max_image_size", "patch_size", "merge_size", "temporal_patch_size",
                 "image_grid_pinpoints", "crop_to_patches", "max_patches", "do_image_splitting", "do_sample_frames"):
        value = getattr(processor, name, None)
        if value is None:
            continue
        if dataclasses.is_dataclass(value):  # SizeDict
            value = dataclasses.asdict(value)
        if hasattr(value, "items"):
            value = {k: v for k, v in dict(value).items() if v is not None}
        found[name] = value if isinstance(value, (bool, int, float, str, list, dict)) else str(value)
    return found


def tile_side(image_processor: Any) -> int | None:
    """The side of a fixed-size family's tile (None for the pixel-budget families)."""
    for name in ("crop_size", "size", "max_image_size"):
        value = getattr(image_processor, name, None)
        if value is None:
            continue
        value = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else dict(value)
        side = value.get("height") or (value.get("longest_edge") if name == "max_image_size" else None)
        if side:
            return int(side)
    return None


def with_defaults(processor: Any) -> list[str]:
    """Replace the image and video processors by their classes built with the classes' defaults; the notes."""
    notes = []
    video = getattr(processor, "video_processor", None)
    if video is not None:
        processor.video_processor = type(video)()
    image = type(processor.image_processor)()
    video = getattr(processor, "video_processor", None)
    if video is not None and hasattr(image, "patch_size") and getattr(video, "patch_size", None) not in (None, image.patch_size):
        # Qwen3-VL: the image class defaults to Qwen2-VL's 14-pixel patches, the checkpoint's images use the video's 16
        image = type(processor.image_processor)(patch_size=video.patch_size)
        notes.append(f"image patch {video.patch_size}")
    processor.image_processor = image
    return notes


def tied_geometry(processor: Any) -> dict[str, Any]:
    """The vision geometry the processor holds itself (the tiny model's), which larger images would not match."""
    return {name: getattr(processor, name) for name in GEOMETRY_ATTRIBUTES if getattr(processor, name, None) is not None}


def wrap(family: str, processor: Any) -> SeeTrekProcessor:
    return SeeTrekProcessor(processor, seetrek=SeeTrek(config_from_preset(family)), model_type=tiny_hf.model_type(family))


class _Captured(logging.Handler):
    """transformers' log records (warnings about inputs) while a call runs."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def call(processor: SeeTrekProcessor, result: Any, question: str) -> tuple[Any, list[str]]:
    """One request, with the warnings and log messages it raised."""
    handler, logger = _Captured(), logging.getLogger("transformers")
    logger.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            batch = processor([result], [question])
    finally:
        logger.removeHandler(handler)
    messages = [" ".join(str(w.message).split()) for w in caught] + [" ".join(m.split()) for m in handler.messages]
    return batch, sorted(set(messages))


def describe(family: str, processor: SeeTrekProcessor, batch: Any) -> dict[str, Any]:
    """Tokens and pixel tensors of one request, and whether the placeholders match the pixels."""
    inner = processor.processor
    ids = batch["input_ids"]
    vision = sum(int((ids == i).sum()) for i in tiny_hf.placeholder_ids(inner))
    return {"input_tokens": int(ids.shape[-1]), "vision_tokens": vision,
            "placeholders_match": vision == tiny_hf.placeholder_count(family, inner, batch),
            "pixel_shapes": {k: list(v.shape) for k, v in batch.items() if k.startswith("pixel_values") and torch.is_tensor(v)},
            "outputs": sorted(batch.keys())}


def prepare(family: str, result: Any, question: str) -> dict[str, Any]:
    """The family's processor at class-default sizes where that makes a valid request, else the tiny one.

    Returns the processor to time (``processor``), its ``sizes`` label and, for a tiny row, ``pixel_only``: the
    processor at class-default sizes whose token counts do not match its pixels (timed apart).
    """
    tiny, _ = tiny_hf.build(family)
    defaults, _ = tiny_hf.build(family)
    notes = with_defaults(defaults)
    entry: dict[str, Any] = {"tiny_settings": {"image": _settings(tiny.image_processor)},
                             "default_settings": {"image": _settings(defaults.image_processor)}}
    if getattr(tiny, "video_processor", None) is not None:
        entry["tiny_settings"]["video"] = _settings(tiny.video_processor)
        entry["default_settings"]["video"] = _settings(defaults.video_processor)
    default_request = wrap(family, defaults)
    geometry = tied_geometry(defaults)
    try:
        _, default_messages = call(default_request, result, question)
        failure = None
    except Exception as exc:  # noqa: BLE001 -- any failure means: keep the tiny sizes
        failure = f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
    if failure is None and not geometry:
        entry.update(processor=default_request, sizes=", ".join(["defaults", *notes]), fallback=None,
                     messages=default_messages)
        return entry
    reason = failure or ("the processor holds the tiny vision tower's geometry "
                         + ", ".join(f"{k}={v}" for k, v in geometry.items()))
    entry.update(processor=wrap(family, tiny), sizes="tiny sizes", fallback=reason, messages=[],
                 pixel_only=default_request if failure is None else None)
    return entry


# ---------------------------------------------------------------------------------------------------------------
# Timing


def timed_call(processor: SeeTrekProcessor, result: Any, question: str, threads: int) -> float:
    """Milliseconds of one request with ``threads`` torch threads."""
    torch.set_num_threads(threads)
    gc.collect()
    began = time.perf_counter()
    processor([result], [question])
    return 1000 * (time.perf_counter() - began)


def time_jobs(jobs: list[dict[str, Any]], question: str, threads: list[int], runs: int) -> list[float]:
    """Fill each job's ``ms`` ({threads: [ms, ...]}): one warm-up per job and thread count, then ``runs`` rounds of
    every job at every thread count, interleaved so that a change in the machine's load spreads over all of them.
    Returns the 1-minute load average after each round."""
    previous = torch.get_num_threads()
    loads = []
    try:
        for job in jobs:
            job["ms"] = {n: [] for n in threads}
            for n in threads:
                timed_call(job["processor"], job["result"], question, n)
        for run in range(runs):
            for job in jobs:
                for n in threads:
                    job["ms"][n].append(timed_call(job["processor"], job["result"], question, n))
            loads.append(round(os.getloadavg()[0], 2))
            print(f"  round {run + 1}/{runs}, load {loads[-1]:.1f}", file=sys.stderr)
    finally:
        torch.set_num_threads(previous)
    return loads


def time_tokenizer(processor: SeeTrekProcessor, batch: Any, runs: int) -> list[float]:
    """Milliseconds to tokenize the request's whole text (placeholders expanded) with the tiny tokenizer."""
    tokenizer = processor.tokenizer
    text = tokenizer.decode(batch["input_ids"][0], skip_special_tokens=False)
    tokenizer(text, add_special_tokens=False)
    found = []
    for _ in range(runs):
        began = time.perf_counter()
        tokenizer(text, add_special_tokens=False)
        found.append(1000 * (time.perf_counter() - began))
    return found


def _median(values: list[float]) -> float:
    return round(statistics.median(values), 1)


# ---------------------------------------------------------------------------------------------------------------
# Machine and report


def frames_as(preset: dict[str, Any]) -> str:
    kind = preset.get("frames_as", "images")
    repeat = preset.get("frames_per_keyframe", 1)
    return f"{kind} x{repeat}" if repeat != 1 else kind


def _shapes(shapes: dict[str, list[int]]) -> str:
    short = {"pixel_values": "img", "pixel_values_videos": "vid"}
    return " ".join(f"{short.get(k, k)} {'x'.join(map(str, v))}" for k, v in shapes.items())


def report(rows: list[dict[str, Any]], extra: list[dict[str, Any]], header: list[str], threads: list[int],
           runs: int) -> str:
    columns = ["family", "preset", "frames as", "sizes", "input tokens", "pixel_values shape(s)",
               *[f"ms {n} thr" for n in threads], "runs", "tok ms"]
    table = [[r["family"], r["preset"], r["frames_as"], r["sizes"], f"{r['input_tokens']} ({r['vision_tokens']} vis)",
              _shapes(r["pixel_shapes"]), *[f"{r['median_ms'][str(n)]:.1f}" for n in threads], str(r["runs"]),
              f"{r['tokenize_ms']:.1f}"] for r in rows]
    widths = [max(len(c), *(len(line[i]) for line in table)) for i, c in enumerate(columns)]
    numeric = {4, *range(6, len(columns))}

    def line(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if i in numeric else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    lines = [*header, "", line(columns), "-" * len(line(columns)), *(line(cells) for cells in table)]
    lines += ["", f"median ms per request, processor([result], [question]) only, {runs} runs after 1 warm-up; "
              "tok ms: tokenizing the request's text alone (tiny 400-token BPE, 1 thread)",
              "vis: image and video placeholder tokens; the rest is text in the tiny tokenizer's tokens"]
    for r in rows:
        if r["fallback"]:
            lines.append(f"{r['family']}: tiny sizes, {r['fallback']}")
    if extra:
        lines += ["", "tiny-sizes families, their image and video processors at class defaults (the tokens stay the tiny "
                  "model's, so not a request a model takes: pixel work only)", ""]
        sub = ["family", "class tile", "preset tile", "pixel_values shape(s)", *[f"ms {n} thr" for n in threads]]
        cells = [[e["family"], str(e["class_tile"]), str(e["preset_tile"]), _shapes(e["pixel_shapes"]),
                  *[f"{e['median_ms'][str(n)]:.1f}" for n in threads]] for e in extra]
        w = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(sub)]
        fmt = lambda xs: "  ".join(c.rjust(n) if i >= 4 or i in (1, 2) else c.ljust(n)  # noqa: E731
                                   for i, (c, n) in enumerate(zip(xs, w))).rstrip()
        lines += [fmt(sub), "-" * len(fmt(sub)), *(fmt(x) for x in cells)]
        lines.append("class tile: the class defaults' tile side; preset tile: the preset's plot_size, its checkpoint's tile")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=7, help="timed runs per family and thread count, after 1 warm-up (7)")
    parser.add_argument("--families", default=",".join(tiny_hf.FAMILIES),
                        help="comma-separated subset of tests/tiny_hf.py FAMILIES (all)")
    parser.add_argument("--threads", default="1,2", help="torch thread counts, comma-separated (1,2)")
    parser.add_argument("--video", type=Path, default=DEFAULT_VIDEO, help="the video encoded once per preset (room.mp4)")
    parser.add_argument("--question", default=QUESTION, help=f"the question of every request ({QUESTION!r})")
    parser.add_argument("--max-wait", type=float, default=LOAD_WAIT_S,
                        help=f"seconds to wait at the start for a load average <= {LOAD_LIMIT} ({LOAD_WAIT_S:g})")
    parser.add_argument("--json", type=Path,
                        help="results file (default benchmarks/results/processors-<cpu kind>.json; the report beside "
                             "it as .txt)")
    args = parser.parse_args(argv)
    args.families = args.families.split(",")
    unknown = sorted(set(args.families) - set(tiny_hf.FAMILIES))
    if unknown:
        parser.error(f"unknown families {unknown}; known: {', '.join(tiny_hf.FAMILIES)}")
    args.threads = [int(n) for n in args.threads.split(",")]
    if args.runs < 1 or min(args.threads) < 1:
        parser.error("--runs and --threads must be >= 1")
    if not args.video.is_file():
        parser.error(f"--video {args.video}: no such file")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    machine = machine_record()
    kind = cpu_kind(machine["cpu"])
    args.json = args.json or HERE / "results" / f"processors-{kind}.json"
    load_start, waited = wait_for_load(LOAD_LIMIT, args.max_wait, LOAD_POLL_S)
    source_start = source_state(["tests/tiny_hf.py", "transforms"])
    print(f"load average {load_start[0]:.2f} at the start (waited {waited:.0f} s); encoding {args.video.name}",
          file=sys.stderr)
    results, encoding = encode_all(args.video, args.families)
    jobs, batches = [], {}
    for family in args.families:
        result = results[family]
        entry = prepare(family, result, args.question)
        batch, messages = call(entry["processor"], result, args.question)
        batches[family] = batch
        jobs.append({"family": family, "kind": "request", "processor": entry["processor"], "result": result,
                     "entry": entry, "messages": sorted(set(entry["messages"] + messages))})
        print(f"  {family}: {entry['sizes']}", file=sys.stderr)
        if entry.get("pixel_only") is not None:
            jobs.append({"family": family, "kind": "pixel_only", "processor": entry["pixel_only"], "result": result,
                         "entry": entry, "batch": call(entry["pixel_only"], result, args.question)[0]})
    loads = time_jobs(jobs, args.question, args.threads, args.runs)
    rows, extra = [], []
    for job in jobs:
        family, processor, result, entry = job["family"], job["processor"], job["result"], job["entry"]
        timing = {"median_ms": {str(n): _median(t) for n, t in job["ms"].items()},
                  "ms": {str(n): [round(x, 2) for x in t] for n, t in job["ms"].items()}}
        if job["kind"] == "pixel_only":
            extra.append({"family": family, "class_tile": tile_side(processor.processor.image_processor),
                          "preset_tile": (processor.preset.get("plot_size") or [None])[0],
                          "pixel_shapes": describe(family, processor, job["batch"])["pixel_shapes"], **timing,
                          "settings": entry["default_settings"]})
            continue
        batch = batches[family]
        rows.append({"family": family, "preset": Path(str(processor.seetrek.config.preset)).stem,
                     "frames_as": frames_as(processor.preset), "sizes": entry["sizes"], "fallback": entry["fallback"],
                     **describe(family, processor, batch), **timing, "runs": args.runs,
                     "tokenize_ms": _median(time_tokenizer(processor, batch, args.runs)),
                     "keyframes": list(result.keyframes.shape), "bev": list(result.bev.shape),
                     "trajectory_3d": list(result.trajectory_3d.shape), "processor": type(processor.processor).__name__,
                     "settings": entry["default_settings"] if entry["fallback"] is None else entry["tiny_settings"],
                     "messages": job["messages"]})
    load_end = os.getloadavg()
    source_end = source_state(["tests/tiny_hf.py", "transforms"])
    total_s = time.perf_counter() - started
    cpu, analysis = machine["cpu"], results[args.families[0]].analysis
    config = config_from_preset(args.families[0])
    header = [f"CPU: {cpu['model']}, {cpu['cores']} cores, flags {' '.join(cpu['flags'])}; torch {torch.__version__}, "
              f"transformers {metadata.version('transformers')}",
              f"input: {args.video.name} ({analysis.size[1]}x{analysis.size[0]}, {analysis.num_frames} "
              f"frames), SeeTrek(config_from_preset(family)): N={config.interval}, K={config.keyframes}; analysed once ({encoding['analyze_s'][0]:.1f} s), encoded per "
              f"preset; question {args.question!r}",
              f"load average (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in load_start)} at the start (waited "
              f"{waited:.0f} s), {' '.join(f'{x:.2f}' for x in load_end)} at the end"]
    text = report(rows, extra, header, args.threads, args.runs)
    if source_end["sources_sha256"] != source_start["sources_sha256"]:
        text += (f"\n\nnote: sources changed on disk during the run ({source_start['sources_sha256']} -> "
                 f"{source_end['sources_sha256']}); this process imported them once, at its start")
    text += f"\n\ntotal {total_s:.0f} s"
    print(text)
    document = {
        "settings": {"runs": args.runs, "warmup": 1, "threads": args.threads, "families": args.families,
                     "video": str(args.video.relative_to(ROOT) if args.video.is_relative_to(ROOT) else args.video),
                     "question": args.question},
        "environment": {**versions(PACKAGES), "machine_record": machine, "cpu_kind": kind,
                        "load_average_start": list(load_start), "load_average_end": list(load_end),
                        "load_wait_s": waited, "source_start": source_start, "source_end": source_end},
        "encoding": encoding,
        "load_average_after_each_round": loads,
        "results": rows,
        "class_default_pixels": extra,
        "total_s": round(total_s, 1),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(document, indent=1) + "\n")
    args.json.with_suffix(".txt").write_text(text + "\n")
    print(f"wrote {args.json} and {args.json.with_suffix('.txt').name}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Exact ONNX graph rewrites: a convolution whose activation is split by channel becomes one per part.

YOLO's C2f/C3k2 blocks run a 1x1 convolution with SiLU and split its output channels in two. On the CPU,
onnxruntime keeps convolutions in its blocked NCHWc layout, but ``Split`` has no blocked kernel: every
split costs a conversion out of the layout and one back in per part, and the blocked ``Concat`` that
follows is lost too. A convolution per part, each with its own rows of the weights, computes the same
output channels with no split at all (60 layout conversions of YOLO26n become 32, ~9% of its time).

The arithmetic of an output channel can still depend on how many channels a convolution has (the
kernel onnxruntime picks by shape), so :func:`rewrite_exactly` keeps a rewrite only when onnxruntime's
outputs stay bit for bit the same on probe inputs of several shapes and thread counts.
"""

from __future__ import annotations

import collections
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence, Union

import numpy as np

__all__ = ["ChannelSplit", "find_channel_splits", "split_convolutions", "rewrite_exactly"]

# (H, W) of the probe inputs, multiples of the stride 32 as letterboxed: a 4:3 frame at 640 and at 320,
# square, portrait and 16:9
PROBE_SIZES = ((480, 640), (256, 320), (640, 640), (640, 480), (384, 640))


@dataclass(frozen=True)
class ChannelSplit:
    """An ungrouped ``Conv -> Sigmoid -> Mul`` (SiLU) whose output only a channel ``Split`` reads (nodes
    with unique names: unnamed graphs are left alone)."""

    conv: str  # node names
    sigmoid: str
    mul: str
    split: str
    sizes: tuple[int, ...]  # output channels of each part


def find_channel_splits(model) -> list[ChannelSplit]:
    """The SiLU convolutions of an ONNX model whose outputs are split along channels, in graph order."""
    from onnx import helper, numpy_helper

    graph = model.graph
    producer = {output: node for node in graph.node for output in node.output}
    # a graph output counts as one more reader: the chain that writes it must stay
    readers = collections.Counter([name for node in graph.node for name in node.input]
                                  + [output.name for output in graph.output])
    weights = {tensor.name: tensor for tensor in graph.initializer}
    names = collections.Counter(node.name for node in graph.node)  # the rewrite finds its nodes by name
    found = []
    for split in graph.node:
        attributes = {a.name: helper.get_attribute_value(a) for a in split.attribute}
        if split.op_type != "Split" or attributes.get("axis") != 1 or len(split.input) != 2 or split.input[1] not in weights:
            continue
        mul = producer.get(split.input[0])
        if mul is None or mul.op_type != "Mul" or readers[mul.output[0]] != 1:
            continue
        conv, sigmoid = producer.get(mul.input[0]), producer.get(mul.input[1])
        if (conv is None or sigmoid is None or conv.op_type != "Conv" or sigmoid.op_type != "Sigmoid"
                or sigmoid.input[0] != conv.output[0] or readers[conv.output[0]] != 2 or readers[sigmoid.output[0]] != 1
                or len(conv.input) != 3 or not {conv.input[1], conv.input[2]} <= set(weights)
                or any(a.name == "group" and a.i != 1 for a in conv.attribute)):
            continue
        if any(not node.name or names[node.name] != 1 for node in (conv, sigmoid, mul, split)):
            continue
        sizes = tuple(int(s) for s in numpy_helper.to_array(weights[split.input[1]]))
        if sum(sizes) != weights[conv.input[1]].dims[0]:
            continue
        found.append(ChannelSplit(conv.name, sigmoid.name, mul.name, split.name, sizes))
    return found


def split_convolutions(model, splits: Iterable[ChannelSplit]):
    """A copy of ``model`` in which each of ``splits`` is one ``Conv -> Sigmoid -> Mul`` per part.

    Each part's convolution takes its rows of the weights and bias and writes the output the split
    wrote, at the split's place in the graph; weights no node reads any more are dropped.
    """
    import onnx
    from onnx import helper, numpy_helper

    rewritten = onnx.ModelProto()
    rewritten.CopyFrom(model)
    graph = rewritten.graph
    nodes = {node.name: node for node in graph.node}
    weights = {tensor.name: tensor for tensor in graph.initializer}
    replaced, dropped = {}, set()
    for split in splits:
        conv, sigmoid, mul, node = (nodes[name] for name in (split.conv, split.sigmoid, split.mul, split.split))
        kernel, bias = (numpy_helper.to_array(weights[name]) for name in conv.input[1:])
        attributes = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
        parts, start = [], 0
        for part, (size, output) in enumerate(zip(split.sizes, node.output)):
            names = {key: f"{conv.name}/part{part}/{key}" for key in ("weight", "bias", "conv", "sigmoid")}
            graph.initializer.extend([numpy_helper.from_array(kernel[start : start + size].copy(), names["weight"]),
                                      numpy_helper.from_array(bias[start : start + size].copy(), names["bias"])])
            parts += [
                helper.make_node("Conv", [conv.input[0], names["weight"], names["bias"]], [names["conv"]],
                                 name=names["conv"], **attributes),
                helper.make_node("Sigmoid", [names["conv"]], [names["sigmoid"]], name=names["sigmoid"]),
                helper.make_node("Mul", [names["conv"], names["sigmoid"]], [output], name=f"{mul.name}/part{part}"),
            ]
            start += size
        replaced[split.split] = parts
        dropped |= {split.conv, split.sigmoid, split.mul}
    order = [new for node in graph.node if node.name not in dropped for new in replaced.get(node.name, [node])]
    del graph.node[:]
    graph.node.extend(order)
    read = {name for node in graph.node for name in node.input}
    kept = [tensor for tensor in graph.initializer if tensor.name in read]
    del graph.initializer[:]
    graph.initializer.extend(kept)
    onnx.checker.check_model(rewritten)
    return rewritten


def _outputs(model, inputs: Sequence[np.ndarray], threads: Sequence[int]) -> list[np.ndarray]:
    """onnxruntime's first output for every input at every intra-op thread count (0: its default)."""
    import onnxruntime as ort

    serialized = model.SerializeToString()
    name = model.graph.input[0].name
    found = []
    for count in threads:
        options = ort.SessionOptions()
        options.intra_op_num_threads = count
        session = ort.InferenceSession(serialized, options, providers=["CPUExecutionProvider"])
        found += [session.run(None, {name: x})[0] for x in inputs]
    return found


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return all(x.shape == y.shape and x.tobytes() == y.tobytes() for x, y in zip(a, b))


def rewrite_exactly(source: Union[str, os.PathLike], target: Union[str, os.PathLike],
                    sizes: Sequence[tuple[int, int]] = PROBE_SIZES) -> tuple[int, int]:
    """Write ``source`` to ``target`` with every channel split rewritten that leaves outputs unchanged.

    The probes are seeded uniform images ``(1, 3, H, W)`` in [0, 1] at each of ``sizes``, run on one
    thread and on onnxruntime's default thread count. All splits are tried at once first; if that
    changes any output, each is tried alone and kept only if it changes none, then the kept ones
    together are checked again.

    Returns:
        (kept, found): the splits rewritten and the splits found.
    """
    import onnx

    model = onnx.load(str(source))
    found = find_channel_splits(model)
    generator = np.random.default_rng(0)
    inputs = [generator.random((1, 3, h, w), dtype=np.float32) for h, w in sizes]
    threads = (1, 0)  # the analysis' single-threaded calls, and onnxruntime's default
    expected = _outputs(model, inputs, threads)

    def exact(splits: list[ChannelSplit]):
        """The model with ``splits`` rewritten, or None if that changes an output."""
        rewritten = split_convolutions(model, splits)
        return rewritten if _same(expected, _outputs(rewritten, inputs, threads)) else None

    kept, rewritten = found, exact(found) if found else model
    if rewritten is None:
        kept = [split for split in found if exact([split]) is not None]
        rewritten = exact(kept) if kept else None
        if rewritten is None:
            kept, rewritten = [], model
    Path(target).write_bytes(rewritten.SerializeToString())
    return len(kept), len(found)

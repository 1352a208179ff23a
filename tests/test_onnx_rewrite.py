"""Channel-split rewrites of ONNX graphs: found where they apply, exact where they are kept."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from seetrek_torch.semantics import onnx_rewrite
from seetrek_torch.semantics.onnx_rewrite import find_channel_splits, rewrite_exactly, split_convolutions

SIZES = ((32, 48), (64, 32))


def _silu(prefix: str, source: str, weight: np.ndarray, nodes: list, weights: list, group: int = 1) -> str:
    weights += [numpy_helper.from_array(weight, f"{prefix}.w"),
                numpy_helper.from_array(np.linspace(-0.1, 0.1, weight.shape[0], dtype=np.float32), f"{prefix}.b")]
    nodes += [helper.make_node("Conv", [source, f"{prefix}.w", f"{prefix}.b"], [f"{prefix}.c"], name=f"{prefix}.conv",
                               pads=[1, 1, 1, 1], group=group),
              helper.make_node("Sigmoid", [f"{prefix}.c"], [f"{prefix}.s"], name=f"{prefix}.sigmoid"),
              helper.make_node("Mul", [f"{prefix}.c", f"{prefix}.s"], [f"{prefix}.y"], name=f"{prefix}.mul")]
    return f"{prefix}.y"


def _split(prefix: str, source: str, sizes: list[int], nodes: list, weights: list) -> list[str]:
    weights.append(numpy_helper.from_array(np.array(sizes, dtype=np.int64), f"{prefix}.sizes"))
    outputs = [f"{prefix}.{i}" for i in range(len(sizes))]
    nodes.append(helper.make_node("Split", [source, f"{prefix}.sizes"], outputs, name=f"{prefix}.split", axis=1))
    return outputs


def _model() -> onnx.ModelProto:
    """Three SiLU convolutions split by channel: a plain one (rewritable), a grouped one, and one whose
    activation is also read elsewhere (neither rewritable); a C2f-like concat joins the parts."""
    rng = np.random.default_rng(1)
    nodes, weights = [], []

    def kernel(out: int, inp: int) -> np.ndarray:
        return rng.normal(0, 0.3, (out, inp, 3, 3)).astype(np.float32)

    plain = _split("a", _silu("a", "x", kernel(32, 3), nodes, weights), [16, 16], nodes, weights)
    inner = _silu("inner", plain[1], kernel(16, 16), nodes, weights)
    joined = "joined"
    nodes.append(helper.make_node("Concat", [plain[0], plain[1], inner], [joined], name="concat", axis=1))
    grouped = _split("g", _silu("g", joined, kernel(48, 24), nodes, weights, group=2), [16, 32], nodes, weights)
    shared = _silu("s", grouped[1], kernel(32, 32), nodes, weights)
    kept = _split("s", shared, [8, 24], nodes, weights)
    nodes.append(helper.make_node("Concat", [grouped[0], kept[0], kept[1], shared], ["y"], name="out", axis=1))
    graph = helper.make_graph(nodes, "splits", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, "h", "w"])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 80, "h", "w"])], weights)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run(model: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]


def _inputs() -> list[np.ndarray]:
    return [np.random.default_rng(2).random((1, 3, h, w), dtype=np.float32) for h, w in SIZES]


def test_finds_only_ungrouped_convolutions_whose_activation_only_a_split_reads():
    found = find_channel_splits(_model())
    assert [(s.conv, s.split, s.sizes) for s in found] == [("a.conv", "a.split", (16, 16))]


def test_unnamed_nodes_are_not_rewritten():
    model = _model()
    next(node for node in model.graph.node if node.name == "a.sigmoid").name = ""
    assert find_channel_splits(model) == []


def test_a_chain_that_is_also_a_graph_output_is_not_rewritten():
    model = _model()
    model.graph.output.append(helper.make_tensor_value_info("a.c", TensorProto.FLOAT, [1, 32, "h", "w"]))
    assert find_channel_splits(model) == []


def test_split_convolutions_computes_the_same_channels_without_a_split():
    model = _model()
    rewritten = split_convolutions(model, find_channel_splits(model))
    ops = [node.op_type for node in rewritten.graph.node]
    assert ops.count("Split") == 2 and ops.count("Conv") == 5  # the grouped and the shared splits stay
    assert "a.w" not in {tensor.name for tensor in rewritten.graph.initializer}  # the whole kernel is gone
    for x in _inputs():
        np.testing.assert_allclose(_run(rewritten, x), _run(model, x), rtol=1e-5, atol=1e-6)


def test_rewrite_exactly_keeps_only_rewrites_that_change_no_output(tmp_path, monkeypatch):
    source, target = tmp_path / "source.onnx", tmp_path / "target.onnx"
    onnx.save(_model(), source)
    kept, found = rewrite_exactly(source, target, sizes=SIZES)
    assert (kept, found) == (1, 1)  # here the rewrite is exact: every output channel is computed alike
    for x in _inputs():
        assert _run(onnx.load(target), x).tobytes() == _run(_model(), x).tobytes()

    real = onnx_rewrite.split_convolutions

    def inexact(model, splits):  # a rewrite that would change the outputs in the last bit
        rewritten = real(model, splits)
        for tensor in rewritten.graph.initializer:
            if tensor.name == "a.conv/part1/bias":
                tensor.CopyFrom(numpy_helper.from_array(np.nextafter(numpy_helper.to_array(tensor), 1), tensor.name))
        return rewritten

    monkeypatch.setattr(onnx_rewrite, "split_convolutions", inexact)
    assert rewrite_exactly(source, target, sizes=SIZES) == (0, 1)
    assert [node.op_type for node in onnx.load(target).graph.node].count("Split") == 3


def test_the_built_detector_has_its_exact_channel_splits_rewritten(built_detector):
    model = onnx.load(built_detector)
    # YOLO26n has 9 channel splits after SiLU convolutions; on this machine's CPU 7 of them rewrite exactly
    # (two convolutions of 256 channels do not), and the 2 splits inside attention are not of that kind
    assert len(find_channel_splits(model)) <= 2
    assert [node.op_type for node in model.graph.node].count("Split") <= 4


def test_a_failed_rewrite_keeps_the_plain_export_with_a_warning(tmp_path, monkeypatch):
    from seetrek_torch.semantics import detector_build

    def broken(source, target):
        raise RuntimeError("no rewrite today")

    monkeypatch.setenv("SEETREK_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(detector_build, "rewrite_exactly", broken)
    with pytest.warns(UserWarning, match="no rewrite today"):
        path = detector_build.build_detector()
    model = onnx.load(path)
    assert len(find_channel_splits(model)) == 9  # the export as Ultralytics wrote it
    assert not list(path.parent.glob(".build-*"))  # the work dir is gone

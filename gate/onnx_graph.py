"""The per-epoch ONNX graph of a network (torch-free): the check that a stored graph is the
project exporter's graph of given weights, and the one way to open an ONNX Runtime session on it.

Kept apart from :mod:`gate.nets` so the learned gates' inference (:mod:`gate.learned`) runs
without importing torch (4-5 s of a cold ``fgo-run`` on the busy 2-core machine) or the
``onnx`` package: only protobuf's generated classes and ``onnxruntime``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["ONNX_EXPORTER_OPS", "onnx_session", "run_epoch_graph", "stored_graph_problem"]

#: ONNX operators the project's exporter (torch.onnx, opset 17, :meth:`NetEstimator.export_epoch_onnx`)
#: emits for the per-epoch networks (attn_lstm with/without attention and BiLSTM, lstm). A graph
#: stored in a model file is run only if it has exactly the exporter's shape: these default-domain
#: operators, no functions or subgraphs, input ``x``, outputs ``logit``/``err``, and initializers
#: holding exactly the values of the network's weights (see :func:`stored_graph_problem`).
ONNX_EXPORTER_OPS = frozenset({
    "Add", "Cast", "Concat", "Constant", "ConstantOfShape", "Div", "Equal", "Expand", "Gather", "Gemm", "LSTM",
    "MatMul", "Mul", "Relu", "Reshape", "Shape", "Slice", "Softmax", "Sqrt", "Squeeze", "Transpose", "Unsqueeze",
    "Where", "Sub", "Neg", "Sigmoid", "Tanh", "ReduceSum", "ReduceMean", "Identity",
})
#: the exporter's Constant nodes are shapes, indices and scalars: a larger one is not ours
_ONNX_MAX_CONSTANT_ELEMENTS = 4096


def _onnx_protos():
    """The ONNX protobuf classes without importing the ``onnx`` package: its import pulls in
    ml_dtypes (3-5 s on the busy 2-core machine), the generated ``onnx_ml_pb2`` needs only
    protobuf (~0.1 s). None if onnx is not installed."""
    import importlib.util
    import sys
    from pathlib import Path

    if "onnx" in sys.modules:
        return sys.modules["onnx"].onnx_ml_pb2
    cached = sys.modules.get("_fgo_onnx_ml_pb2")
    if cached is not None:
        return cached
    spec = importlib.util.find_spec("onnx")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(list(spec.submodule_search_locations)[0]) / "onnx_ml_pb2.py"
    sub = importlib.util.spec_from_file_location("_fgo_onnx_ml_pb2", path)
    module = importlib.util.module_from_spec(sub)
    sub.loader.exec_module(module)
    sys.modules["_fgo_onnx_ml_pb2"] = module
    return module


def stored_graph_problem(blob: bytes, weights: list[NDArray]) -> str | None:
    """Why the ONNX graph ``blob`` is not the project's export of a network with ``weights``
    (the state-dict arrays), or None when it is.

    Checked without running it: parses (protobuf size bounded by the caller), opset 17 of the
    default domain only, no local functions, every node's operator in
    :data:`ONNX_EXPORTER_OPS` with no graph-valued attribute (no If/Loop/Scan bodies), small
    Constant nodes, the input/output signature, and the multiset of initializer values equal
    to the multiset of weight values (the exporter reorders LSTM gates and concatenates
    biases, but adds or changes no number). Cost: ~10 ms for the shipped models, against
    0.4-9 s for a fresh export (torch's exporter import dominates a cold process).
    """
    pb = _onnx_protos()
    if pb is None:  # pragma: no cover - onnx is a dependency of the exporter
        return "the onnx package is missing"
    try:
        model = pb.ModelProto.FromString(blob)
    except Exception as err:  # noqa: BLE001 - protobuf raises several types on damage
        return f"not an ONNX model ({type(err).__name__})"
    if [(o.domain or "") for o in model.opset_import] != [""] or model.opset_import[0].version != 17:
        return "opsets other than the default domain's 17"
    if len(model.functions) or len(model.graph.sparse_initializer):
        return "local functions or sparse initializers"
    g = model.graph
    if [i.name for i in g.input] != ["x"] or [o.name for o in g.output] != ["logit", "err"]:
        return "inputs/outputs are not x -> logit, err"
    for node in g.node:
        if (node.domain or "") != "" or node.op_type not in ONNX_EXPORTER_OPS:
            return f"operator {node.domain}:{node.op_type} is not one the exporter emits"
        for a in node.attribute:
            if a.type in (pb.AttributeProto.GRAPH, pb.AttributeProto.GRAPHS):
                return f"{node.op_type} carries a subgraph"
            if a.type == pb.AttributeProto.TENSOR and int(np.prod(a.t.dims)) > _ONNX_MAX_CONSTANT_ELEMENTS:
                return f"{node.op_type} holds a constant of {int(np.prod(a.t.dims))} elements"
    n_weights = int(sum(w.size for w in weights))
    sizes = [int(np.prod(t.dims)) for t in g.initializer]
    if sum(sizes) != n_weights or any(t.data_location == pb.TensorProto.EXTERNAL for t in g.initializer):
        return f"initializers hold {sum(sizes)} numbers, the network {n_weights}"
    values = []
    for t, n in zip(g.initializer, sizes):
        if t.data_type != pb.TensorProto.FLOAT:
            return f"initializer {t.name!r} is not float32"
        v = np.frombuffer(t.raw_data, dtype="<f4") if t.raw_data else np.asarray(t.float_data, dtype=np.float32)
        if v.size != n:
            return f"initializer {t.name!r} holds {v.size} numbers for shape {list(t.dims)}"
        values.append(v)
    stored = np.sort(np.concatenate(values)) if values else np.zeros(0, np.float32)
    ours = np.sort(np.concatenate([np.asarray(w, dtype=np.float32).ravel() for w in weights]))
    if not np.array_equal(stored, ours):
        return "initializer values are not the network's weights"
    return None


def onnx_session(blob: bytes):
    """An ONNX Runtime session of ``blob`` on one CPU thread (one epoch is ~20 short sequences:
    more threads cost more in synchronisation than they save, and leave the other core to the
    smoother). Raises what ``onnxruntime`` raises on a graph it cannot run."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(blob, opts, providers=["CPUExecutionProvider"])


def run_epoch_graph(session, Z: NDArray, error_scale_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One receiver epoch through a network's per-epoch graph on ONNX Runtime (``session`` from
    :func:`onnx_session`): normalised ``Z`` (n, T, 5) -> p(NLOS) (n,) and the pseudorange error
    (n,), m (the graph's logit through the sigmoid, its error times ``error_scale_m``)."""
    logit, err = session.run(None, {"x": np.ascontiguousarray(Z, dtype=np.float32)})
    p = 1.0 / (1.0 + np.exp(-logit.astype(np.float64)))
    return p, err.astype(np.float64) * float(error_scale_m)

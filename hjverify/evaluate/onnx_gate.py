"""The gate an ONNX critic passes before onnxruntime sees it: the graph must be plain data with bounded cost.

A standard-operator feed-forward graph is data: onnxruntime evaluates it without running code from the file. The
checks here (:func:`check_graph`) refuse anything else — custom domains, functions, subgraphs, external or
sparse tensors — and bound, before anything runs, the size of every intermediate tensor per input row (from shape
inference) and the arithmetic per row; the evaluation batch is chosen from those bounds.
"""

from __future__ import annotations

import numpy as np

from ..errors import CriticError

#: The operators a feed-forward critic is made of. None of them creates a tensor whose size comes from data
#: (no ConstantOfShape, Expand, Tile, Range, Resize, Pad) or holds a subgraph (no If, Loop, Scan), so the sizes of
#: every intermediate tensor follow from shape inference and can be bounded before anything runs.
ONNX_OPERATORS = frozenset("""
    Abs Add And BatchNormalization Cast Ceil Clip Concat Constant Cos Div Dropout Elu Equal Erf Exp Flatten Floor
    Gather Gelu Gemm Greater GreaterOrEqual HardSigmoid HardSwish Identity LayerNormalization LeakyRelu Less
    LessOrEqual Log LogSoftmax MatMul Max Mean Min Mish Mul Neg Not Or Pow PRelu Reciprocal ReduceMax ReduceMean
    ReduceMin ReduceSum Relu Reshape Selu Shape Sigmoid Sign Sin Slice Softmax Softplus Softsign Split Sqrt Squeeze
    Sub Sum Tanh Transpose Unsqueeze Where Xor
""".split())
MAX_ONNX_NODES = 10_000
MAX_ROW_ELEMENTS = 1 << 22  #: largest intermediate tensor per input row (4 Mi elements)
MAX_ROW_FLOPS = 1 << 26  #: arithmetic per input row (64 Mi multiply-adds: an MLP of four 4096-wide layers)
MAX_ONNX_BYTES = 64 << 20  #: largest ONNX file read (parsing can take several times the file's size)
MAX_TYPED_ELEMENTS = 1 << 20  #: initializer values stored as protobuf lists instead of raw bytes
MAX_EVAL_ELEMENTS = 1 << 26  #: the evaluation batch is chosen so no intermediate exceeds this (256 MiB float32)
MAX_BATCH_FLOPS = 1 << 31  #: and so one batch takes about a second at most (Ctrl-C is honoured between batches)


def check_graph(path, model, d: int) -> tuple[int, float]:
    """Only what onnxruntime evaluates as plain data: standard feed-forward operators (:data:`ONNX_OPERATORS`),
    no external data, no functions or subgraphs, no sparse tensors, one float32 ``[N, d]`` input and one output,
    and every intermediate tensor's size known from shape inference and bounded per input row, and the arithmetic
    per row bounded. Returns the largest intermediate's elements per row and the operations per row."""
    _check_contents(path, model)
    shapes = _inferred_shapes(path, model, _the_input(path, model, d), d)
    return _row_bounds(path, model, shapes, d)


def _bad(path, why: str) -> CriticError:
    return CriticError(f"{path}: ONNX model refused: {why}", param="model")


def _external(t) -> bool:
    from onnx import TensorProto

    return t.data_location == TensorProto.EXTERNAL or len(t.external_data) > 0


def _check_contents(path, model) -> None:
    """Standard operators only, no functions, subgraphs, sparse or external tensors, bounded sizes."""
    from onnx import AttributeProto

    def bad(why):
        return _bad(path, why)

    for op in model.opset_import:
        if op.domain not in ("", "ai.onnx"):
            raise bad(f"custom operator domain {op.domain!r}; only the standard ONNX operators are accepted")
    if len(model.functions):
        raise bad("it defines model-local functions")
    g = model.graph
    if len(g.node) > MAX_ONNX_NODES:
        raise bad(f"{len(g.node)} nodes, more than {MAX_ONNX_NODES}")
    if len(g.sparse_initializer):
        raise bad("it has sparse initializers")
    for t in g.initializer:
        if _external(t):
            raise bad(f"initializer {t.name!r} keeps its data in an external file")
        typed = sum(len(getattr(t, f)) for f in ("float_data", "int32_data", "int64_data", "double_data",
                                                 "uint64_data", "string_data"))
        if typed > MAX_TYPED_ELEMENTS:
            raise bad(f"initializer {t.name!r} stores {typed:,} values as a protobuf list (limit "
                      f"{MAX_TYPED_ELEMENTS:,}; raw_data has no limit but the file's size)")
    for node in g.node:
        where = f"node {node.name or node.op_type!r}"
        if node.domain not in ("", "ai.onnx"):
            raise bad(f"{where} uses the custom domain {node.domain!r}")
        if node.op_type not in ONNX_OPERATORS:
            raise bad(f"{where}: operator {node.op_type!r} is not one hjverify evaluates (feed-forward operators "
                      "only: no control flow, no data-dependent sizes)")
        for attr in node.attribute:
            if attr.type in (AttributeProto.GRAPH, AttributeProto.GRAPHS):
                raise bad(f"{where} holds a subgraph")
            if attr.type in (AttributeProto.SPARSE_TENSOR, AttributeProto.SPARSE_TENSORS):
                raise bad(f"{where} holds a sparse tensor")
            if attr.type == AttributeProto.TENSOR and _external(attr.t):
                raise bad(f"{where} keeps a tensor in an external file")


def _the_input(path, model, d: int):
    """The one float32 ``[N, d]`` input (with a free batch dimension) and the one output."""
    from onnx import TensorProto

    g = model.graph
    inputs = [i for i in g.input if i.name not in {t.name for t in g.initializer}]
    if len(inputs) != 1 or len(g.output) != 1:
        raise _bad(path, f"it has {len(inputs)} inputs and {len(g.output)} outputs; a critic maps one [N, {d}] "
                         "input to one [N, n_actions] output")
    tt = inputs[0].type.tensor_type
    dims = tt.shape.dim
    if (tt.elem_type != TensorProto.FLOAT or len(dims) != 2 or not dims[1].HasField("dim_value")
            or dims[1].dim_value != d or dims[0].HasField("dim_value")):
        raise _bad(path, f"its input is not float32 [N, {d}] with a free batch dimension N")
    return inputs[0]


def _inferred_shapes(path, model, the_input, d: int) -> dict:
    """Every tensor's dimensions from strict shape inference: fixed sizes, or ``None`` for the batch dimension."""
    import onnx

    def bad(why):
        return _bad(path, why)

    g = model.graph
    dims = the_input.type.tensor_type.shape.dim
    try:
        onnx.checker.check_model(model)
        inferred = onnx.shape_inference.infer_shapes(model, strict_mode=True, data_prop=True)
    except Exception as exc:
        raise bad(f"the ONNX checker rejects it ({str(exc).splitlines()[0][:120]})") from None
    batch = dims[0].dim_param or None
    shapes = {the_input.name: [None, d]}
    for t in g.initializer:
        shapes[t.name] = list(t.dims)
    for v in (*inferred.graph.value_info, *inferred.graph.output):
        t = v.type.tensor_type
        if not t.HasField("shape"):
            raise bad(f"the size of tensor {v.name!r} cannot be inferred before running it")
        dims_v = []
        for dim in t.shape.dim:
            if dim.HasField("dim_value"):
                dims_v.append(int(dim.dim_value))
            elif batch is not None and dim.dim_param == batch:
                dims_v.append(None)  # the batch dimension: once per input row
            else:
                raise bad(f"tensor {v.name!r} has a dimension that is neither fixed nor the input's batch "
                          f"dimension ({dim.dim_param or 'unknown'!s}); its size cannot be bounded per row")
        if dims_v.count(None) > 1:
            raise bad(f"tensor {v.name!r} has the batch dimension twice")
        shapes[v.name] = dims_v
    return shapes


def _row_bounds(path, model, shapes: dict, d: int) -> tuple[int, float]:
    """The largest intermediate per input row and the arithmetic per row, each checked against its limit."""
    g = model.graph
    row_max, flops = d, 0
    for v, dims_v in shapes.items():
        per_row = int(np.prod([x for x in dims_v if x is not None], dtype=np.float64))
        if v not in {t.name for t in g.initializer}:  # initializers are bounded by the file's size
            if per_row > MAX_ROW_ELEMENTS:
                raise _bad(path, f"tensor {v!r} has {per_row:,} elements per input row; the limit is "
                          f"{MAX_ROW_ELEMENTS:,}")
            row_max = max(row_max, per_row)
    for node in g.node:  # a bound on the arithmetic per row: output elements, times the inner size of products
        for out in node.output:
            dims_o = shapes.get(out)
            if dims_o is None:
                continue
            n_out = float(np.prod([x if x is not None else 1 for x in dims_o], dtype=np.float64))
            k = 1.0
            if node.op_type in ("MatMul", "Gemm") and node.input and node.input[0] in shapes:
                a = shapes[node.input[0]]
                trans_a = any(at.name == "transA" and at.i for at in node.attribute)
                k = float((a[-2] if trans_a else a[-1]) or 1) if a else 1.0
            flops += n_out * k
    if flops > MAX_ROW_FLOPS:
        raise _bad(path, f"evaluating it takes about {flops:,.0f} operations per input row; the limit is "
                  f"{MAX_ROW_FLOPS:,}")
    return row_max, max(flops, 1.0)


__all__ = ["MAX_BATCH_FLOPS", "MAX_EVAL_ELEMENTS", "MAX_ONNX_BYTES", "ONNX_OPERATORS", "check_graph"]

"""The gate an ONNX critic passes before onnxruntime sees it: the graph must be plain data with bounded cost.

A standard-operator graph is data: onnxruntime evaluates it without running code from the file. There is no list
of allowed operators; instead :func:`check_graph` establishes, before anything runs, what the audit relies on:

* **Contents.** Only the standard ONNX domain; no model-local functions, no subgraphs (If, Loop, Scan), no sparse
  tensors; external data only beside the model (:func:`embed_external_data`: a plain file name in the model's own
  folder, as ``torch.onnx.export`` writes ``critic.onnx.data``, read by hjverify and embedded, so onnxruntime never
  opens a file); no randomness (RandomNormal…, Bernoulli, Multinomial, Dropout in training mode, BatchNorm in
  training mode): the function audited is the function deployed, call after call.
* **Types.** Every tensor numeric (float, int, bool; no strings, no sequences or maps), the input float32
  ``[N, d]`` with a free batch dimension, the one output float32 or float64 ``[N, n_actions]``.
* **Sizes from inference alone.** Every ``value_info`` and the output's declared shape are removed, then strict
  shape inference must give every tensor's shape as fixed sizes and at most once the batch dimension N: each
  intermediate is (fixed) × N, so its size per input row is known, bounded (:data:`MAX_ROW_ELEMENTS` over all
  tensors together) and so is the arithmetic per row (:data:`MAX_ROW_FLOPS`). The runtime then checks these
  inferred shapes against the real ones on small batches before the first real evaluation.
* **No dependence on the batch size** (:mod:`.onnx_rows`): what ``Shape``/``Size`` read about the batch may only
  size or place tensors (Reshape's shape, Expand, ConstantOfShape, Tile counts, Slice bounds…), never reach the
  values of the output.
* **Row independence** is then proven operator by operator where the operators' semantics allow
  (:func:`.onnx_rows.row_proof`); where they do not, the critic is evaluated one row at a time — exactly as a
  filter deploys it — so the audit still measures the deployed function.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CriticError
from .onnx_rows import ELEMENTWISE, row_proof, taint_reaching_output
from .onnx_shapes import constant_values, refine

MAX_ONNX_NODES = 10_000
MAX_ROW_ELEMENTS = 1 << 22  #: all intermediate tensors together, per input row (4 Mi elements)
MAX_ROW_FLOPS = 1 << 26  #: arithmetic per input row (64 Mi multiply-adds: an MLP of four 4096-wide layers)
MAX_ONNX_BYTES = 64 << 20  #: largest ONNX file read (parsing can take several times the file's size)
MAX_TYPED_ELEMENTS = 1 << 20  #: initializer values stored as protobuf lists instead of raw bytes
MAX_EVAL_ELEMENTS = 1 << 26  #: the evaluation batch keeps all intermediates together under this (512 MiB float64)
MAX_BATCH_FLOPS = 1 << 31  #: and one batch at about a second (interrupts are honoured within a batch too)

#: Operators whose output is random: the function audited would not be the function deployed.
RANDOM_OPERATORS = frozenset({"RandomNormal", "RandomNormalLike", "RandomUniform", "RandomUniformLike",
                              "Multinomial", "Bernoulli"})
#: Operators whose work depends on the values they read (regions of interest, adaptive sampling, box lists), so
#: that no size bound bounds their time.
DATA_COST_OPERATORS = frozenset({"MaxRoiPool", "RoiAlign", "NonMaxSuppression", "TfIdfVectorizer"})
#: Operators whose work hjverify bounds by the elements they read and write (a small constant per element)...
LINEAR_COST_OPERATORS = ELEMENTWISE | frozenset("""
    ArgMax ArgMin BatchNormalization BitCast BlackmanWindow CenterCropPad Col2Im Compress Concat Constant
    ConstantOfShape CumProd CumSum DepthToSpace DequantizeLinear Dropout DynamicQuantizeLinear Expand EyeLike Flatten
    Gather GatherElements GatherND GlobalAveragePool GlobalLpPool GlobalMaxPool GroupNormalization HammingWindow
    HannWindow Hardmax InstanceNormalization LayerNormalization LogSoftmax LpNormalization MaxUnpool
    MeanVarianceNormalization MelWeightMatrix OneHot Pad QuantizeLinear RMSNormalization Range ReduceL1 ReduceL2
    ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean ReduceMin ReduceProd ReduceSum ReduceSumSquare Reshape
    ReverseSequence Scatter ScatterElements ScatterND Shape Size Slice Softmax SpaceToDepth Split Squeeze Swish
    SwiGLU Tile Transpose Trilu Unsqueeze AffineGrid NegativeLogLikelihoodLoss SoftmaxCrossEntropyLoss
""".split())
#: operators whose every element costs a transcendental function (a pow, exp or log: about 25 simple operations)
TRANSCENDENTAL_COST = dict.fromkeys("""
    Pow Exp Log Sin Cos Tan Asin Acos Atan Sinh Cosh Asinh Acosh Atanh Erf Tanh Sigmoid Softplus Elu Selu Celu Gelu
    Mish LpPool GlobalLpPool LpNormalization ReduceLogSumExp ReduceLogSum Softmax LogSoftmax Hardmax""".split(), 32.0)
#: ... and those whose cost :func:`_node_flops` models from their attributes and the sizes of their operands.
MODELLED_COST_OPERATORS = frozenset("""
    MatMul MatMulInteger QLinearMatMul Gemm Conv ConvInteger QLinearConv ConvTranspose DeformConv MaxPool AveragePool
    LpPool LRN Det Einsum LSTM GRU RNN TopK Resize Upsample GridSample DFT STFT
""".split())
#: Tensor element types accepted anywhere in the graph (onnx.TensorProto codes): floats, integers, bool.
NUMERIC_TYPES = frozenset({1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 16})
OUTPUT_TYPES = frozenset({1, 11})  #: float32, float64


@dataclass
class GraphFacts:
    """What the gate established about a graph, for the runtime (:mod:`.onnx_runtime`)."""

    shapes: dict  #: tensor name -> inferred dims (``None`` for the batch dimension)
    types: dict  #: tensor name -> onnx element type
    row_elements: int  #: all intermediates together, per input row
    row_flops: float  #: arithmetic per input row (a bound)
    rows_proven: bool  #: row independence proven from the operators' semantics
    rows_why: str = ""  #: why not, when not
    output: str = ""
    n_out: int = 0
    intermediates: list = field(default_factory=list)  #: node outputs, for the runtime's shape check

    def batch_size(self) -> int:
        """States per evaluation call, from the bounds: memory and about a second of arithmetic per batch."""
        return int(max(1, min(65536, MAX_EVAL_ELEMENTS // max(self.row_elements, 1),
                              MAX_BATCH_FLOPS // max(self.row_flops, 1.0))))


def check_graph(path, model, d: int, n_actions: int | None = None) -> GraphFacts:
    """Check ``model`` (an ``onnx.ModelProto``) as described in the module docstring; raise :class:`CriticError`
    naming the first problem, or return what the runtime needs to evaluate it safely."""
    _check_contents(path, model)
    the_input = _the_input(path, model, d)
    shapes, types = _inferred(path, model, the_input, d)
    out = model.graph.output[0].name
    _check_types(path, model, types, out)
    dims_out = shapes[out]
    if len(dims_out) != 2 or dims_out[0] is not None or (n_actions is not None and dims_out[1] != n_actions):
        want = n_actions if n_actions is not None else "n_actions"
        raise _bad(path, f"its output has shape {_show(dims_out)}, not [N, {want}]")
    leak = taint_reaching_output(model, shapes)
    if leak:
        hint = (" (in-place assignment such as out[:, a] = v exports this way with the legacy exporter: build the "
                "output with torch.stack or torch.cat, or export with dynamo=True)"
                if "Range" in leak and "Scatter" in leak else "")
        raise _bad(path, f"its values depend on the batch size: {leak}; what Shape/Size read may only size "
                         f"tensors (Reshape's shape, Expand, ConstantOfShape, Tile counts), never reach values{hint}")
    row_elements, flops = _row_bounds(path, model, shapes)
    why = row_proof(model, shapes, the_input.name)
    inter = [o for n in model.graph.node for o in n.output if o and o != out]
    return GraphFacts(shapes, types, row_elements, flops, why is None, why or "", out, int(dims_out[1]), inter)


def embed_external_data(path, model) -> dict:
    """Read initializers kept in external files into the model. Each file must be a plain name in the model's own
    folder (no path, no link), a regular file, each tensor's (offset, length) inside it and of its exact size, all
    together at most :data:`MAX_ONNX_BYTES`. Returns ``{file name: sha256}`` of the files read."""
    import hashlib
    import os
    import stat
    from pathlib import Path

    folder, read, total = Path(path).resolve().parent, {}, 0
    for t in model.graph.initializer:
        if not _external(t):
            continue
        info = {e.key: e.value for e in t.external_data}
        name = info.get("location", "")
        if not name or name != os.path.basename(name) or name in (".", "..") or "\\" in name or "\0" in name:
            raise _bad(path, f"initializer {t.name!r} keeps its data in {name!r}; external data must be a file "
                             "beside the model, named without a folder")
        f = folder / name
        try:
            st = os.lstat(f)
        except OSError:
            raise _bad(path, f"initializer {t.name!r} keeps its data in {name!r}, which is not beside the model "
                             "(copy it next to the .onnx file)") from None
        if not stat.S_ISREG(st.st_mode):
            raise _bad(path, f"the external data {name!r} is not a regular file (links are not followed)")
        try:
            offset, length = int(info.get("offset", 0)), int(info.get("length", -1))
        except ValueError:
            raise _bad(path, f"initializer {t.name!r} has a malformed external offset or length") from None
        want = _tensor_bytes(t)
        if length < 0:
            length = want
        if offset < 0 or length != want or offset + length > st.st_size:
            raise _bad(path, f"initializer {t.name!r}: external bytes [{offset}, {offset + length}) do not hold its "
                             f"{want} bytes within {name!r} ({st.st_size} bytes)")
        total += length
        if total > MAX_ONNX_BYTES:
            raise _bad(path, f"its external data exceed the {MAX_ONNX_BYTES >> 20} MiB hjverify reads")
        with open(f, "rb") as fh:
            fh.seek(offset)
            t.raw_data = fh.read(length)
        del t.external_data[:]
        t.data_location = 0  # DEFAULT: the bytes are now in the model
        if name not in read:
            read[name] = hashlib.sha256(f.read_bytes()).hexdigest()
    return read


def _tensor_bytes(t) -> int:
    from onnx import helper

    try:
        itemsize = np.dtype(helper.tensor_dtype_to_np_dtype(t.data_type)).itemsize
    except Exception:
        raise _bad("", f"initializer {t.name!r} has an element type that cannot be read") from None
    return int(np.prod(t.dims, dtype=np.int64)) * itemsize


def _bad(path, why: str) -> CriticError:
    return CriticError(f"{path}: ONNX model refused: {why}", param="model")


def _show(dims) -> str:
    return "[" + ", ".join("N" if x is None else str(x) for x in dims) + "]"


def _external(t) -> bool:
    from onnx import TensorProto

    return t.data_location == TensorProto.EXTERNAL or len(t.external_data) > 0


def _check_contents(path, model) -> None:
    """Standard operators only, no functions, subgraphs, sparse or external tensors, no randomness."""
    def bad(why):
        return _bad(path, why)

    for op in model.opset_import:
        if op.domain not in ("", "ai.onnx"):
            raise bad(f"operator domain {op.domain!r}; only the standard ONNX operators are accepted")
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
    constants = constant_values(model)
    for node in g.node:
        _check_node(bad, node, constants)


def _check_node(bad, node, constants) -> None:
    from onnx import AttributeProto

    where = f"node {node.name or node.op_type!r} ({node.op_type})"
    if node.domain not in ("", "ai.onnx"):
        raise bad(f"{where} uses the operator domain {node.domain!r}")
    if node.op_type in RANDOM_OPERATORS:
        raise bad(f"{where} draws random numbers; a critic must be a deterministic function")
    if node.op_type in DATA_COST_OPERATORS:
        raise bad(f"{where} does work that depends on the values it reads, which no size bound limits")
    if node.op_type not in LINEAR_COST_OPERATORS | MODELLED_COST_OPERATORS | RANDOM_OPERATORS:
        raise bad(f"{where}: hjverify has no bound on the work of operator {node.op_type} (it bounds "
                  f"{len(LINEAR_COST_OPERATORS | MODELLED_COST_OPERATORS)} standard operators; control flow, "
                  "sequences, strings and attention are not among them)")
    if node.op_type == "Dropout" and len(node.input) > 2 and node.input[2]:
        mode = constants.get(node.input[2])
        if mode is None or bool(np.any(mode)):
            raise bad(f"{where} runs in training mode (random); export the critic in eval mode")
    for attr in node.attribute:
        if attr.type in (AttributeProto.GRAPH, AttributeProto.GRAPHS):
            raise bad(f"{where} holds a subgraph (control flow is not accepted)")
        if attr.type in (AttributeProto.SPARSE_TENSOR, AttributeProto.SPARSE_TENSORS):
            raise bad(f"{where} holds a sparse tensor")
        if attr.type == AttributeProto.TENSOR and _external(attr.t):
            raise bad(f"{where} keeps a tensor in an external file")
        if node.op_type == "BatchNormalization" and attr.name == "training_mode" and attr.i:
            raise bad(f"{where} runs in training mode (batch statistics); export the critic in eval mode")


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
    if (not inputs[0].type.HasField("tensor_type") or tt.elem_type != TensorProto.FLOAT or len(dims) != 2
            or not dims[1].HasField("dim_value") or dims[1].dim_value != d or dims[0].HasField("dim_value")):
        raise _bad(path, f"its input is not float32 [N, {d}] with a free batch dimension N")
    return inputs[0]


def _stripped(model, the_input):
    """A copy with every declared intermediate shape removed and the output's shape cleared (types kept), and the
    batch dimension named ``N``: what inference then says is inference's alone."""
    import onnx

    m = onnx.ModelProto()
    m.CopyFrom(model)
    del m.graph.value_info[:]
    for o in m.graph.output:
        if o.type.HasField("tensor_type") and o.type.tensor_type.HasField("shape"):
            for dim in o.type.tensor_type.shape.dim:
                dim.Clear()  # rank kept, sizes left to inference
    for i in m.graph.input:
        if i.name == the_input.name:
            i.type.tensor_type.shape.dim[0].Clear()
            i.type.tensor_type.shape.dim[0].dim_param = "N"
    return m


def _inferred(path, model, the_input, d: int) -> tuple[dict, dict]:
    """Every tensor's dimensions and element type from strict shape inference on the stripped graph: fixed sizes,
    or ``None`` for the batch dimension."""
    import onnx

    g = model.graph
    stripped = _stripped(model, the_input)
    try:
        onnx.checker.check_model(model)
        inferred = refine(stripped, lambda m: onnx.shape_inference.infer_shapes(m, strict_mode=True, data_prop=False))
    except Exception as exc:
        raise _bad(path, f"the ONNX checker rejects it ({str(exc).splitlines()[0][:120]})") from None
    shapes, types = {the_input.name: [None, d]}, {the_input.name: 1}
    for t in g.initializer:
        shapes[t.name], types[t.name] = list(t.dims), int(t.data_type)
    for v in (*inferred.graph.value_info, *inferred.graph.output):
        if not v.type.HasField("tensor_type"):
            raise _bad(path, f"tensor {v.name!r} is not a tensor (sequences, maps and optionals are not accepted)")
        shapes[v.name], types[v.name] = _dims(path, v), int(v.type.tensor_type.elem_type)
    missing = [o for n in g.node for o in n.output if o and o not in shapes]
    if missing:
        raise _bad(path, f"the size of tensor {missing[0]!r} cannot be inferred before running it")
    return shapes, types


def _dims(path, v) -> list:
    t = v.type.tensor_type
    if not t.HasField("shape"):
        raise _bad(path, f"the size of tensor {v.name!r} cannot be inferred before running it")
    dims = []
    for dim in t.shape.dim:
        if dim.HasField("dim_value"):
            dims.append(int(dim.dim_value))
        elif dim.dim_param == "N":
            dims.append(None)  # the batch dimension: once per input row
        else:
            raise _bad(path, f"tensor {v.name!r} has a dimension that inference cannot give as fixed or as the "
                             f"batch size ({dim.dim_param or 'unknown'}); its size cannot be bounded per row")
    if dims.count(None) > 1:
        raise _bad(path, f"tensor {v.name!r} has the batch dimension twice (its size grows as N squared)")
    return dims


def _check_types(path, model, types: dict, out: str) -> None:
    from onnx import TensorProto

    for name, t in types.items():
        if t not in NUMERIC_TYPES:
            kind = TensorProto.DataType.Name(t) if t in TensorProto.DataType.values() else str(t)
            raise _bad(path, f"tensor {name!r} has element type {kind}; only numeric tensors are accepted")
    if types[out] not in OUTPUT_TYPES:
        raise _bad(path, f"its output has element type {TensorProto.DataType.Name(types[out])}; safety Q-values "
                         "must be float32 or float64")


def _row_bounds(path, model, shapes: dict) -> tuple[int, float]:
    """All intermediates together per input row, and the arithmetic per row, each checked against its limit."""
    inits = {t.name for t in model.graph.initializer}
    total = sum(_per_row(dims) for v, dims in shapes.items() if v not in inits)
    if total > MAX_ROW_ELEMENTS:
        big = max((v for v in shapes if v not in inits), key=lambda v: _per_row(shapes[v]))
        raise _bad(path, f"its tensors hold {total:,} elements per input row (the largest, {big!r}, "
                         f"{_per_row(shapes[big]):,}); the limit is {MAX_ROW_ELEMENTS:,}")
    flops = sum(_node_flops(node, shapes) for node in model.graph.node)
    if flops > MAX_ROW_FLOPS:
        raise _bad(path, f"evaluating it takes about {flops:,.0f} operations per input row; the limit is "
                         f"{MAX_ROW_FLOPS:,}")
    return max(int(total), 1), max(flops, 1.0)


def _per_row(dims) -> int:
    return int(np.prod([x for x in dims if x is not None], dtype=np.float64))


def _node_flops(node, shapes: dict) -> float:
    """A bound on a node's arithmetic per input row: the elements it reads and writes, times the inner size of
    products (MatMul, Gemm, Einsum, convolutions and pools), times the matrix size for Det."""
    size = [_per_row(shapes[i]) if i in shapes else 0 for i in node.input]
    outs = [_per_row(shapes[o]) if o in shapes else 0 for o in node.output]
    base = float(sum(size) + sum(outs))
    op = node.op_type
    ins = [shapes.get(i) for i in node.input]
    if op == "LRN":  # each element sums over `size` neighbours
        return base * float(next((a.i for a in node.attribute if a.name == "size"), 1))
    if op == "QLinearMatMul" and ins and ins[0]:
        return base + sum(outs) * float(ins[0][-1] or 1)
    if op == "QLinearConv" and len(ins) > 3 and ins[3]:
        return base + sum(outs) * float(np.prod(ins[3][1:], dtype=np.float64))
    if op in ("MatMul", "MatMulInteger", "Gemm") and ins and ins[0]:
        trans_a = any(a.name == "transA" and a.i for a in node.attribute)
        a = ins[0]
        k = (a[-2] if trans_a and len(a) > 1 else a[-1]) or 1
        return base + sum(outs) * float(k)
    if op in ("Conv", "ConvInteger", "ConvTranspose", "DeformConv") and len(ins) > 1 and ins[1]:
        inner = float(np.prod(ins[1][1:], dtype=np.float64))
        return base + (sum(size[:1]) if op == "ConvTranspose" else sum(outs)) * inner * (1 + (op == "DeformConv"))
    if op in ("MaxPool", "AveragePool", "LpPool"):
        k = next((float(np.prod(a.ints, dtype=np.float64)) for a in node.attribute if a.name == "kernel_shape"), 1.0)
        return base + sum(outs) * k * TRANSCENDENTAL_COST.get(op, 1.0)
    if op in ("Resize", "Upsample") and ins and ins[0] and node.output and shapes.get(node.output[0]):
        # each output reads up to 4 inputs per axis (cubic), times the downscale factor (antialias widens it)
        src, dst = ins[0], shapes[node.output[0]]
        reads = np.prod([4.0 * max(1.0, (a or 1) / max(b or 1, 1)) for a, b in zip(src, dst)], dtype=np.float64)
        return base + sum(outs) * float(reads)
    if op == "Det" and ins and ins[0] and len(ins[0]) >= 2:
        return base * float(ins[0][-1] or 1)
    if op == "Einsum":
        return base + _einsum_flops(node, ins)
    if op in ("LSTM", "GRU", "RNN") and len(ins) > 2 and ins[0] and ins[1] and ins[2]:
        per_step = float(np.prod(ins[1], dtype=np.float64) + np.prod(ins[2], dtype=np.float64))
        return base + size[0] / max(ins[0][-1] or 1, 1) * per_step
    if op in ("DFT", "STFT"):  # n log n along the transformed axis (at most every axis of the input)
        return base * (8.0 + 2.0 * float(np.log2(max(2.0, max(size + outs)))))
    return base * {"TopK": 32.0, "GridSample": 64.0, **TRANSCENDENTAL_COST}.get(op, 1.0)


def _einsum_flops(node, ins) -> float:
    """Einsum's arithmetic: the product of the sizes of all its indices (batch counted once)."""
    eq = next((a.s.decode() for a in node.attribute if a.name == "equation"), "")
    sizes: dict = {}
    for spec, dims in zip(eq.split("->")[0].split(","), ins):
        spec = spec.strip()
        if dims is None or "..." in spec or len(spec) != len(dims):
            return float(np.prod([_per_row(x) for x in ins if x], dtype=np.float64))  # a coarse bound
        for c, x in zip(spec, dims):
            sizes[c] = 1 if x is None else x
    return float(np.prod(list(sizes.values()), dtype=np.float64))


__all__ = ["GraphFacts", "embed_external_data", "MAX_BATCH_FLOPS", "MAX_EVAL_ELEMENTS", "MAX_ONNX_BYTES", "MAX_ROW_ELEMENTS",
           "MAX_ROW_FLOPS", "check_graph"]

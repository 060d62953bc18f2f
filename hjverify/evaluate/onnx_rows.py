"""Two data-flow analyses of an ONNX critic's graph: batch-size taint, and a proof that rows are independent.

**Taint** (:func:`taint_reaching_output`). ``Shape`` and ``Size`` read the batch size N; what is computed from them
(through any operator's value inputs) is *tainted*. A tainted tensor may enter the *shape inputs* of operators
(:data:`SHAPE_INPUTS`: Reshape's shape, Expand's shape, ConstantOfShape's shape, Tile's repeats), which size
tensors without selecting or moving values; it must never reach the output's values, or the critic computes something different in the
audit's batches than one row at a time (``Shape → Equal → Where``). Elements of a shape vector are tracked one by
one, so ``Shape(x)[1]`` (a fixed size) is not tainted and only the batch element is.

**Rows** (:func:`row_proof`). The batch dimension's position in every tensor comes from shape inference. Each
operator on a tensor with the batch dimension (the input's descendants, and batch-sized copies of constants) is
checked against its semantics: a tensor computed from the input must keep the batch dimension (no aggregates
over rows); copies of constants may only be made by broadcasting (ConstantOfShape, Expand, Tile); elementwise operators keep
rows apart when the batch axes align; reductions, normalisations, softmax, cumulative sums, gathers, scatters,
slices and concatenations only when they do not act along the batch axis; MatMul and Gemm only when the batch
axis is not contracted; Reshape only when the batch stays the outermost axis; convolutions and pools only with
the batch first. Where every operator passes, row ``i`` of the output is a function of input row ``i`` alone,
whatever the batch: the audit may evaluate in batches. Where one does not (an operator without a rule, or one
acting along the batch), the proof names it and the critic is evaluated one row at a time.
"""

from __future__ import annotations

import numpy as np

from .onnx_shapes import constant_values

#: For each operator, the inputs that only size tensors (a tainted value may enter them): they cannot select or
#: move values (Slice bounds, Pad amounts or reduction axes would, so a tainted one taints the result).
SHAPE_INPUTS = {"Reshape": {1}, "Expand": {1}, "ConstantOfShape": {0}, "Tile": {1}}
#: Operators that make a batch-sized tensor of copies from a tensor without the batch dimension.
_BROADCASTERS = {"ConstantOfShape", "Expand", "Tile"}
#: Operators that read a tensor's shape, not its values.
SHAPE_READERS = {"Shape", "Size", "EyeLike"}
#: Shape-vector operators whose taint is tracked element by element.
_VECTOR_OPS = {"Cast", "Identity", "Squeeze", "Unsqueeze", "Concat", "Gather", "Slice", "Add", "Sub", "Mul",
               "Div", "Max", "Min", "Equal", "Where", "Neg", "Abs", "Mod"}

ELEMENTWISE = frozenset("""
    Abs Acos Acosh Add And Asin Asinh Atan Atanh BitShift BitwiseAnd BitwiseNot BitwiseOr BitwiseXor Cast CastLike
    Ceil Celu Clip Cos Cosh Div Dropout Elu Equal Erf Exp Floor Gelu Greater GreaterOrEqual HardSigmoid HardSwish
    Identity IsInf IsNaN LeakyRelu Less LessOrEqual Log Max Mean Min Mish Mod Mul Neg Not Or PRelu Pow Reciprocal
    Relu Round Selu Shrink Sigmoid Sign Sin Sinh Softplus Softsign Sqrt Sub Sum Tan Tanh ThresholdedRelu Where Xor
""".split())
_REDUCE = {"ReduceSum", "ReduceMean", "ReduceMax", "ReduceMin", "ReduceProd", "ReduceL1", "ReduceL2",
           "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare"}
_BATCH_FIRST = {"Conv", "ConvTranspose", "ConvInteger", "MaxPool", "AveragePool", "LpPool", "GlobalAveragePool",
                "GlobalMaxPool", "GlobalLpPool", "InstanceNormalization", "GroupNormalization", "DepthToSpace",
                "SpaceToDepth"}


def _attr(node, name, default=None):
    for a in node.attribute:
        if a.name == name:
            if a.type == a.INT:
                return a.i
            if a.type == a.INTS:
                return list(a.ints)
            if a.type == a.FLOAT:
                return a.f
            if a.type == a.STRING:
                return a.s.decode(errors="replace")
    return default


def _constants(model) -> dict:
    return constant_values(model)


def _opset(model) -> int:
    return next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 1)


# ---------------------------------------------------------------------------------------------------------
# Taint


def taint_reaching_output(model, shapes: dict) -> str | None:
    """``None`` if no value computed from the batch size reaches the output, else the path that carries it."""
    consts = _constants(model)
    taint: dict = {}  # name -> bool array (element-wise, for shape vectors) or True
    origin: dict = {}
    for node in model.graph.node:
        t = _node_taint(node, shapes, taint, consts)
        for o in node.output:
            if o and t is not None and np.any(t):
                taint[o] = t
                src = next((i for i in node.input if i in origin), None)
                origin[o] = (origin[src] + " → " if src else "") + f"{node.op_type} {node.name or o!r}"
    out = model.graph.output[0].name
    return origin.get(out) if out in taint else None


def _is(t) -> bool:
    return t is not None and bool(np.any(t))


def _node_taint(node, shapes, taint, consts):
    op = node.op_type
    if op in SHAPE_READERS:
        dims = shapes.get(node.input[0], [])
        if op == "Shape":
            lo, hi = _attr(node, "start", 0), _attr(node, "end", None)
            return np.array([x is None for x in dims[lo:hi]], bool)
        return np.array(None in dims)
    skip = SHAPE_INPUTS.get(op, set())
    ins = [taint.get(i) if k not in skip else None for k, i in enumerate(node.input)]
    if not any(_is(t) for t in ins):
        return None
    if op in _VECTOR_OPS:
        fine = _vector_taint(node, ins, shapes, consts)
        if fine is not None:
            return fine
    return True


def _vector_taint(node, ins, shapes, consts):
    """Element-wise taint of 1-D shape vectors through the operators shape computations are made of; ``None``
    where it cannot be followed (then the whole output is tainted)."""
    op = node.op_type
    arrs = []
    for t, name in zip(ins, node.input):
        n = shapes.get(name)
        if n is None or len(n) > 1 or (n and n[0] is None):
            return None
        size = n[0] if n else 1
        arrs.append(np.zeros(size, bool) if t is None else (np.broadcast_to(np.asarray(t), (size,)).copy()
                                                            if np.ndim(t) <= 1 else None))
    if any(a is None for a in arrs):
        return None
    if op in ("Cast", "Identity", "Squeeze", "Unsqueeze", "Neg", "Abs"):
        return arrs[0]
    if op == "Concat":
        return np.concatenate(arrs)
    if op == "Gather" and len(node.input) > 1 and node.input[1] in consts and not _is(ins[1]):
        idx = np.asarray(consts[node.input[1]]).astype(np.int64)
        n = len(arrs[0])
        return arrs[0][np.where(idx < 0, idx + n, idx)] if np.all((idx >= -n) & (idx < n)) else None
    if op == "Slice":
        bounds = slice_bounds(node, consts)
        if bounds is not None and len(bounds[0]) == 1:
            (start,), (end,), _, (step,) = bounds
            return arrs[0][slice(int(start), int(end), int(step))]
    out = shapes.get(node.output[0])
    if out is None or len(out) > 1 or (out and out[0] is None):
        return None
    size = out[0] if out else 1
    if op in ELEMENTWISE:  # position by position (with broadcasting)
        try:
            return np.logical_or.reduce([np.broadcast_to(a, (size,)) for a in arrs])
        except ValueError:
            return None
    # anything else (a Gather or Slice with computed positions, a reduction, …) may move any element anywhere
    return np.full(size, any(bool(np.any(a)) for a in arrs))


def slice_bounds(node, consts):
    """``(starts, ends, axes, steps)`` of a Slice whose bounds are known before running (inputs from opset 10,
    attributes before), or ``None``."""
    if len(node.input) < 3:  # opset 1-9: attributes
        attr = {a.name: list(a.ints) for a in node.attribute}
        if "starts" not in attr or "ends" not in attr:
            return None
        starts, ends = attr["starts"], attr["ends"]
        return starts, ends, attr.get("axes", list(range(len(starts)))), [1] * len(starts)
    names = list(node.input[1:5]) + [""] * (5 - len(node.input))
    if any(n and n not in consts for n in names) or not names[0] or not names[1]:
        return None
    starts, ends = (list(np.ravel(consts[n]).astype(np.int64)) for n in names[:2])
    axes = list(np.ravel(consts[names[2]]).astype(np.int64)) if names[2] else list(range(len(starts)))
    steps = list(np.ravel(consts[names[3]]).astype(np.int64)) if names[3] else [1] * len(starts)
    return starts, ends, axes, steps


# ---------------------------------------------------------------------------------------------------------
# Row independence


def row_proof(model, shapes: dict, input_name: str) -> str | None:
    """``None`` if every output row provably depends on its own input row only; else the first operator that
    stands in the way, in words."""
    consts = _constants(model)
    opset = _opset(model)
    data = {input_name}
    for node in model.graph.node:
        rowed_in = [i for i in node.input if i and _axis_of(shapes, i)[0] is not None]
        rowed_out = [o for o in node.output if o and _axis_of(shapes, o)[0] is not None]
        from_data = any(i in data for i in node.input if i)
        if node.op_type in SHAPE_READERS or not (rowed_in or rowed_out or from_data):
            continue
        where = f"{node.op_type} node {node.name or node.output[0]!r}"
        if from_data and len(rowed_out) < len([o for o in node.output if o]):
            return f"{where} gives a tensor without the batch dimension from the input (it aggregates rows)"
        if not rowed_in:
            if node.op_type not in _BROADCASTERS:
                return f"{where} makes a batch-sized tensor that is not a copy of a constant"
        else:
            why = _node_rows(node, shapes, consts, opset)
            if why:
                return f"{where} {why}"
        if from_data:
            data.update(o for o in node.output if o)
    return None


def _axis_of(shapes, name):
    dims = shapes.get(name)
    return (dims.index(None), len(dims)) if dims is not None and None in dims else (None, len(dims or []))


def _norm(axis, rank):
    return axis + rank if axis < 0 else axis


def _node_rows(node, shapes, consts, opset) -> str | None:
    """Whether ``node`` keeps rows apart; ``ins`` are its inputs that have the batch dimension (else ``None``)."""
    op = node.op_type
    ins = [i if i and _axis_of(shapes, i)[0] is not None else None for i in node.input]
    b_out, r_out = _axis_of(shapes, node.output[0])
    if op in ELEMENTWISE:
        return _aligned(node, shapes, b_out, r_out)
    rule = _RULES.get(op)
    if rule is None:
        return "has no row-independence rule"
    return rule(node, shapes, ins, consts, opset, b_out, r_out)


def _aligned(node, shapes, b_out, r_out) -> str | None:
    """Broadcasting keeps rows apart when every input with the batch dimension has it at the output's axis."""
    for i in node.input:
        b, r = _axis_of(shapes, i)
        if b is not None and (b_out is None or r - b != r_out - b_out):
            return "broadcasts the batch dimension against another axis"
    return None


def _batch(shapes, name):
    return _axis_of(shapes, name)[0]


def _axes_rule(axes_of):
    """A rule for operators acting along some axes: fine while the batch axis is not one of them."""
    def rule(node, shapes, ins, consts, opset, b_out, r_out):
        b, r = _axis_of(shapes, node.input[0])
        if b is None:
            return "takes the batch dimension in a parameter"
        axes = axes_of(node, consts, opset, r)
        if axes is None:
            return "acts along axes that are not known before running"
        if b in {_norm(a, r) for a in axes}:
            return "acts along the batch axis"
        others = [i for k, i in enumerate(ins) if k and i]
        return "takes per-row parameters" if others and node.op_type not in ("Concat", "ScatterElements",
                                                                            "GatherElements") else None
    return rule


def _reduce_axes(node, consts, opset, r):
    axes = _attr(node, "axes")
    if axes is None and len(node.input) > 1 and node.input[1]:
        if node.input[1] not in consts:
            return None
        axes = [int(a) for a in np.ravel(consts[node.input[1]])]
    if not axes:
        return [] if _attr(node, "noop_with_empty_axes", 0) else list(range(r))
    return axes


def _softmax_axes(node, consts, opset, r):
    axis = _norm(_attr(node, "axis", -1 if opset >= 13 else 1), r)
    return [axis] if opset >= 13 else list(range(axis, r))


def _axis_attr(default):
    return lambda node, consts, opset, r: [_attr(node, "axis", default)]


def _layernorm_axes(node, consts, opset, r):
    return list(range(_norm(_attr(node, "axis", -1), r), r))


def _cumsum_axes(node, consts, opset, r):
    return [int(np.ravel(consts[node.input[1]])[0])] if node.input[1] in consts else None


def _mvn_axes(node, consts, opset, r):
    return _attr(node, "axes", [0, 2, 3])


def _trailing2(node, consts, opset, r):
    return [r - 2, r - 1]


def _slice_rule(node, shapes, ins, consts, opset, b_out, r_out):
    b, r = _axis_of(shapes, node.input[0])
    if any(ins[1:]):
        return "slices with bounds computed from the input"
    bounds = slice_bounds(node, consts)
    if bounds is None:
        if len(node.input) > 3 and node.input[3] and node.input[3] in consts:
            axes = [_norm(int(a), r) for a in np.ravel(consts[node.input[3]])]
            return "slices along the batch axis" if b in axes else None
        return "slices along axes not known before running"
    starts, _, axes, steps = bounds
    axes = [_norm(int(a), r) for a in axes]
    if b not in axes:
        return None
    k = axes.index(b)
    if int(starts[k]) != 0 or int(steps[k]) != 1:
        return "slices along the batch axis"
    return None


def _reshape_rule(node, shapes, ins, consts, opset, b_out, r_out):
    """Row-major reshapes keep each row's block whole when the batch is the outermost non-unit axis on both sides."""
    din, dout = shapes[node.input[0]], shapes[node.output[0]]
    for dims in (din, dout):
        k = dims.index(None)
        if any(x != 1 for x in dims[:k]):
            return "moves the batch dimension inside another axis"
    return None


def _transpose_rule(node, shapes, ins, consts, opset, b_out, r_out):
    return None


def _expand_rule(node, shapes, ins, consts, opset, b_out, r_out):
    return _aligned(node, shapes, b_out, r_out)


def _concat_rule(node, shapes, ins, consts, opset, b_out, r_out):
    axis = _norm(_attr(node, "axis", 0), r_out)
    if axis == b_out:
        return "concatenates along the batch axis"
    bad = [i for i in node.input if _axis_of(shapes, i)[0] != b_out]
    return "concatenates a tensor without the batch dimension at the same axis" if bad else None


def _gather_rule(node, shapes, ins, consts, opset, b_out, r_out):
    data, idx = ins[0], ins[1] if len(ins) > 1 else None
    if data and idx:
        return "gathers from a batch tensor with batch indices"
    if idx:  # a table lookup: rows of the output follow the rows of the indices
        return None
    b, r = _axis_of(shapes, node.input[0])
    if _norm(_attr(node, "axis", 0), r) == b:
        return "gathers along the batch axis"
    return None


def _gather_elements_rule(node, shapes, ins, consts, opset, b_out, r_out):
    b0, r0 = _axis_of(shapes, node.input[0])
    b1, _ = _axis_of(shapes, node.input[1])
    if b0 is None or b1 != b0 or _norm(_attr(node, "axis", 0), r0) == b0:
        return "gathers across rows"
    return None


def _scatter_elements_rule(node, shapes, ins, consts, opset, b_out, r_out):
    axes = [_axis_of(shapes, i)[0] for i in node.input[:3]]
    b, r = _axis_of(shapes, node.input[0])
    if len(set(axes)) != 1 or b is None or _norm(_attr(node, "axis", 0), r) == b:
        return "scatters across rows"
    return None


def _gather_nd_rule(node, shapes, ins, consts, opset, b_out, r_out):
    bd = _attr(node, "batch_dims", 0)
    bi, ri = _axis_of(shapes, node.input[1])
    if ins[0] is None:  # a constant table indexed per row
        return None if bi is not None and bi < ri - 1 and bi >= bd else "gathers across rows"
    b0, _ = _axis_of(shapes, node.input[0])
    return None if b0 is not None and b0 == bi and b0 < bd else "gathers across rows"


def _matmul_rule(node, shapes, ins, consts, opset, b_out, r_out):
    (ba, ra), (bb, rb) = _axis_of(shapes, node.input[0]), _axis_of(shapes, node.input[1])
    if ins[0] and ins[1]:
        same = ba is not None and ba < ra - 2 and ra - ba == rb - bb
        return None if same else "multiplies two inputs along the batch axis"
    if ins[0]:
        return "contracts the batch axis" if ba is None or ba == ra - 1 or bb is not None else None
    return "contracts the batch axis" if bb is None or rb < 2 or bb == rb - 2 or ba is not None else None


def _gemm_rule(node, shapes, ins, consts, opset, b_out, r_out):
    ta, tb = _attr(node, "transA", 0), _attr(node, "transB", 0)
    if ins[0] and ins[1]:
        return "multiplies two inputs along the batch axis"
    if ins[0] and _batch(shapes, node.input[0]) != (1 if ta else 0):
        return "contracts the batch axis"
    if ins[1] and _batch(shapes, node.input[1]) != (0 if tb else 1):
        return "contracts the batch axis"
    if len(node.input) > 2 and node.input[2]:
        b, r = _axis_of(shapes, node.input[2])
        if b is not None and r - b != 2 - b_out:
            return "adds a bias across rows"
    return None


def _batch_first_rule(node, shapes, ins, consts, opset, b_out, r_out):
    if _batch(shapes, node.input[0]) != 0 or any(ins[1:]):
        return "needs the batch first and constant weights"
    if node.op_type == "MaxPool" and len(node.output) > 1 and node.output[1]:
        return "MaxPool's indices count positions across the whole batch"
    return None


def _batchnorm_rule(node, shapes, ins, consts, opset, b_out, r_out):
    b = _batch(shapes, node.input[0])
    return "normalises with per-row statistics" if any(ins[1:]) or b == 1 else None


def _onehot_rule(node, shapes, ins, consts, opset, b_out, r_out):
    return "takes its depth or values from the input" if any(ins[1:]) else None


def _pad_rule(node, shapes, ins, consts, opset, b_out, r_out):
    b, r = _axis_of(shapes, node.input[0])
    pads = consts.get(node.input[1]) if len(node.input) > 1 else None
    if pads is None or (len(node.input) > 3 and node.input[3]):
        return "pads with amounts or axes not known before running"
    pads = np.ravel(pads)
    return "pads along the batch axis" if pads[b] or pads[b + r] else None


def _split_rule(node, shapes, ins, consts, opset, b_out, r_out):
    b, r = _axis_of(shapes, node.input[0])
    return "splits along the batch axis" if _norm(_attr(node, "axis", 0), r) == b else None


def _topk_rule(node, shapes, ins, consts, opset, b_out, r_out):
    b, r = _axis_of(shapes, node.input[0])
    if len(ins) > 1 and ins[1]:
        return "takes K from the input"
    return "sorts along the batch axis" if _norm(_attr(node, "axis", -1), r) == b else None


_RULES = {
    "Softmax": _axes_rule(_softmax_axes), "LogSoftmax": _axes_rule(_softmax_axes),
    "Hardmax": _axes_rule(_softmax_axes), "LpNormalization": _axes_rule(_axis_attr(-1)),
    "ArgMax": _axes_rule(_axis_attr(0)), "ArgMin": _axes_rule(_axis_attr(0)),
    "CumSum": _axes_rule(_cumsum_axes), "LayerNormalization": _axes_rule(_layernorm_axes),
    "MeanVarianceNormalization": _axes_rule(_mvn_axes), "LRN": _axes_rule(_axis_attr(1)),
    "Trilu": _axes_rule(_trailing2), "Det": _axes_rule(_trailing2),
    "Flatten": _reshape_rule, "Reshape": _reshape_rule, "Squeeze": _reshape_rule, "Unsqueeze": _reshape_rule,
    "Transpose": _transpose_rule, "Expand": _expand_rule, "Tile": _expand_rule, "Concat": _concat_rule,
    "Slice": _slice_rule, "Split": _split_rule, "Pad": _pad_rule, "Gather": _gather_rule,
    "GatherElements": _gather_elements_rule, "ScatterElements": _scatter_elements_rule,
    "GatherND": _gather_nd_rule, "MatMul": _matmul_rule, "Gemm": _gemm_rule,
    "BatchNormalization": _batchnorm_rule, "OneHot": _onehot_rule, "TopK": _topk_rule,
    **{op: _axes_rule(_reduce_axes) for op in _REDUCE},
    **{op: _batch_first_rule for op in _BATCH_FIRST},
}

__all__ = ["ELEMENTWISE", "SHAPE_INPUTS", "row_proof", "taint_reaching_output"]

"""Shape inference that knows the batch size is a number: where ONNX's own inference gives up, exact rules do.

ONNX's inference leaves a dimension unknown when it comes from values it does not propagate (the shape given to
Expand by a ConstantOfShape, a Tile count of 1 on the batch dimension, a Range up to the batch size): graphs that
``torch.onnx.export`` writes for ``zeros_like``, ``repeat`` or index assignment. Here shape tensors are followed
symbolically — each element an exact integer ``a·N + b`` in the batch size N, or unknown — through the operators
shape computations are made of, and the sizes of Reshape, Expand, Tile, ConstantOfShape and Range outputs are
computed from them by each operator's definition. A comparison is decided only when it holds for every N ≥ 1
(``N == -1`` is false; ``N == 3`` is unknown). What these rules find is written back as the graph's declared shapes
and ONNX's inference run again, until nothing changes; nothing a file declares is used (the gate removed it).
"""

from __future__ import annotations

import numpy as np

MAX_VECTOR = 64  #: shape vectors followed element by element up to this length
MAX_ROUNDS = 8

Lin = tuple  #: (a, b): the integer a·N + b


def _lin_dims(shape) -> list:
    """An inferred shape as Lin elements (``None`` for an unknown dimension)."""
    out = []
    for d in shape.dim:
        if d.HasField("dim_value"):
            out.append((0, int(d.dim_value)))
        elif d.dim_param == "N":
            out.append((1, 0))
        else:
            out.append(None)
    return out


def refine(model, infer):
    """Run ``infer(model) -> inferred model`` and fill the dimensions it leaves unknown from the rules here, until
    a fixed point; returns the last inferred model."""
    import onnx

    inferred = infer(model)
    for _ in range(MAX_ROUNDS):
        shapes = {v.name: (_lin_dims(v.type.tensor_type.shape) if v.type.tensor_type.HasField("shape") else None)
                  for v in (*inferred.graph.value_info, *inferred.graph.output)}
        for i in model.graph.input:
            shapes[i.name] = _lin_dims(i.type.tensor_type.shape)
        for t in model.graph.initializer:
            shapes[t.name] = [(0, int(x)) for x in t.dims]
        found = _fill(model, shapes)
        if not found:
            return inferred
        known = {v.name: v for v in inferred.graph.value_info}
        for name, dims in found.items():
            if name not in known:
                continue
            elem = known[name].type.tensor_type.elem_type
            vi = onnx.helper.make_tensor_value_info(name, elem, ["N" if d == (1, 0) else d[1] for d in dims])
            model.graph.value_info.append(vi)
        inferred = infer(model)
    return inferred


def _fill(model, shapes) -> dict:
    """Output dims for nodes whose outputs inference left unknown and the rules here resolve."""
    values = _constant_vectors(model)
    found = {}
    for node in model.graph.node:
        _follow(node, shapes, values)
        for o in node.output[: 2 if node.op_type == "TopK" else 1]:  # TopK: values and indices alike
            cur = shapes.get(o)
            if cur is not None and all(d is not None for d in cur):
                continue
            dims = _output_dims(node, shapes, values)
            if dims is not None and all(d is not None and d[0] in (0, 1) and (d[0] == 0 or d[1] == 0) and
                                        (d[0] or d[1] >= 0) for d in dims):
                if cur is None or len(cur) == len(dims):
                    found[o] = dims
                    shapes[o] = dims
    return found


def constant_values(model) -> dict:
    """Values known before running: initializers and Constant nodes with a tensor value (small ones only)."""
    from onnx import numpy_helper

    out = {}
    for t in model.graph.initializer:
        if int(np.prod(t.dims, dtype=np.float64)) <= 1 << 16:
            out[t.name] = numpy_helper.to_array(t)
    for node in model.graph.node:
        if node.op_type == "Constant" and len(node.output) == 1:
            for attr in node.attribute:
                if attr.name == "value" and int(np.prod(attr.t.dims, dtype=np.float64)) <= 1 << 16:
                    out[node.output[0]] = numpy_helper.to_array(attr.t)
                elif attr.name in ("value_int", "value_float"):
                    out[node.output[0]] = np.array(attr.i if attr.name == "value_int" else attr.f)
                elif attr.name in ("value_ints", "value_floats"):
                    out[node.output[0]] = np.array(list(attr.ints if attr.name == "value_ints" else attr.floats))
    return out


def _constant_vectors(model) -> dict:
    out = {}
    for name, v in constant_values(model).items():
        v = np.asarray(v)
        if v.ndim == 1 and v.size <= MAX_VECTOR and np.issubdtype(v.dtype, np.floating):
            out[("float", name)] = [float(x) for x in v]  # Resize's scales
        if v.ndim <= 1 and v.size <= MAX_VECTOR and np.issubdtype(v.dtype, np.integer):
            out[name] = [(0, int(x)) for x in np.ravel(v)] if v.ndim else [(0, int(v))]
            if v.ndim == 0:
                out[name] = ("scalar", out[name])
    return out


def _vec(values, name):
    v = values.get(name)
    if isinstance(v, tuple) and v and v[0] == "scalar":
        return v[1]
    return v


# ---------------------------------------------------------------------------------------------------------
# Lin arithmetic, exact or unknown (None)


def _add(x, y):
    return None if x is None or y is None else (x[0] + y[0], x[1] + y[1])


def _neg(x):
    return None if x is None else (-x[0], -x[1])


def _mul(x, y):
    if x is None or y is None or (x[0] and y[0]):
        return None
    return (x[0] * y[1] + y[0] * x[1], x[1] * y[1])


def _div(x, y):
    if x is None or y is None or y[0] or y[1] == 0:
        return None
    d = y[1]
    if x[0] == 0:  # integer division truncates toward zero
        q = abs(x[1]) // abs(d)
        return (0, q if (x[1] >= 0) == (d > 0) else -q)
    return (x[0] // d, x[1] // d) if x[0] % d == 0 and x[1] % d == 0 else None


def _mod(x, y):
    """``x mod y`` for fixed integers (the sign of the divisor, as ONNX's integer Mod with fmod = 0)."""
    if x is None or y is None or x[0] or y[0] or y[1] == 0:
        return None
    return (0, x[1] % y[1])


def _cmp(x, y):
    """Sign of x - y when it is the same for every N >= 1, else None."""
    if x is None or y is None:
        return None
    a, b = x[0] - y[0], x[1] - y[1]
    lo, slope = a + b, a  # the difference at N = 1, and how it grows
    if a == 0:
        return (b > 0) - (b < 0)
    if lo > 0 and slope > 0:
        return 1
    if lo < 0 and slope < 0:
        return -1
    return None


def _equal(x, y):
    c = _cmp(x, y)
    if c is None:
        if x is not None and y is not None and x[0] != y[0]:
            a, b = x[0] - y[0], y[1] - x[1]  # equal only at N = b / a
            if b % a or b // a < 1:
                return (0, 0)
        return None
    return (0, int(c == 0))


def _bcast(vs):
    n = max(len(v) for v in vs)
    if any(len(v) not in (1, n) for v in vs):
        return None
    return [[v[0] if len(v) == 1 else v[k] for v in vs] for k in range(n)]


def _follow(node, shapes, values) -> None:
    """Symbolic values of a node's output when it is a shape vector computation."""
    op, ins = node.op_type, list(node.input)
    out = node.output[0] if node.output else None
    if out is None:
        return
    if op == "Shape":
        dims = shapes.get(ins[0])
        if dims is not None:
            lo = next((a.i for a in node.attribute if a.name == "start"), 0)
            hi = next((a.i for a in node.attribute if a.name == "end"), None)
            values[out] = list(dims[lo:hi])
        return
    args = [_vec(values, i) for i in ins]
    res = _vector_op(node, args)
    if res is not None and len(res) <= MAX_VECTOR:
        values[out] = res


def _vector_op(node, args):
    op = node.op_type
    a0 = args[0] if args else None
    if op == "Cast":  # exact only where no value can wrap: to int64, or to int32 for fixed values in range
        to = next((a.i for a in node.attribute if a.name == "to"), None)
        if a0 is None or to not in (6, 7):
            return None
        return a0 if to == 7 or all(x is not None and not x[0] and abs(x[1]) < 2 ** 31 for x in a0) else None
    if op in ("Identity", "Squeeze", "Unsqueeze", "Reshape", "Flatten"):
        return a0
    if op == "Concat":
        return None if any(a is None for a in args) else [x for a in args for x in a]
    if op == "Gather" and a0 is not None and len(args) > 1 and args[1] is not None:
        n, out = len(a0), []
        for i in args[1]:
            if i is None or i[0] or not -n <= i[1] < n:
                return None
            out.append(a0[i[1]])
        return out
    if op == "Slice" and a0 is not None and all(a is not None and len(a) == 1 and not a[0][0] for a in args[1:3]):
        step = args[4][0][1] if len(args) > 4 and args[4] else 1
        return a0[slice(args[1][0][1], args[2][0][1], step)] if step else None
    binary = {"Add": _add, "Sub": lambda x, y: _add(x, _neg(y)), "Mul": _mul, "Div": _div, "Equal": _equal,
              "Mod": _mod,
              "Max": lambda x, y: x if _cmp(x, y) in (0, 1) else y if _cmp(x, y) == -1 else None,
              "Min": lambda x, y: x if _cmp(x, y) in (0, -1) else y if _cmp(x, y) == 1 else None}
    if op in binary and len(args) == 2 and all(a is not None for a in args):
        rows = _bcast(args)
        return None if rows is None else [binary[op](*r) for r in rows]
    if op == "Neg" and a0 is not None:
        return [_neg(x) for x in a0]
    if op == "Where" and len(args) == 3 and all(a is not None for a in args):
        rows = _bcast(args)
        if rows is None or any(c is None or c[0] for c, _, _ in rows):
            return None
        return [x if c[1] else y for c, x, y in rows]
    if op in ("ConstantOfShape", "Expand"):
        return _fill_vector(node, args)
    return None


def _fill_vector(node, args):
    """A small constant vector from ConstantOfShape, or a broadcast vector from Expand."""
    if node.op_type == "ConstantOfShape":
        shape = args[0]
        if shape is None or len(shape) != 1 or shape[0] is None or shape[0][0] or shape[0][1] > MAX_VECTOR:
            return None
        from onnx import numpy_helper

        val = next((numpy_helper.to_array(a.t) for a in node.attribute if a.name == "value"), np.zeros(1))
        v = np.ravel(val)
        if not np.issubdtype(v.dtype, np.integer) and not np.all(v == np.round(v)):
            return None
        return [(0, int(v[0]))] * shape[0][1]
    src, shape = args[0], args[1]
    if src is None or shape is None or len(shape) != 1 or shape[0] is None or shape[0][0]:
        return None
    n = shape[0][1]
    return list(src) * n if len(src) == 1 and n <= MAX_VECTOR else (list(src) if len(src) == n else None)


# ---------------------------------------------------------------------------------------------------------
# Output sizes


def _output_dims(node, shapes, values):
    op = node.op_type
    ins = list(node.input)
    if op == "ConstantOfShape":
        return _vec(values, ins[0])
    if op == "Expand":
        src, shape = shapes.get(ins[0]), _vec(values, ins[1])
        return None if src is None or shape is None else _broadcast_dims([src, shape])
    if op == "Tile":
        src, reps = shapes.get(ins[0]), _vec(values, ins[1])
        if src is None or reps is None or len(src) != len(reps):
            return None
        return [_mul(d, r) for d, r in zip(src, reps)]
    if op == "Reshape":
        return _reshape_dims(node, shapes.get(ins[0]), _vec(values, ins[1]))
    if op == "Slice":
        return _slice_dims(shapes.get(ins[0]), [_vec(values, i) if i else None for i in ins[1:5]])
    if op == "TopK":
        src, k = shapes.get(ins[0]), _vec(values, ins[1])
        axis = next((a.i for a in node.attribute if a.name == "axis"), -1)
        if src is None or k is None or len(k) != 1 or k[0] is None or k[0][0] or not -len(src) <= axis < len(src):
            return None
        return [k[0] if j == axis % len(src) else d for j, d in enumerate(src)]
    if op == "Resize":
        return _resize_dims(node, shapes.get(ins[0]), values, ins)
    if op == "Range":
        start, limit, delta = (_vec(values, i) for i in ins[:3])
        if any(v is None or len(v) != 1 for v in (start, limit, delta)) or delta[0] != (0, 1):
            return None
        size = _add(limit[0], _neg(start[0]))
        return [size] if size is not None and _cmp(size, (0, 0)) in (0, 1) else None
    return None


def _slice_dims(src, args):
    """Slice's output where starts, ends, axes and steps are known: fixed axes by Python's slice rule; the batch
    axis only when it is taken whole."""
    starts, ends, axes, steps = (args + [None] * 4)[:4]
    if src is None or starts is None or ends is None or len(starts) != len(ends):
        return None
    axes = axes if axes is not None else [(0, k) for k in range(len(starts))]
    steps = steps if steps is not None else [(0, 1)] * len(starts)
    out = list(src)
    for b, e, ax, st in zip(starts, ends, axes, steps):
        if any(v is None or v[0] for v in (b, e, ax, st)) or st[1] == 0 or not -len(src) <= ax[1] < len(src):
            return None
        k = ax[1] % len(src)
        d = src[k]
        if d is None:
            return None
        if d[0]:  # the batch axis: only [0:≥N:1] keeps every row
            if (b[1], st[1]) != (0, 1) or e[1] < 2 ** 62:
                return None
            continue
        out[k] = (0, len(range(*slice(b[1], e[1], st[1]).indices(d[1]))))
    return out


def _resize_dims(node, src, values, ins):
    """Resize by constant scales (no sizes input): each fixed axis floor(n·scale); the batch axis unscaled."""
    if src is None or len(ins) < 3 or not ins[2] or (len(ins) > 3 and ins[3]):
        return None
    scales = values.get(("float", ins[2]))
    if scales is None or len(scales) != len(src):
        return None
    out = []
    for d, sc in zip(src, scales):
        if d is None:
            return None
        if d[0]:
            if sc != 1.0:
                return None
            out.append(d)
        else:
            out.append((0, int(np.floor(d[1] * sc))))
    return out


def _broadcast_dims(dim_lists):
    n = max(len(d) for d in dim_lists)
    padded = [[(0, 1)] * (n - len(d)) + list(d) for d in dim_lists]
    out = []
    for col in zip(*padded):
        rest = [d for d in col if d != (0, 1)]
        if any(d is None for d in rest):
            return None
        if rest and any(d != rest[0] for d in rest):
            return None
        out.append(rest[0] if rest else (0, 1))
    return out


def _reshape_dims(node, src, shape):
    if src is None or shape is None or any(d is None for d in src) or any(s is None for s in shape):
        return None
    allowzero = next((a.i for a in node.attribute if a.name == "allowzero"), 0)
    out, free = [], None
    for k, s in enumerate(shape):
        if s == (0, 0) and not allowzero:
            if k >= len(src):
                return None
            out.append(src[k])
        elif s == (0, -1):
            if free is not None:
                return None
            free = k
            out.append(None)
        else:
            out.append(s)
    if free is None:
        return out
    total = _product(src)
    known = _product([d for k, d in enumerate(out) if k != free])
    if total is None or known is None:
        return None
    # total = a·N + 0 and known = c·N^e: the free dimension is total / known when that is exact
    if known[0] == 0 and known[1]:
        out[free] = _div(total, (0, known[1]))
    elif known[1] == 0 and known[0] and total[0] and total[1] == 0 and total[0] % known[0] == 0:
        out[free] = (0, total[0] // known[0])
    return out if out[free] is not None else None


def _product(dims):
    """The product of dims as Lin, when at most one of them involves N."""
    p = (0, 1)
    for d in dims:
        p = _mul(p, d)
        if p is None:
            return None
    return p


__all__ = ["constant_values", "refine"]

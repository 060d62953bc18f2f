"""Loading critics to audit. A model file someone hands you is untrusted: none of these paths runs its code.

A critic, for the audit, is a function from a float32 array ``[N, state_dim]`` (the system's raw observation order)
to safety Q-values ``[N, n_actions]``; a state is judged safe iff ``max_a Q(s, a) > threshold``.

* **hjverify checkpoints** (``.safetensors``, or legacy ``.pt``): weights and JSON metadata, validated field by field
  before anything is allocated (:mod:`hjverify.learning.checkpoint`); nothing is unpickled.
* **ONNX** (``.onnx``) — the format for critics from elsewhere (``torch.onnx.export`` writes it). The graph is
  checked before it is handed to onnxruntime: no external data, only the standard ONNX operator set (no custom
  domains, no functions), one float32 input ``[N, state_dim]`` and one output, bounded sizes. A standard-operator
  graph is data: onnxruntime evaluates it without running code from the file. Metadata properties
  ``hjverify.system``, ``hjverify.gamma`` and ``hjverify.threshold`` (written by ``hjverify export``) describe it.
* **TorchScript and torch.export programs** (``.pt``, ``.pt2``) carry code: loading them can run it (TorchScript
  can open files; a ``.pt2`` can unpickle objects). They are refused unless the caller says ``trust_model=True``
  (``--trust-model``), and then a warning says that the file's code will run.
"""

from __future__ import annotations

import math
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CheckpointError, CriticError

MAX_MODEL_BYTES = 256 << 20
MAX_ONNX_NODES = 10_000


class TrustedCodeWarning(UserWarning):
    """A model file's code is about to run, because the caller trusted it."""


@dataclass
class Critic:
    fn: object  #: callable float32 numpy [N, d] -> [N, A] (numpy or torch)
    kind: str  #: "hjverify-checkpoint", "onnx", "torchscript", "torch-export", "grid", ...
    system_name: str
    gamma: float
    path: str
    sha256: str
    n_actions: int
    agent: object | None = None  #: the trained agent (checkpoints only): its policy is the nominal policy
    threshold: float = 0.0
    metadata: dict = field(default_factory=dict)
    torch_input: bool = True  #: fn takes a torch tensor (else a numpy array)
    batch: int = 65536  #: states per evaluation call

    def provenance(self) -> dict:
        """What a report cites about the critic."""
        return {"kind": self.kind, "path": self.path, "sha256": self.sha256, "system": self.system_name,
                "gamma": self.gamma, "threshold": self.threshold,
                "training_summary": self.metadata.get("training_summary")}

    def __call__(self, states: np.ndarray, batch: int | None = None) -> np.ndarray:
        batch = batch or self.batch
        x = np.asarray(states, dtype=np.float32)
        from .safeio import check_interrupt

        outs = []
        for i in range(0, len(x), batch):
            check_interrupt()  # a slow critic can still be stopped between batches
            try:
                outs.append(self._eval(x[i : i + batch]))
            except CriticError:
                raise
            except Exception as exc:  # whatever the model's runtime raises
                msg = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]
                raise CriticError(f"{self.path}: the critic failed on a batch of {len(x[i:i + batch])} states "
                                  f"({msg})") from None
        outs = outs or [np.zeros((0, self.n_actions))]
        q = np.concatenate(outs)
        if q.ndim != 2 or q.shape != (len(x), self.n_actions):
            raise CriticError(f"{self.path}: critic returned shape {tuple(q.shape)} for input {tuple(x.shape)}; "
                              f"expected [N, {self.n_actions}] safety Q-values")
        if not np.all(np.isfinite(q)):
            bad = int(np.sum(~np.isfinite(q).all(axis=1)))
            raise CriticError(f"{self.path}: critic returned NaN or infinite values for {bad} of {len(x)} states")
        return q.astype(np.float64)

    def _eval(self, x: np.ndarray) -> np.ndarray:
        if not self.torch_input:
            return np.asarray(self.fn(np.ascontiguousarray(x)), dtype=np.float64)
        import torch

        with torch.no_grad():
            out = self.fn(torch.from_numpy(np.ascontiguousarray(x)))
        if isinstance(out, (tuple, list)) or not hasattr(out, "detach"):
            raise CriticError(f"{self.path}: critic returned a {type(out).__name__}, expected one tensor")
        return np.asarray(out.detach().cpu().numpy(), dtype=np.float64)


def _kind(path: Path) -> str:
    """What the file is, from its bytes and name (never from unpickling)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(9)
    if head[:4] == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            return "broken-zip"
        if any("/code/" in n for n in names):
            return "torchscript"
        if any(n.endswith("/archive_format") or "/models/" in n for n in names):
            return "torch-export"
        return "torch-save"
    if len(head) == 9 and 2 <= int.from_bytes(head[:8], "little") <= size - 8 and head[8:9] == b"{":
        return "safetensors"
    if path.suffix == ".onnx":
        return "onnx"
    if head[:1] == b"\x80":
        return "pickle"
    return "unknown"


def _check_foreign_args(path, system_name, gamma):
    from .systems import get_system

    if system_name is None or gamma is None:
        raise CriticError(f"{path}: a foreign critic needs its system and gamma (what it was trained for)",
                          param="system")
    try:
        system = get_system(system_name)
    except ValueError as exc:
        raise CriticError(str(exc), param="system") from None
    if not (isinstance(gamma, (int, float)) and not isinstance(gamma, bool) and 0.0 < gamma < 1.0):
        raise CriticError(f"gamma {gamma} is outside (0, 1); a safety critic is trained with a discount",
                          param="gamma")
    return system


def _probe(crit: Critic, d: int, n_actions: int) -> Critic:
    """Evaluate once, so a wrong shape or a broken graph fails here with a clear message."""
    try:
        crit(np.zeros((2, d), np.float32))
    except CriticError as exc:
        raise CriticError(f"{exc}; it must map [N, {d}] float32 to [N, {n_actions}]") from None
    except Exception as exc:  # whatever the foreign model raises
        msg = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]
        raise CriticError(f"{crit.path}: critic failed on input [2, {d}] float32 ({msg}); it must map [N, {d}] to "
                          f"[N, {n_actions}]") from None
    return crit


def load_critic(path, system_name: str | None = None, gamma: float | None = None, *,
                trust_model: bool = False) -> Critic:
    """Load a critic from ``path``; ``system_name``/``gamma`` are required for foreign files that do not say."""
    from .artifacts import file_hash
    from .safeio import regular_file

    path = regular_file(path, "model file", "model", MAX_MODEL_BYTES, error=CriticError)
    try:
        kind = _kind(path)
        digest = file_hash(path)
    except OSError as exc:
        raise CriticError(f"model file {str(path)!r} cannot be read ({exc.strerror})", param="model") from None
    if kind in ("safetensors", "torch-save"):
        return _checkpoint_critic(path, digest, system_name, gamma)
    if kind == "onnx":
        return _onnx_critic(path, digest, system_name, gamma)
    if kind in ("torchscript", "torch-export"):
        if not trust_model:
            raise CriticError(f"{path}: a {kind} file carries code that runs when it is loaded; refused. Export the "
                              "critic to ONNX (torch.onnx.export), or pass trust_model (--trust-model) if you trust "
                              "this file", param="model")
        return _trusted_torch_critic(path, digest, kind, system_name, gamma)
    if kind == "pickle":
        raise CriticError(f"{path}: a bare pickle; never loaded, since unpickling can run code. Give an hjverify "
                          "checkpoint or an ONNX file", param="model")
    if kind == "broken-zip":
        raise CriticError(f"{path}: a damaged or truncated archive", param="model")
    raise CriticError(f"{path}: not an hjverify checkpoint (.safetensors, .pt) or an ONNX file (.onnx)",
                      param="model")


def _checkpoint_critic(path, digest, system_name, gamma) -> Critic:
    from .learning.checkpoint import load_checkpoint

    try:
        agent, meta = load_checkpoint(path, system_name)
    except CheckpointError as exc:
        raise CriticError(str(exc), param=exc.param) from None
    g = float(meta["gamma_safety"])
    if gamma is not None and not (isinstance(gamma, (int, float)) and abs(gamma - g) <= 1e-12):
        raise CriticError(f"{path}: the checkpoint's safety critic has gamma {g}, not {gamma}; leave gamma out",
                          param="gamma")
    return Critic(agent.safety, "hjverify-checkpoint", meta["system"]["name"], g, str(path), digest,
                  int(meta["n_actions"]), agent=agent, threshold=float(meta["threshold"]), metadata=meta)


# ---------------------------------------------------------------------------------------------------------
# ONNX


def _onnx_critic(path, digest, system_name, gamma) -> Critic:
    try:
        import onnx
        import onnxruntime as ort
    except ImportError:  # pragma: no cover - both are dependencies
        raise CriticError("reading ONNX critics needs the onnx and onnxruntime packages") from None
    if path.stat().st_size > MAX_ONNX_BYTES:
        raise CriticError(f"{path}: {path.stat().st_size / 2**20:.0f} MiB, more than the {MAX_ONNX_BYTES >> 20} MiB "
                          "hjverify reads for an ONNX critic", param="model")
    try:
        model = onnx.load_model(str(path), load_external_data=False)
    except Exception as exc:
        raise CriticError(f"{path}: not a readable ONNX model ({str(exc).splitlines()[0][:120]})",
                          param="model") from None
    props = {p.key: p.value for p in model.metadata_props}
    system_name = system_name or props.get("hjverify.system")
    if gamma is None and "hjverify.gamma" in props:
        try:
            gamma = float(props["hjverify.gamma"])
        except ValueError:
            raise CriticError(f"{path}: metadata hjverify.gamma {props['hjverify.gamma']!r} is not a number",
                              param="model") from None
    system = _check_foreign_args(path, system_name, gamma)
    row_max, row_flops = _check_onnx_graph(path, model, system.state_dim)
    threshold = 0.0
    if "hjverify.threshold" in props:
        try:
            threshold = float(props["hjverify.threshold"])
        except ValueError:
            threshold = float("nan")
        if not math.isfinite(threshold):
            raise CriticError(f"{path}: metadata hjverify.threshold is not a finite number", param="model")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 4  # errors reach the user as hjverify's one line, not onnxruntime's log
    try:
        session = ort.InferenceSession(model.SerializeToString(), sess_options=opts,
                                       providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise CriticError(f"{path}: onnxruntime refused the graph ({str(exc).splitlines()[0][:160]})",
                          param="model") from None
    name = session.get_inputs()[0].name

    def fn(x):
        return session.run(None, {name: x})[0]

    crit = Critic(fn, "onnx", system.name, float(gamma), str(path), digest, system.n_actions, threshold=threshold,
                  metadata={"onnx_metadata": props}, torch_input=False,
                  batch=int(max(1, min(65536, MAX_EVAL_ELEMENTS // row_max, MAX_BATCH_FLOPS // row_flops))))
    return _probe(crit, system.state_dim, system.n_actions)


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
MAX_ROW_ELEMENTS = 1 << 22  #: largest intermediate tensor per input row (4 Mi elements)
MAX_ROW_FLOPS = 1 << 26  #: arithmetic per input row (64 Mi multiply-adds: an MLP of four 4096-wide layers)
MAX_ONNX_BYTES = 64 << 20  #: largest ONNX file read (parsing can take several times the file's size)
MAX_TYPED_ELEMENTS = 1 << 20  #: initializer values stored as protobuf lists instead of raw bytes
MAX_EVAL_ELEMENTS = 1 << 26  #: the evaluation batch is chosen so no intermediate exceeds this (256 MiB float32)
MAX_BATCH_FLOPS = 1 << 31  #: and so one batch takes about a second at most (Ctrl-C is honoured between batches)


def _check_onnx_graph(path, model, d: int) -> tuple[int, float]:
    """Only what onnxruntime evaluates as plain data: standard feed-forward operators (:data:`ONNX_OPERATORS`),
    no external data, no functions or subgraphs, no sparse tensors, one float32 ``[N, d]`` input and one output,
    and every intermediate tensor's size known from shape inference and bounded per input row, and the arithmetic
    per row bounded. Returns the largest intermediate's elements per row and the operations per row."""
    import onnx
    from onnx import AttributeProto, TensorProto

    def bad(why):
        return CriticError(f"{path}: ONNX model refused: {why}", param="model")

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

    def external(t):
        return t.data_location == TensorProto.EXTERNAL or len(t.external_data) > 0

    for t in g.initializer:
        if external(t):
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
            if attr.type == AttributeProto.TENSOR and external(attr.t):
                raise bad(f"{where} keeps a tensor in an external file")
    inputs = [i for i in g.input if i.name not in {t.name for t in g.initializer}]
    if len(inputs) != 1 or len(g.output) != 1:
        raise bad(f"it has {len(inputs)} inputs and {len(g.output)} outputs; a critic maps one [N, {d}] input to "
                  "one [N, n_actions] output")
    tt = inputs[0].type.tensor_type
    dims = tt.shape.dim
    if (tt.elem_type != TensorProto.FLOAT or len(dims) != 2 or not dims[1].HasField("dim_value")
            or dims[1].dim_value != d or dims[0].HasField("dim_value")):
        raise bad(f"its input is not float32 [N, {d}] with a free batch dimension N")
    try:
        onnx.checker.check_model(model)
        inferred = onnx.shape_inference.infer_shapes(model, strict_mode=True, data_prop=True)
    except Exception as exc:
        raise bad(f"the ONNX checker rejects it ({str(exc).splitlines()[0][:120]})") from None
    batch = dims[0].dim_param or None
    shapes = {inputs[0].name: [None, d]}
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
    row_max, flops = d, 0
    for v, dims_v in shapes.items():
        per_row = int(np.prod([x for x in dims_v if x is not None], dtype=np.float64))
        if v not in {t.name for t in g.initializer}:  # initializers are bounded by the file's size
            if per_row > MAX_ROW_ELEMENTS:
                raise bad(f"tensor {v!r} has {per_row:,} elements per input row; the limit is "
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
        raise bad(f"evaluating it takes about {flops:,.0f} operations per input row; the limit is "
                  f"{MAX_ROW_FLOPS:,}")
    return row_max, max(flops, 1.0)


# ---------------------------------------------------------------------------------------------------------
# TorchScript and torch.export, only when trusted


def _trusted_torch_critic(path, digest, kind, system_name, gamma) -> Critic:
    import torch

    system = _check_foreign_args(path, system_name, gamma)
    warnings.warn(f"{path}: loading a {kind} file runs the code it carries (trusted by the caller)",
                  TrustedCodeWarning, stacklevel=3)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            if kind == "torchscript":
                fn = torch.jit.load(str(path), map_location="cpu")
                fn.eval()
            else:
                fn = torch.export.load(str(path)).module()
    except Exception as exc:
        msg = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]
        raise CriticError(f"{path}: cannot load as {kind} ({msg})", param="model") from None
    crit = Critic(fn, kind, system.name, float(gamma), str(path), digest, system.n_actions)
    return _probe(crit, system.state_dim, system.n_actions)


def agent_critic(agent, system, threshold: float = 0.0) -> Critic:
    """An agent being trained (or just trained) as a critic: its safety network at its current γ."""
    return Critic(agent.safety, "training run", system.name, agent.gamma_safety, "", "", system.n_actions,
                  agent=agent, threshold=threshold)


def grid_critic(solution, path: str = "<grid solution>") -> Critic:
    """A grid solution as a critic (Q from the solution, interpolated between nodes): the audit's baseline."""
    from .interpolation import interpolate

    q = solution.q_values()
    grid = solution.grid

    def fn(x):
        # float32 inputs can fall a rounding error outside the box: clamp (the critic is defined everywhere)
        pts = np.clip(np.asarray(x, np.float64), grid.low, grid.high)
        return np.stack([interpolate(q[a], grid, pts) for a in range(q.shape[0])], axis=1)

    return Critic(fn, "grid", solution.system.name, solution.gamma, path, solution.sha256 or "", q.shape[0],
                  torch_input=False)

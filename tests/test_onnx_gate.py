"""The ONNX gate and runtime: an untrusted critic cannot tell the audit from deployment, cannot get past the size,
time and type bounds, and an ordinary exported critic is accepted and evaluated as torch evaluates it.

Every hostile graph here is built for real and handed to :func:`load_critic`, as a user would."""

from __future__ import annotations

import os
import signal
import threading
import time
import warnings

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper

from hjverify.errors import CriticError
from hjverify.evaluate import onnx_runtime
from hjverify.evaluate.critics import Critic, load_critic
from tests.helpers import onnx_model

H = helper.make_node
I64 = np.int64


def _save(tmp_path, name, model):
    import onnx

    p = tmp_path / f"{name}.onnx"
    onnx.save(model, p)
    return p


def _load(tmp_path, name, model):
    return load_critic(_save(tmp_path, name, model), "cartpole", 0.9)


def _refused(tmp_path, name, model, why):
    with pytest.raises(CriticError, match="refused") as info:
        _load(tmp_path, name, model)
    assert why in str(info.value), (name, str(info.value))
    assert len(str(info.value).splitlines()) == 1


W = {"w": np.linspace(-1, 1, 8, dtype=np.float32).reshape(4, 2)}
STATES = np.random.default_rng(0).normal(size=(300, 4)).astype(np.float32) * 0.3


def _one_at_a_time(c, x):
    return np.concatenate([c(x[i: i + 1]) for i in range(len(x))])


# ---------------------------------------------------------------------------------------------------------
# Item 1: sizes come from inference alone


def test_declared_sizes_are_not_taken_on_trust(tmp_path):
    """The graph declares 4 elements per row for a tensor that really holds 4N; a (4N)^2 product follows."""
    nodes = [H("Reshape", ["obs", "flat_shape"], ["flat"]),
             H("Unsqueeze", ["flat", "ax1"], ["col"]), H("Unsqueeze", ["flat", "ax0"], ["row"]),
             H("Mul", ["col", "row"], ["square"]), H("ReduceSum", ["square", "ax1"], ["s"], keepdims=0),
             H("Slice", ["s", "z", "two", "z"], ["s2"]), H("Unsqueeze", ["s2", "ax0"], ["s3"]),
             H("MatMul", ["obs", "w"], ["h"]), H("Add", ["h", "s3"], ["q"])]
    lies = [helper.make_tensor_value_info(n, TensorProto.FLOAT, dims) for n, dims in
            (("flat", [4]), ("col", [4, 1]), ("row", [1, 4]), ("square", [4, 4]), ("s", [4]), ("s2", [2]))]
    model = onnx_model(nodes, {**W, "flat_shape": np.array([-1], I64), "ax0": np.array([0], I64),
                               "ax1": np.array([1], I64), "z": np.array([0], I64), "two": np.array([2], I64)},
                       value_info=lies)
    _refused(tmp_path, "declared", model, "cannot give as fixed or as the batch size")
    # the output's declared shape is not trusted either: inference says [N, 4]
    ident = onnx_model([H("Identity", ["obs"], ["q"])])
    _refused(tmp_path, "ident", ident, "output has shape [N, 4], not [N, 2]")


def test_quadratic_and_bounded_sizes(tmp_path):
    reverse = [H("Slice", ["obs", "st", "en", "ax", "step"], ["r"]), H("MatMul", ["r", "w"], ["q"])]
    _refused(tmp_path, "reverse", onnx_model(reverse, {**W, "st": np.array([-1], I64), "ax": np.array([0], I64),
                                                       "en": np.array([-(2 ** 62)], I64), "step": np.array([-1], I64)}),
             "cannot give as fixed or as the batch size")
    _refused(tmp_path, "concat", onnx_model(
        [H("Concat", ["obs", "obs", "obs"], ["c"], axis=0), H("Slice", ["c", "s0", "s1", "s2"], ["q"])],
        {"s0": np.array([0], I64), "s1": np.array([2], I64), "s2": np.array([1], I64)}), "batch size")
    big = onnx_model([H("Unsqueeze", ["obs", "ax"], ["u"]), H("Mul", ["u", "big"], ["m"]),
                      H("ReduceSum", ["m", "ax"], ["q0"], keepdims=0), H("Slice", ["q0", "z", "two", "one"], ["q"])],
                     {"big": np.zeros((1, 1, 2_000_000), np.float32), "ax": np.array([2], I64),
                      "z": np.array([0], I64), "two": np.array([2], I64), "one": np.array([1], I64)})
    _refused(tmp_path, "bigrow", big, "elements per input row")
    slow = [H("MatMul", ["obs", "w1"], ["h"]), H("Unsqueeze", ["h", "ax"], ["hu"]),
            H("Unsqueeze", ["h", "ax1"], ["hv"]), H("Mul", ["hu", "hv"], ["p"]),
            *[H("MatMul", [f"p{i}" if i else "p", "p"], [f"p{i + 1}"]) for i in range(4)],
            H("ReduceSum", ["p4", "ax12"], ["r"], keepdims=0), H("Slice", ["r", "s0", "s1", "s2"], ["q"])]
    _refused(tmp_path, "slow", onnx_model(slow, {"w1": np.ones((4, 512), np.float32), "ax": np.array([2], I64),
                                                 "ax1": np.array([1], I64), "ax12": np.array([2], I64),
                                                 "s0": np.array([0], I64), "s1": np.array([2], I64),
                                                 "s2": np.array([1], I64)}), "operations per input row")


# ---------------------------------------------------------------------------------------------------------
# Item 2: the audit measures the deployed function


def _branch_on_batch(reader="Shape"):
    """Q = +1 (safe) one row at a time, -1 in any batch of two or more rows."""
    first = ([H("Shape", ["obs"], ["shp"]), H("Gather", ["shp", "zero"], ["n"], axis=0)] if reader == "Shape"
             else [H("Size", ["obs"], ["n4"]), H("Div", ["n4", "four"], ["n"])])
    nodes = first + [H("Equal", ["n", "one"], ["alone"]), H("Where", ["alone", "pos", "neg"], ["sign"]),
                     H("MatMul", ["obs", "w0"], ["zero_q"]), H("Add", ["zero_q", "sign"], ["q"])]
    return onnx_model(nodes, {"zero": np.array(0, I64), "one": np.array(1, I64), "four": np.array(4, I64),
                              "pos": np.ones((1, 2), np.float32), "neg": -np.ones((1, 2), np.float32),
                              "w0": np.zeros((4, 2), np.float32)})


def test_a_critic_cannot_branch_on_the_batch_size(tmp_path):
    for reader in ("Shape", "Size"):
        _refused(tmp_path, f"branch_{reader}", _branch_on_batch(reader), "depend on the batch size")
    # through a Range over the batch, summed into the values
    rng = [H("Shape", ["obs"], ["shp"]), H("Gather", ["shp", "zero"], ["n"], axis=0),
           H("Range", ["zero", "n", "one"], ["r"]), H("ReduceSum", ["r"], ["total"], keepdims=0),
           H("Cast", ["total"], ["tf"], to=TensorProto.FLOAT), H("MatMul", ["obs", "w"], ["h"]),
           H("Add", ["h", "tf"], ["q"])]
    _refused(tmp_path, "range", onnx_model(rng, {**W, "zero": np.array(0, I64), "one": np.array(1, I64)}),
             "depend on the batch size")
    # reading a fixed dimension is fine: Shape(x)[1] is 4 whatever the batch
    fixed = [H("Shape", ["obs"], ["shp"]), H("Gather", ["shp", "idx"], ["d"], axis=0),
             H("Cast", ["d"], ["df"], to=TensorProto.FLOAT), H("MatMul", ["obs", "w"], ["h"]),
             H("Div", ["h", "df"], ["q"])]
    c = _load(tmp_path, "fixed", onnx_model(fixed, {**W, "idx": np.array(1, I64)}))
    assert c.fn.mode.startswith("batched")
    np.testing.assert_allclose(c(STATES), STATES @ W["w"] / 4, rtol=1e-6)


MIXERS = {
    "mean over the batch": ([H("ReduceMean", ["obs"], ["m"], axes=[0], keepdims=1), H("Sub", ["obs", "m"], ["c"]),
                             H("MatMul", ["c", "w"], ["q"])], {}),
    "softmax over the batch": ([H("Softmax", ["obs"], ["s"], axis=0), H("MatMul", ["s", "w"], ["q"])], {}),
    "cumulative sum": ([H("CumSum", ["obs", "zero"], ["s"]), H("MatMul", ["s", "w"], ["q"])],
                       {"zero": np.array(0, I64)}),
    "transpose and reshape": ([H("Transpose", ["obs"], ["t"], perm=[1, 0]), H("Reshape", ["t", "shape"], ["r"]),
                               H("MatMul", ["r", "w"], ["q"])], {"shape": np.array([-1, 4], I64)}),
    "normalised across rows": ([H("Unsqueeze", ["obs", "ax"], ["u"]), H("LRN", ["u"], ["l"], size=3),
                                H("Squeeze", ["l", "ax"], ["r"]), H("MatMul", ["r", "w"], ["q"])],
                               {"ax": np.array([0, 3], I64)}),
    "first row broadcast": ([H("Shape", ["obs"], ["shp"]), H("Gather", ["shp", "z"], ["n"], axis=0),
                             H("Unsqueeze", ["n", "ax"], ["n1"]), H("Expand", ["z", "n1"], ["zeros"]),
                             H("Gather", ["obs", "zeros"], ["first"], axis=0), H("Add", ["obs", "first"], ["s"]),
                             H("MatMul", ["s", "w"], ["q"])], {"z": np.array(0, I64), "ax": np.array([0], I64)}),
    "gram matrix": ([H("Transpose", ["obs"], ["t"], perm=[1, 0]), H("MatMul", ["t", "obs"], ["g"]),
                     H("MatMul", ["obs", "g"], ["h"]), H("MatMul", ["h", "w"], ["q"])], {}),
    "alternating constants": ([H("Shape", ["obs"], ["shp"]), H("Gather", ["shp", "z"], ["n"], axis=0),
                               H("Unsqueeze", ["n", "ax"], ["n1"]), H("Concat", ["n1", "two"], ["s2"], axis=0),
                               H("Expand", ["ab", "s2"], ["rows"]), H("Concat", ["two", "n1"], ["s3"], axis=0),
                               H("Reshape", ["rows", "s3"], ["mixed"]), H("Transpose", ["mixed"], ["alt"],
                                                                          perm=[1, 0]),
                               H("MatMul", ["obs", "w"], ["h"]), H("Add", ["h", "alt"], ["q"])],
                              {"z": np.array(0, I64), "ax": np.array([0], I64), "two": np.array([2], I64),
                               "ab": np.array([[0.0, 1.0]], np.float32)}),
    "max-pool indices": ([H("Unsqueeze", ["obs", "ax"], ["u"]), H("MaxPool", ["u"], ["y", "idx"], kernel_shape=[1]),
                          H("Cast", ["idx"], ["f"], to=TensorProto.FLOAT), H("Squeeze", ["f", "ax"], ["s"]),
                          H("MatMul", ["s", "w"], ["q"])], {"ax": np.array([1], I64)}),
}


@pytest.mark.parametrize("name", sorted(MIXERS))
def test_graphs_that_mix_rows_are_evaluated_one_row_at_a_time(tmp_path, name):
    nodes, inits = MIXERS[name]
    c = _load(tmp_path, name.replace(" ", "_"), onnx_model(nodes, {**W, **inits}))
    assert c.fn.mode.startswith("one row at a time"), c.fn.mode
    # what the audit computes in batches is exactly what a filter deploys, one row at a time
    np.testing.assert_array_equal(c(STATES), _one_at_a_time(c, STATES))


def test_the_spot_check_catches_a_batch_dependence_the_proof_missed(tmp_path):
    nodes, inits = MIXERS["mean over the batch"]
    c = _load(tmp_path, "mix", onnx_model(nodes, {**W, **inits}))
    c.fn.rows_why = ""  # as if the proof had (wrongly) passed
    q = c(STATES)
    assert c.fn.mode.startswith("one row at a time") and "differed from the batch" in c.fn.mode
    np.testing.assert_array_equal(q, _one_at_a_time(c, STATES))


def test_a_cast_that_wraps_the_batch_size_is_not_followed_as_exact(tmp_path):
    """Cast(N to uint8) equals N only below 256: a shape chosen by that comparison is not a known constant."""
    nodes = [H("Shape", ["obs"], ["shp"]), H("Gather", ["shp", "z"], ["n"], axis=0),
             H("Unsqueeze", ["n", "ax"], ["n1"]), H("Cast", ["n1"], ["n8"], to=TensorProto.UINT8),
             H("Cast", ["n8"], ["n64"], to=TensorProto.INT64), H("Equal", ["n64", "n1"], ["small"]),
             H("Where", ["small", "s22", "s14"], ["pq"]), H("Reshape", ["c4", "pq"], ["r"]),
             H("Transpose", ["r"], ["t"], perm=[1, 0]), H("Reshape", ["t", "m1"], ["flat"]),
             H("Slice", ["flat", "z1", "two"], ["delta"]), H("MatMul", ["obs", "w"], ["h"]),
             H("Add", ["h", "delta"], ["q"])]
    inits = {"z": np.array(0, I64), "ax": np.array([0], I64), "s22": np.array([2, 2], I64),
             "s14": np.array([1, 4], I64), "c4": np.array([0, 1, -1, 0], np.float32), "m1": np.array([-1], I64),
             "z1": np.array([0], I64), "two": np.array([2], I64)}
    _refused(tmp_path, "castwrap", onnx_model(nodes, {**W, **inits}), "cannot give as fixed or as the batch size")


def test_the_spot_check_has_no_tolerance_a_file_could_scale(tmp_path):
    """Outputs offset by 1e6 with the threshold moved along: a relative tolerance would admit differences of ±10."""
    c = _load(tmp_path, "offset", onnx_model([H("MatMul", ["obs", "w"], ["h"]), H("Add", ["h", "off"], ["q"])],
                                             {**W, "off": np.array([1e6, 1e6], np.float32)}))
    out = c.fn._run(STATES, onnx_runtime._onnxruntime().RunOptions())
    assert c.fn._spot_check(STATES, out) == ""  # the genuine batch passes bit for bit
    nudged = out.copy()
    nudged[:, 1] = np.nextafter(nudged[:, 1], np.float32(np.inf))  # one ulp (0.0625 at 1e6) on every row
    assert "differed from the batch" in c.fn._spot_check(STATES, nudged)


def test_a_batch_size_moved_by_a_computed_gather_is_still_tainted(tmp_path):
    """Gather(Shape, Identity([1, 0]))[1] is N: positions computed at run time may move any element anywhere."""
    nodes = [H("Shape", ["obs"], ["s"]), H("Identity", ["perm_c"], ["perm"]), H("Gather", ["s", "perm"], ["sp"]),
             H("Gather", ["sp", "one"], ["n"]), H("Cast", ["n"], ["nf"], to=TensorProto.FLOAT),
             H("MatMul", ["obs", "w"], ["h"]), H("Add", ["h", "nf"], ["q"])]
    inits = {"perm_c": np.array([1, 0], I64), "one": np.array([1], I64)}
    _refused(tmp_path, "gather", onnx_model(nodes, {**W, **inits}), "values depend on the batch size")


def test_opset_9_slices_with_attribute_bounds_are_understood(tmp_path):
    nodes = [H("Slice", ["obs"], ["s"], starts=[0], ends=[2], axes=[1]), H("MatMul", ["s", "w2"], ["q"])]
    c = _load(tmp_path, "slice9", onnx_model(nodes, {"w2": np.ones((2, 2), np.float32)}, opset=("", 9)))
    assert c.fn.mode.startswith("batched")
    np.testing.assert_allclose(c(STATES), (STATES[:, :2].sum(1, keepdims=True) * np.ones(2)), rtol=1e-6)


def test_work_that_grows_with_an_attribute_is_counted(tmp_path):
    """LRN sums over `size` neighbours per element: 2^28 of them is far past the bound, however small the tensor."""
    nodes = [H("Unsqueeze", ["obs", "ax"], ["u"]), H("LRN", ["u"], ["l"], size=2 ** 28 + 1),
             H("Squeeze", ["l", "ax"], ["r"]), H("MatMul", ["r", "w"], ["q"])]
    _refused(tmp_path, "lrn", onnx_model(nodes, {**W, "ax": np.array([2, 3], I64)}), "operations per input row")


def test_operators_without_a_cost_bound_are_refused(tmp_path):
    nodes = [H("Unsqueeze", ["obs", "ax"], ["u"]), H("ImageDecoder", ["u"], ["img"]), H("MatMul", ["obs", "w"], ["q"])]
    _refused(tmp_path, "decoder", onnx_model(nodes, {**W, "ax": np.array([2], I64)}, opset=("", 20)),
             "no bound on the work of operator ImageDecoder")


def test_work_that_depends_on_the_values_read_is_refused(tmp_path):
    nodes = [H("Unsqueeze", ["obs", "ax"], ["u"]), H("Unsqueeze", ["u", "ax"], ["img"]),
             H("MaxRoiPool", ["img", "rois"], ["p"], pooled_shape=[1, 1]), H("Flatten", ["p"], ["f"]),
             H("MatMul", ["f", "w1"], ["q"])]
    inits = {"ax": np.array([1], I64), "rois": np.array([[0, 0, 0, 3, 0]], np.float32),
             "w1": np.ones((1, 2), np.float32)}
    _refused(tmp_path, "roi", onnx_model(nodes, inits), "depends on the values it reads")


def test_shape_inference_does_not_build_huge_constants(tmp_path):
    """Range(0, 2^40): inference must not materialise the values (a 300-byte file, terabytes of memory)."""
    nodes = [H("Range", ["r0", "r1", "r2"], ["rg"]), H("Cast", ["rg"], ["rgf"], to=TensorProto.FLOAT),
             H("ReduceSum", ["rgf"], ["s"], keepdims=0), H("Add", ["obs", "s"], ["d"]), H("MatMul", ["d", "w"], ["q"])]
    inits = {"r0": np.array(0, I64), "r1": np.array(2 ** 40, I64), "r2": np.array(1, I64)}
    t0 = time.monotonic()
    _refused(tmp_path, "range", onnx_model(nodes, {**W, **inits}), "elements per input row")
    assert time.monotonic() - t0 < 30


def test_sessions_run_the_graph_unoptimised(tmp_path):
    """Constant folding would evaluate a file's constant subgraphs inside the session's constructor, unstoppably."""
    c = _load(tmp_path, "plain", onnx_model([H("MatMul", ["obs", "w"], ["q"])], W))
    ort = onnx_runtime._onnxruntime()
    assert (c.fn.session.get_session_options().graph_optimization_level
            == ort.GraphOptimizationLevel.ORT_DISABLE_ALL)


def test_randomness_is_refused(tmp_path):
    mm = H("MatMul", ["d", "w"], ["q"])
    cases = {
        "normal": ([H("RandomNormalLike", ["obs"], ["r"]), H("Add", ["obs", "r"], ["d"]), mm], {}),
        "uniform": ([H("RandomUniform", [], ["r"], shape=[1, 4]), H("Add", ["obs", "r"], ["d"]), mm], {}),
        "bernoulli": ([H("Sigmoid", ["obs"], ["p"]), H("Bernoulli", ["p"], ["b"]), H("Mul", ["obs", "b"], ["d"]),
                       mm], {}),
        "dropout": ([H("Dropout", ["obs", "ratio", "train"], ["d"]), mm],
                    {"ratio": np.array(0.5, np.float32), "train": np.array(True)}),
    }
    for name, (nodes, inits) in cases.items():
        _refused(tmp_path, name, onnx_model(nodes, {**W, **inits}), "random" if name != "dropout" else "training")
    bn = [H("BatchNormalization", ["obs", "s", "b", "m", "v"], ["d"], training_mode=1), mm]
    ones, zeros = np.ones(4, np.float32), np.zeros(4, np.float32)
    _refused(tmp_path, "bn", onnx_model(bn, {**W, "s": ones, "b": zeros, "m": zeros, "v": ones}, opset=("", 15)),
             "training mode")
    # Dropout at inference (no training flag, or a constant false one) is the identity
    for train in (None, np.array(False)):
        inits = {**W, "ratio": np.array(0.5, np.float32), **({"train": train} if train is not None else {})}
        node = H("Dropout", ["obs", "ratio"] + (["train"] if train is not None else []), ["d"])
        c = _load(tmp_path, "dropout_eval", onnx_model([node, mm], inits))
        np.testing.assert_allclose(c(STATES), STATES @ W["w"], rtol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# Item 3: numeric types only, float outputs, stoppable batches


def test_only_numeric_tensors_and_float_outputs(tmp_path):
    big_string = [H("Unsqueeze", ["obs", "ax"], ["u"]), H("Expand", ["u", "shape"], ["e"]),
                  H("Cast", ["e"], ["s"], to=TensorProto.STRING), H("Cast", ["s"], ["f"], to=TensorProto.FLOAT),
                  H("ReduceSum", ["f", "ax"], ["r"], keepdims=0), H("MatMul", ["r", "w"], ["q"])]
    _refused(tmp_path, "string", onnx_model(big_string, {**W, "ax": np.array([2], I64),
                                                         "shape": np.array([1, 4, 64], I64)}), "STRING")
    for elem, name in ((TensorProto.BOOL, "BOOL"), (TensorProto.INT64, "INT64")):
        out = [helper.make_tensor_value_info("q", elem, ["n", 2])]
        nodes = [H("MatMul", ["obs", "w"], ["h"]), H("Cast", ["h"], ["q"], to=elem)]
        _refused(tmp_path, f"out_{name}", onnx_model(nodes, W, outputs=out), f"element type {name}")
    seq = [H("SequenceConstruct", ["obs"], ["sq"]), H("SequenceAt", ["sq", "z"], ["d"]),
           H("MatMul", ["d", "w"], ["q"])]
    _refused(tmp_path, "sequence", onnx_model(seq, {**W, "z": np.array(0, I64)}), "sequences")
    out64 = [helper.make_tensor_value_info("q", TensorProto.DOUBLE, ["n", 2])]
    nodes = [H("MatMul", ["obs", "w"], ["h"]), H("Cast", ["h"], ["q"], to=TensorProto.DOUBLE)]
    c = _load(tmp_path, "f64", onnx_model(nodes, W, outputs=out64))
    np.testing.assert_allclose(c(STATES), STATES @ W["w"], rtol=1e-6)


def _heavy(tmp_path):
    """About 2^25 multiply-adds per row: within the bounds, about a second per batch of 64 rows."""
    inits = {"w1": np.full((4, 2048), 1e-3, np.float32), "w2": np.full((2048, 2048), 1e-3, np.float32),
             "w3": np.full((2048, 2), 1e-3, np.float32)}
    nodes = [H("MatMul", ["obs", "w1"], ["h1"]), *[H("MatMul", [f"h{i}", "w2"], [f"h{i + 1}"]) for i in range(1, 8)],
             H("MatMul", ["h8", "w3"], ["q"])]
    return _load(tmp_path, "heavy", onnx_model(nodes, inits))


def test_a_batch_past_its_time_budget_is_stopped(tmp_path, monkeypatch):
    c = _heavy(tmp_path)
    x = np.zeros((100 * c.batch, 4), np.float32)  # one evaluation call of several seconds
    t0 = time.perf_counter()
    c.fn(x[: c.batch])
    one = time.perf_counter() - t0
    monkeypatch.setattr(onnx_runtime, "MAX_BATCH_SECONDS", one / 10)
    before = threading.active_count()
    t0 = time.perf_counter()
    with pytest.raises(CriticError, match="took more than"):
        c.fn(x)
    assert time.perf_counter() - t0 < 20 * one  # stopped, not run to the end (100 batches' worth)
    assert threading.active_count() == before  # the worker is gone


@pytest.mark.parametrize("cli", [False, True], ids=["default-handler", "safe-points"])
def test_ctrl_c_lands_inside_a_batch(tmp_path, cli):
    import contextlib

    from hjverify.safeio import interrupts_at_safe_points

    c = _heavy(tmp_path)
    x = np.zeros((100 * c.batch, 4), np.float32)
    t0 = time.perf_counter()
    c.fn(x[: c.batch])
    one = time.perf_counter() - t0
    timer = threading.Timer(5 * one, lambda: os.kill(os.getpid(), signal.SIGINT))
    with interrupts_at_safe_points() if cli else contextlib.nullcontext():
        t0 = time.perf_counter()
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            c.fn(x)  # one onnxruntime run of about 100 batches' worth
        elapsed = time.perf_counter() - t0
    timer.join()
    assert elapsed < 50 * one, (elapsed, one)  # well before the run would have ended


# ---------------------------------------------------------------------------------------------------------
# Item 4: ordinary exported critics are accepted and evaluate as torch does


class NormMLP(torch.nn.Module):
    """An MLP with the normalisation layers and activations exporters emit, plus a constant-table lookup."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 64), torch.nn.BatchNorm1d(64), torch.nn.Tanh(),
                                       torch.nn.Linear(64, 64), torch.nn.LayerNorm(64), torch.nn.Softplus(),
                                       torch.nn.Linear(64, 2))
        self.register_buffer("table", torch.randn(5, 2) * 0.1)

    def forward(self, x):
        q = self.net(x)
        q = torch.where(torch.tensor([True, False]), q, 0.5 * q)
        idx = torch.clamp((x[:, 0] * 2).long() + 2, 0, 4)
        return q + self.table[idx]


class TableCritic(torch.nn.Module):
    """A table-lookup critic computing in float64: one Euler step of the pole, then multilinear interpolation of a
    table over (theta, theta_dot)."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.register_buffer("table", torch.randn(2, 11, 13, generator=g, dtype=torch.float64))
        self.register_buffer("lo", torch.tensor([-0.3, -3.0], dtype=torch.float64))
        self.register_buffer("hi", torch.tensor([0.3, 3.0], dtype=torch.float64))
        self.register_buffer("n", torch.tensor([10.0, 12.0], dtype=torch.float64))

    def forward(self, x):
        x = x.to(torch.float64)
        th, om = x[:, 2], x[:, 3]
        om2 = om + 0.02 * (torch.sin(th) * 9.8 - torch.cos(th) * 0.5)
        u = (torch.stack([th + 0.02 * om2, om2], 1) - self.lo) / (self.hi - self.lo) * self.n
        u = torch.clamp(u, torch.zeros_like(u), torch.full_like(u, 1.0) * self.n)
        i0 = torch.minimum(torch.floor(u), self.n - 1)
        f = u - i0
        i, j = i0[:, 0].long(), i0[:, 1].long()
        out = []
        for a in range(2):
            t = self.table[a]
            out.append(t[i, j] * (1 - f[:, 0]) * (1 - f[:, 1]) + t[i, j + 1] * (1 - f[:, 0]) * f[:, 1]
                       + t[i + 1, j] * f[:, 0] * (1 - f[:, 1]) + t[i + 1, j + 1] * f[:, 0] * f[:, 1])
        return torch.stack(out, 1)


class SplitSort(torch.nn.Module):
    """torch.chunk and torch.sort: the exporter computes their sizes from Shape (Slice ends, TopK's k)."""

    def __init__(self):
        super().__init__()
        self.l1 = torch.nn.Linear(4, 8)
        self.l2 = torch.nn.Linear(8, 2)

    def forward(self, x):
        a, b = torch.chunk(x, 2, 1)
        s, _ = torch.sort(torch.cat([b, a], 1), dim=1)
        return self.l2(torch.relu(self.l1(s)))


class IndexPut(TableCritic):
    def forward(self, x):
        q = super().forward(x)
        out = torch.zeros_like(q)
        out[:, 0] = q[:, 0]
        out[:, 1] = q[:, 1]
        return out


def export(module, path, dynamo: bool):
    module.eval()
    x = torch.zeros(3, 4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dynamo:
            torch.onnx.export(module, (x,), str(path), dynamo=True, input_names=["x"], output_names=["q"],
                              dynamic_shapes={"x": {0: torch.export.Dim("batch")}}, verbose=False)
        else:
            torch.onnx.export(module, (x,), str(path), dynamo=False, opset_version=17, input_names=["x"],
                              output_names=["q"], dynamic_axes={"x": {0: "batch"}, "q": {0: "batch"}})
    return path


def _torch_values(module, x):
    with torch.no_grad():
        return module(torch.from_numpy(x)).double().numpy()


@pytest.mark.parametrize("dynamo", [False, True], ids=["legacy", "dynamo"])
@pytest.mark.parametrize("cls", [NormMLP, TableCritic, SplitSort], ids=["norm-mlp", "table", "split-sort"])
def test_ordinary_exported_critics_are_accepted(tmp_path, cls, dynamo):
    torch.manual_seed(0)
    module = cls().eval()
    with torch.no_grad():  # non-trivial running statistics for BatchNorm
        for m in module.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    path = export(module, tmp_path / "critic.onnx", dynamo)
    c = load_critic(path, "cartpole", 0.9)
    assert c.fn.mode.startswith("batched"), c.fn.mode
    x = np.random.default_rng(1).uniform(-0.4, 0.4, size=(2000, 4)).astype(np.float32)
    x[:, 3] *= 5
    tol = 1e-5 if cls is not TableCritic else 1e-7  # float32 kernels differ in the last bits
    np.testing.assert_allclose(c(x), _torch_values(module, x), atol=tol, rtol=0)
    np.testing.assert_allclose(c(x[:50]), _one_at_a_time(c, x[:50]), rtol=1e-6 if cls is not TableCritic else 1e-13,
                               atol=1e-30)
    if cls is not TableCritic:  # float32 matrix kernels round a row in a batch and alone alike, to the bit
        assert c.fn.mode.startswith("batched"), c.fn.mode
    else:  # float64 vectorised kernels may not: then the batch is given up, and rows go one at a time
        assert c.fn.mode.startswith("batched") or "differed from the batch by up to" in c.fn.mode, c.fn.mode
        assert c.fn.facts.rows_proven


def test_legacy_index_assignment_is_refused_with_the_way_out(tmp_path):
    path = export(IndexPut(), tmp_path / "ip.onnx", dynamo=False)
    with pytest.raises(CriticError, match="depend on the batch size") as info:
        load_critic(path, "cartpole", 0.9)
    assert "torch.stack" in str(info.value) and "dynamo=True" in str(info.value)
    c = load_critic(export(IndexPut(), tmp_path / "ip_dynamo.onnx", dynamo=True), "cartpole", 0.9)
    x = STATES.copy()
    np.testing.assert_allclose(c(x), _torch_values(IndexPut(), x), atol=1e-7, rtol=0)


def test_external_data_only_beside_the_model(tmp_path):
    module = NormMLP().eval()
    path = export(module, tmp_path / "ext.onnx", dynamo=True)
    assert (tmp_path / "ext.onnx.data").exists()  # how the dynamo exporter writes weights
    c = load_critic(path, "cartpole", 0.9)
    assert set(c.metadata["external_data_sha256"]) == {"ext.onnx.data"}
    import onnx

    for loc, why in (("/etc/passwd", "beside the model"), ("../ext.onnx.data", "beside the model"),
                     ("missing.data", "not beside")):
        m = onnx.load(str(path), load_external_data=False)
        for t in m.graph.initializer:
            for e in t.external_data:
                if e.key == "location":
                    e.value = loc
        _refused(tmp_path, f"ext_{abs(hash(loc))}", m, why)
    (tmp_path / "link.data").symlink_to(tmp_path / "ext.onnx.data")
    m = onnx.load(str(path), load_external_data=False)
    for t in m.graph.initializer:
        for e in t.external_data:
            if e.key == "location":
                e.value = "link.data"
    _refused(tmp_path, "ext_link", m, "not a regular file")
    m = onnx.load(str(path), load_external_data=False)
    t = next(t for t in m.graph.initializer if len(t.external_data))
    for e in t.external_data:
        if e.key == "length":
            e.value = str(int(e.value) + 4)
    _refused(tmp_path, "ext_len", m, "do not hold")


def test_the_runtime_checks_inferred_shapes(tmp_path, monkeypatch):
    from hjverify.evaluate import onnx_gate

    real = onnx_gate._inferred

    def lying(*a, **k):
        shapes, types = real(*a, **k)
        shapes["h"] = [None, 3]  # as if inference had been wrong about an intermediate
        return shapes, types
    monkeypatch.setattr(onnx_gate, "_inferred", lying)
    nodes = [H("MatMul", ["obs", "w"], ["h"]), H("Relu", ["h"], ["q"])]
    _refused(tmp_path, "lying", onnx_model(nodes, W), "not the (1, 3) inference gives")


def test_critic_results_do_not_depend_on_how_they_are_batched(tmp_path):
    c = _load(tmp_path, "plain", onnx_model([H("MatMul", ["obs", "w"], ["h"]), H("Tanh", ["h"], ["q"])], W))
    assert isinstance(c, Critic) and c.fn.mode.startswith("batched")
    full = c(STATES)
    np.testing.assert_array_equal(full, c(STATES, batch=7))
    np.testing.assert_array_equal(full, _one_at_a_time(c, STATES))


def test_batches_are_cut_to_the_measured_time_per_row(tmp_path, monkeypatch):
    """A graph the cost model under-counts cannot make one long batch: after a small timed probe, batches hold about
    TARGET_BATCH_SECONDS of the measured time per row, so an interrupt lands between them; values are unchanged."""
    c = _load(tmp_path, "plain", onnx_model([H("MatMul", ["obs", "w"], ["q"])], W))
    fn = c.fn
    x = np.repeat(STATES, 4, axis=0)  # 1200 rows
    want = x.astype(np.float64) @ W["w"].astype(np.float64)
    sizes = []
    run = fn._run
    monkeypatch.setattr(fn, "_run", lambda part, opts, *a, **k: (sizes.append(len(part)), run(part, opts, *a, **k))[1])
    fn._row_seconds = None  # nothing measured yet
    got = fn(x)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert sizes[0] == onnx_runtime.PROBE_ROWS and fn._row_seconds is not None
    sizes.clear()
    fn._row_seconds = onnx_runtime.TARGET_BATCH_SECONDS / 100  # as if each row took 10 ms
    np.testing.assert_allclose(fn(x), want, rtol=1e-5, atol=1e-6)
    batches = [n for n in sizes if n > 1]  # (the spot checks evaluate single rows too)
    assert max(batches) <= 100 and sum(batches) >= len(x)


def test_transcendental_operators_cost_more_than_additions(tmp_path):
    """LpPool / Pow do a pow per element: the cost model counts them so (an LpPool that would run for a minute in
    one batch is refused at the row limit instead)."""
    from hjverify.evaluate.onnx_gate import TRANSCENDENTAL_COST

    assert TRANSCENDENTAL_COST["LpPool"] >= 16 and TRANSCENDENTAL_COST["Pow"] >= 16
    big = {"w": W["w"], "wb": np.ones((4, 1 << 16), np.float32), "s3": np.array([-1, 1, 1 << 16], I64)}
    nodes = [H("MatMul", ["obs", "wb"], ["a"]), H("Reshape", ["a", "s3"], ["a3"]),
             H("LpPool", ["a3"], ["r"], kernel_shape=[1024], p=3), H("ReduceSum", ["r"], ["t"], keepdims=0),
             H("MatMul", ["obs", "w"], ["h"]), H("Add", ["h", "t"], ["q"])]
    _refused(tmp_path, "lppool", onnx_model(nodes, big), "operations per input row")

"""Helpers shared by the test modules (import from here, never from another test module)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import strategies as st

from hjverify import Grid, available_systems, get_system
from hjverify.solving.kernels import KERNELS, get_kernel, make_operator
from hjverify.solving.kernels.jax import GatherOperator

#: every registered system (the registry is the list; a new system is tested without an edit here)
SYSTEMS = tuple(available_systems())


def kernels_for(system) -> list[str]:
    """Every registered kernel that accepts ``system``."""
    out = []
    for name in KERNELS:
        try:
            get_kernel(name).check_applicable(system, Grid.for_system(system, 3))
        except ValueError:
            continue
        out.append(name)
    return out


#: (system, kernel) for every kernel that applies to every system
SYSTEM_KERNELS = [(s, k) for s in SYSTEMS for k in kernels_for(get_system(s))]


@st.composite
def problems(draw, systems=SYSTEMS):
    """A random small grid inside the system's domain, a random γ and a random generator."""
    name = draw(st.sampled_from(systems))
    system = get_system(name)
    low, high, _ = system.default_domain()
    d = len(low)
    nmax = 9 if d <= 2 else (6 if d == 3 else 4)
    shape = tuple(draw(st.integers(2, nmax)) for _ in range(d))
    scale = draw(st.floats(0.3, 1.0))  # shrink the box around its centre
    lo = tuple((l + h) / 2 - scale * (h - l) / 2 for l, h in zip(low, high))
    hi = tuple((l + h) / 2 + scale * (h - l) / 2 for l, h in zip(low, high))
    gamma = draw(st.floats(0.05, 0.995))
    seed = draw(st.integers(0, 2**31 - 1))
    return system, Grid(lo, hi, shape), gamma, np.random.default_rng(seed)


def op64(system, grid, gamma, kernel: str = "gather"):
    """The operator of ``kernel`` in float64."""
    with jax.enable_x64(True):
        return make_operator(system, grid, gamma, "float64", kernel)


def apply64(op, v: np.ndarray) -> np.ndarray:
    """``T v`` in float64, natural node order, for a flat or grid-shaped ``v``."""
    with jax.enable_x64(True):
        x = op.to_internal(jnp.asarray(np.asarray(v, np.float64).reshape(-1)))
        return np.asarray(op.to_natural(op.apply(x)))


__all__ = ["GatherOperator", "SYSTEMS", "SYSTEM_KERNELS", "apply64", "kernels_for", "op64", "problems"]


def onnx_model(nodes, inits=(), inputs=None, outputs=None, opset=("", 17), props=None, value_info=()):
    """A hand-built ONNX critic graph: input ``obs`` float32 [n, 4] and output ``q`` float32 [n, 2] unless given;
    ``inits`` are numpy arrays by name (or TensorProtos)."""
    from onnx import TensorProto, helper, numpy_helper

    inputs = inputs or [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 4])]
    outputs = outputs or [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["n", 2])]
    tensors = [numpy_helper.from_array(np.asarray(v), k) if not hasattr(v, "dims") else v
               for k, v in (inits.items() if isinstance(inits, dict) else enumerate(inits))]
    graph = helper.make_graph(nodes, "critic", inputs, outputs, tensors, value_info=list(value_info))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid(*opset)])
    for k, v in (props or {}).items():
        model.metadata_props.add(key=k, value=v)
    return model


def one_line_error(capsys, rc, *words):
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    return err

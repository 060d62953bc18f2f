"""Sweep kernels: the grid operator ``T_γ`` computed fast, several ways (see ``README.md`` in this folder).

* :mod:`.base` — :class:`SweepKernel`, the interface, and the tables every kernel builds from;
* :mod:`.jax` — the JAX kernels (any device, sharding); :mod:`.cpu` — the compiled multi-core CPU kernels;
* :mod:`.structure` — CartPole's separable structure; :mod:`.registry` — kernels by name.
"""

from .base import (
           CHUNK,
           Successors,
           SweepKernel,
           chunk_states,
           node_margin,
           scan_successors,
           strides,
           x64_context,
)
from .registry import (
           CPU_TWINS,
           KERNELS,
           auto_kernel,
           get_kernel,
           kernel_names,
           make_operator,
           register_kernel,
)

__all__ = ["CHUNK", "CPU_TWINS", "KERNELS", "Successors", "SweepKernel", "auto_kernel", "chunk_states", "get_kernel",
           "kernel_names", "make_operator", "node_margin", "register_kernel", "scan_successors", "strides",
           "x64_context"]

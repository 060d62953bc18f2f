"""Array-namespace helpers: one definition of each formula for numpy, JAX and torch."""

from __future__ import annotations

import numpy as np


def namespace(x):
    """Return the array module (numpy, jax.numpy or torch) that owns ``x``."""
    mod = type(x).__module__
    if mod.startswith("jax") or mod.startswith("jaxlib"):
        import jax.numpy as jnp

        return jnp
    if mod.startswith("torch"):
        import torch

        return torch
    return np


def minimum(a, b):
    xp = namespace(a) if not isinstance(a, (int, float)) else namespace(b)
    return xp.minimum(a, b)

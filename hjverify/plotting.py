"""Pictures of solutions: 2-D slices of the safe set {V > 0} (and of several solutions on the same axes)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

# (x-axis, y-axis) of the slice and, for the other axes, the values at which to cut, per system.
SLICES = {
    "cartpole": {"axes": (0, 2), "cuts": {1: (-1.0, 0.0, 1.0), 3: (-1.0, 0.0, 1.0)}},
    "kart": {"axes": (0, 1), "cuts": {2: (4.0, 8.0, 12.0, 16.0)}},
    "double-integrator": {"axes": (0, 1), "cuts": {}},
}


def _slice_spec(sol):
    spec = SLICES.get(sol.system.name)
    if spec is None:  # generic: first two axes, cut the others at their middle node
        d = sol.grid.ndim
        spec = {"axes": (0, 1), "cuts": {k: (float(sol.grid.axes[k][sol.grid.shape[k] // 2]),) for k in range(2, d)}}
    return spec


def slice_values(sol, values: np.ndarray, cut: dict[int, float]) -> np.ndarray:
    """Values on the plane of ``spec['axes']`` with the other axes at ``cut`` (linear interpolation)."""
    from .interpolation import interpolate

    spec = _slice_spec(sol)
    i, j = spec["axes"]
    ax = sol.grid.axes
    X, Y = np.meshgrid(ax[i], ax[j], indexing="ij")
    pts = np.zeros((*X.shape, sol.grid.ndim))
    pts[..., i], pts[..., j] = X, Y
    for k, val in cut.items():
        pts[..., k] = val
    return interpolate(values, sol.grid, pts)


def _label(sol) -> str:
    if sol.gamma < 1:
        return f"V_γ, γ={sol.gamma:g}"
    if sol.status == "horizon":
        return f"V_∞, {sol.iterations}-step"
    return "V_∞ (γ=1)"


def plot_solutions(solutions, out_dir: str | Path, labels=None, extra=None) -> list[Path]:
    """Save one PNG per cut: the zero level sets of every solution (same system and grid axes).

    ``extra`` is an optional list of ``(label, values_on_grid)`` drawn the same way (e.g. a learned critic).
    Returns the paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .artifacts import atomic_path

    base = solutions[0]
    spec = _slice_spec(base)
    i, j = spec["axes"]
    names = base.system.state_names
    units = base.system.state_units
    labels = labels or [_label(s) for s in solutions]
    layers = [(lab, s, s.values) for lab, s in zip(labels, solutions)]
    for lab, vals in extra or []:
        layers.append((lab, base, vals))
    cut_axes = sorted(spec["cuts"])
    combos = list(itertools.product(*[spec["cuts"][k] for k in cut_axes])) or [()]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    paths = []
    g_full = base.margin
    for combo in combos:
        cut = dict(zip(cut_axes, combo))
        fig, ax = plt.subplots(figsize=(5.2, 4.2))
        X, Y = np.meshgrid(base.grid.axes[i], base.grid.axes[j], indexing="ij")
        gs = slice_values(base, g_full, cut)
        ax.contourf(X, Y, gs < 0, levels=[0.5, 1.5], colors=["0.85"])
        handles = []
        for n, (lab, sol, vals) in enumerate(layers):
            vs = slice_values(sol, vals, cut)
            c = colors[n % len(colors)]
            if np.nanmax(vs) > 0 and np.nanmin(vs) < 0:
                ax.contour(X, Y, vs, levels=[0.0], colors=[c], linewidths=1.6)
            handles.append(plt.Line2D([], [], color=c, label=f"{lab}: {np.mean(vs > 0):.0%} safe"))
        handles.append(plt.Rectangle((0, 0), 1, 1, color="0.85", label="failure set g < 0"))
        ax.legend(handles=handles, fontsize=7, loc="upper right")
        ax.set_xlabel(f"{names[i]} [{units[i]}]")
        ax.set_ylabel(f"{names[j]} [{units[j]}]")
        title = ", ".join(f"{names[k]} = {v:g} {units[k]}" for k, v in cut.items()) or "full state space"
        ax.set_title(f"{base.system.name}: zero level sets, {title}", fontsize=9)
        fig.tight_layout()
        stem = "_".join(f"{names[k]}{v:+g}" for k, v in cut.items()) or "plane"
        path = out_dir / f"{base.system.name}_{names[i]}-{names[j]}_{stem}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)
        paths.append(path)
    return paths

"""Pictures of solutions: 2-D slices of the safe set {V > 0} (and of several solutions on the same axes).

The plotted axes and the cuts come from the system (:attr:`hjverify.systems.System.plot`). Figures are built
with matplotlib's object API (``Figure`` + ``FigureCanvasAgg``), so nothing here changes matplotlib's global state.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from .errors import InputError
from .safeio import atomic_path, check_output
from .solving.interpolation import interpolate

_COLORS = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]


_STYLES = ("-", "--", ":", "-.")  #: one line style per layer (with widths falling), so layers that coincide show


def slice_values(sol, values: np.ndarray, cut: dict[int, float]) -> np.ndarray:
    """``values`` on the plane of the system's plotted axes with the other axes at ``cut`` (interpolated)."""
    i, j = sol.system.plot.axes
    ax = sol.grid.axes
    X, Y = np.meshgrid(ax[i], ax[j], indexing="ij")
    pts = np.zeros((*X.shape, sol.grid.ndim))
    pts[..., i], pts[..., j] = X, Y
    for k, val in cut.items():
        pts[..., k] = val
    return interpolate(values, sol.grid, pts)


def label(sol) -> str:
    """Short name of a solution's value for legends: V_γ with its γ, or the undiscounted value (with its horizon)."""
    if sol.gamma < 1:
        return f"V_γ, γ={sol.gamma:g}"
    if sol.status == "horizon":
        return f"V_∞, {sol.iterations}-step"
    return "V_∞ (γ=1)"


def new_figure(figsize):
    """A matplotlib ``Figure`` with an Agg canvas attached (no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: Path, data: dict | None = None) -> Path:
    """Write ``fig`` as a PNG (110 dpi) to ``path``, atomically. ``data`` (what the figure shows: its legend
    and the numbers behind it) is stored as JSON in the PNG's ``Description`` text chunk, so a test or a user can
    read back what was drawn (:func:`figure_data`)."""
    meta = {"Software": "hjverify"}
    if data is not None:
        meta["Description"] = json.dumps(data, default=float)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", metadata=meta)
    return path


def figure_data(path) -> dict:
    """The ``data`` a figure was saved with (:func:`save_png`), read back from the PNG."""
    from PIL import Image

    with Image.open(path) as im:
        return json.loads(im.text.get("Description", "{}"))


def plot_solutions(solutions, out_dir: str | Path, labels=None, extra=None) -> list[Path]:
    """Save one PNG per cut: the zero level sets of every solution (same system and grid axes).

    ``extra`` is an optional list of ``(label, values_on_grid)`` or ``(label, values_on_grid, level)`` drawn the
    same way at its level (default 0; a learned critic at its deployed threshold). A layer without a boundary in
    a slice says so in the legend (all safe / none safe there). Returns the paths written.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    if len({s.system.name for s in solutions}) > 1:
        raise InputError(f"solutions are of different systems ({', '.join(sorted({s.system.name for s in solutions}))})"
                         "; plot them separately", param="solutions")
    if len({s.grid for s in solutions}) > 1:
        raise InputError("solutions are on different grids; plot them separately", param="solutions")
    base = solutions[0]
    spec = base.system.plot
    i, j = spec.axes
    names, units = base.system.state_names, base.system.state_units
    layers = [(lab, s, s.values, 0.0) for lab, s in zip(labels or [label(s) for s in solutions], solutions)]
    layers += [(e[0], base, e[1], float(e[2]) if len(e) > 2 else 0.0) for e in extra or []]
    cut_axes = sorted(spec.cuts)
    out_dir = Path(out_dir)
    check_output(out_dir / "slice.png")  # the folder can be made and written: before any figure is drawn
    g_full = base.margin
    X, Y = np.meshgrid(base.grid.axes[i], base.grid.axes[j], indexing="ij")
    paths = []
    for combo in itertools.product(*[spec.cuts[k] for k in cut_axes]):
        cut = dict(zip(cut_axes, combo))
        fig = new_figure((5.2, 5.2))
        ax = fig.add_subplot()
        ax.contourf(X, Y, slice_values(base, g_full, cut) < 0, levels=[0.5, 1.5], colors=["0.85"])
        handles, legend = [], []
        for n, (lab, sol, vals, level) in enumerate(layers):
            vs = slice_values(sol, vals, cut) - level
            c = _COLORS[n % len(_COLORS)]
            drawn = bool(np.nanmax(vs) > 0 and np.nanmin(vs) < 0)
            style, width = _STYLES[n % len(_STYLES)], max(2.8 - 0.7 * n, 1.0)  # coinciding curves stay visible
            if drawn:
                ax.contour(X, Y, vs, levels=[0.0], colors=[c], linewidths=width, linestyles=style)
            at = f" > {level:g}" if level else ""
            note = "" if drawn else " (no boundary here)"
            text = f"{lab}{at}: {np.mean(vs > 0):.1%} safe{note}"
            handles.append(Line2D([], [], color=c, ls=style, lw=width, label=text))
            legend.append({"label": lab, "level": level, "safe_fraction": float(np.mean(vs > 0)), "drawn": drawn,
                           "text": text})
        handles.append(Rectangle((0, 0), 1, 1, color="0.85", label="failure set g < 0"))
        ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=1,
                  frameon=False)  # below the axes: it never covers a boundary
        ax.set_xlabel(f"{names[i]} [{units[i]}]")
        ax.set_ylabel(f"{names[j]} [{units[j]}]")
        title = ", ".join(f"{names[k]} = {v:g} {units[k]}" for k, v in cut.items()) or "full state space"
        ax.set_title(f"{base.system.name}: zero level sets, {title}", fontsize=9)
        fig.tight_layout()
        stem = "_".join(f"{names[k]}{v:+g}" for k, v in cut.items()) or "plane"
        paths.append(save_png(fig, out_dir / f"{base.system.name}_{names[i]}-{names[j]}_{stem}.png",
                              {"cut": {names[k]: v for k, v in cut.items()}, "legend": legend}))
    return paths

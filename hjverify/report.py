"""Markdown audit reports with figures, rendered from an :class:`~hjverify.audit.AuditReport` alone."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .plotting import new_figure, plot_solutions, save_png


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{100 * x:.2f} %"


def display_path(path) -> str:
    """A path as a report shows it: relative to the working folder when it lies inside it."""
    if path is None:
        return "(computed in memory)"
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return os.path.basename(str(path))


def _confusion(m) -> str:
    c = m["confusion"]
    return (
        "| | critic safe | critic unsafe |\n|---|---|---|\n"
        f"| truly safe | {c['true_safe_critic_safe']} | {c['true_safe_critic_unsafe']} (false unsafe) |\n"
        f"| truly unsafe | {c['true_unsafe_critic_safe']} (false safe) | {c['true_unsafe_critic_unsafe']} |\n"
    )


def _rates(m) -> str:
    t, sa = m.get("tolerant", {}), m.get("state_action", {})
    ve = m["value_error"]
    return (
        "| metric | value |\n|---|---|\n"
        f"| false-safe rate (of truly unsafe) | {_pct(m['false_safe_rate'])} |\n"
        f"| false-unsafe rate (of truly safe) | {_pct(m['false_unsafe_rate'])} |\n"
        f"| false-safe / false-unsafe, share of all states | {_pct(m['false_safe_fraction'])} / "
        f"{_pct(m['false_unsafe_fraction'])} |\n"
        f"| boundary-tolerant false-safe / false-unsafe rate | {_pct(t.get('false_safe_rate'))} / "
        f"{_pct(t.get('false_unsafe_rate'))} |\n"
        f"| state-action false-safe / false-unsafe rate | {_pct(sa.get('false_safe_rate'))} / "
        f"{_pct(sa.get('false_unsafe_rate'))} |\n"
        f"| value error max / mean / 99 % (abs) | {ve['max_abs']:.4g} / {ve['mean_abs']:.4g} / {ve['q99_abs']:.4g} |\n"
    )


def _truth_line(name: str, t: dict) -> str:
    bound = "" if t["gamma"] == 1 else f", error bound {t['error_bound']:.3g}"
    return (f"- {name} truth: `{display_path(t['path'])}`, sha256 `{t['sha256'] or 'n/a'}` ({t['status']}{bound}: "
            f"{t['message']})")


def _contraction(c) -> list[str]:
    return [
        "## Contraction check (grid MDP, known model)",
        "",
        f"- Bellman residual ‖TQ̂ − Q̂‖∞ = {c['bellman_residual']:.4g}",
        f"- implied bound ‖Q̂ − Q*‖∞ ≤ r/(1−γ) = {c['error_bound']:.4g}; measured {c['measured_error']:.4g} "
        f"({'respected' if c['bound_respected'] else 'VIOLATED'})",
        f"- states whose sign the bound certifies: {_pct(c['certified_fraction'])}",
        "",
    ]


def _closed_loop(cl) -> list[str]:
    if not cl:
        return []
    return [
        "## Closed loop (filtered policy in the Gymnasium environment, starts in the undiscounted truth's safe set)",
        "",
        f"- nominal policy: {cl['nominal_policy']}; {cl['episodes']} rollouts of up to {cl['horizon']} steps",
        f"- failures: {cl['failures']} → failure rate {_pct(cl['failure_rate'])}, Clopper–Pearson 95 % "
        f"interval [{_pct(cl['failure_rate_ci95'][0])}, {_pct(cl['failure_rate_ci95'][1])}]",
        f"- shield rate: {_pct(cl['shield_rate'])}",
        f"- scenario bound (β = {cl['scenario']['beta']:g}): ε = {cl['scenario']['epsilon']:.4g} "
        f"({'valid' if cl['scenario']['valid'] else 'not applicable: failures observed'})",
        "",
    ]


def _error_histogram(rep, out_dir: Path) -> Path:
    fig = new_figure((10, 3.6))
    axes = fig.subplots(1, 2)
    discounted, undiscounted = rep.solutions["discounted"], rep.solutions["undiscounted"]
    for a, sol, name in ((axes[0], discounted, f"V_γ (γ={discounted.gamma:g})"), (axes[1], undiscounted, "V_∞")):
        a.hist((rep.critic_values - sol.values).reshape(-1), bins=120, color="tab:blue")
        a.axvline(0, color="k", lw=0.8)
        a.set(xlabel=f"max_a Q̂ − {name}", ylabel="grid nodes", title=f"value error against {name}")
        a.set_yscale("log")
    fig.tight_layout()
    return save_png(fig, out_dir / "error_histogram.png")


def write_audit_report(rep, out_dir, command: str) -> Path:
    """Write ``report.md`` with its figures under ``out_dir``; return the report's path."""
    from .artifacts import atomic_path

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    slices = plot_solutions([rep.solutions["discounted"], rep.solutions["undiscounted"]], out_dir / "slices",
                            extra=[("learned critic", rep.critic_values)])
    _error_histogram(rep, out_dir)
    crit = rep.critic
    shape = rep.truths["discounted"]["grid_shape"]
    lines = [
        f"# Audit of a learned safety critic: {rep.system}, γ = {rep.gamma:g}",
        "",
        f"Command: `{command}`",
        "",
        f"- model: `{display_path(crit['path'])}` ({crit['kind']}), sha256 `{crit['sha256']}`",
        _truth_line("V_γ", rep.truths["discounted"]),
        _truth_line("V_∞", rep.truths["undiscounted"]),
        f"- grid: {'x'.join(map(str, shape))} = {rep.n_states} nodes; safe iff value > 0",
        "",
        "## Against V_γ (the critic's own target)",
        "",
        _confusion(rep.discounted),
        _rates(rep.discounted),
        "## Against V_∞ (the undiscounted value)",
        "",
        _confusion(rep.undiscounted),
        _rates(rep.undiscounted),
        *_contraction(rep.contraction),
        *_closed_loop(rep.closed_loop),
        "## Figures",
        "",
        "![error histogram](error_histogram.png)",
        "",
        *[f"![{p.stem}](slices/{p.name})" for p in slices],
    ]
    path = out_dir / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path

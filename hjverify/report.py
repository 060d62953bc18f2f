"""Markdown audit reports with figures, generated from an :class:`~hjverify.audit.AuditReport`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .artifacts import atomic_path


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{100 * x:.2f} %"


def write_audit_report(rep, critic, sol_gamma, sol_inf, out_dir, command: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .artifacts import file_hash
    from .plotting import plot_solutions

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    grid = sol_gamma.grid
    v_hat = rep.critic_values
    if v_hat is None:
        v_hat = critic(grid.states(np.float64).reshape(-1, grid.ndim)).max(axis=1).reshape(grid.shape)
    slices = plot_solutions([sol_gamma, sol_inf], out_dir / "slices", extra=[("learned critic", v_hat)])

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for a, sol, name in ((ax[0], sol_gamma, f"V_γ (γ={sol_gamma.gamma:g})"), (ax[1], sol_inf, "V_∞")):
        err = (v_hat - sol.values).reshape(-1)
        a.hist(err, bins=120, color="tab:blue")
        a.axvline(0, color="k", lw=0.8)
        a.set(xlabel=f"max_a Q̂ − {name}", ylabel="grid nodes", title=f"value error against {name}")
        a.set_yscale("log")
    fig.tight_layout()
    hist = out_dir / "error_histogram.png"
    with atomic_path(hist) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)

    def conf_table(m):
        c = m["confusion"]
        return (
            "| | critic safe | critic unsafe |\n|---|---|---|\n"
            f"| truly safe | {c['true_safe_critic_safe']} | {c['true_safe_critic_unsafe']} (false unsafe) |\n"
            f"| truly unsafe | {c['true_unsafe_critic_safe']} (false safe) | {c['true_unsafe_critic_unsafe']} |\n"
        )

    def rates(m):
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

    c = rep.contraction
    cl = rep.closed_loop
    sol_paths = [s.extra.get("path", "(computed in memory)") for s in (sol_gamma, sol_inf)]
    sol_hashes = [file_hash(p) if Path(p).exists() else "n/a" for p in sol_paths]
    lines = [
        f"# Audit of a learned safety critic: {rep.system}, γ = {rep.gamma:g}",
        "",
        f"Command: `{command}`",
        "",
        f"- model: `{critic.path}` ({critic.kind}), sha256 `{critic.sha256}`",
        f"- V_γ truth: `{sol_paths[0]}`, sha256 `{sol_hashes[0]}` ({sol_gamma.status}, error bound "
        f"{sol_gamma.error_bound:.3g})",
        f"- V_∞ truth: `{sol_paths[1]}`, sha256 `{sol_hashes[1]}` ({sol_inf.status}: {sol_inf.message})",
        f"- grid: {'x'.join(map(str, grid.shape))} = {rep.n_states} nodes; safe iff value > 0",
        "",
        "## Against V_γ (the critic's own target)",
        "",
        conf_table(rep.discounted),
        rates(rep.discounted),
        "## Against V_∞ (the real safety meaning)",
        "",
        conf_table(rep.undiscounted),
        rates(rep.undiscounted),
        "## Contraction check (grid MDP, known model)",
        "",
        f"- Bellman residual ‖TQ̂ − Q̂‖∞ = {c['bellman_residual']:.4g}",
        f"- implied bound ‖Q̂ − Q*‖∞ ≤ r/(1−γ) = {c['error_bound']:.4g}; measured {c['measured_error']:.4g} "
        f"({'respected' if c['bound_respected'] else 'VIOLATED'})",
        f"- states whose sign the bound certifies: {_pct(c['certified_fraction'])}",
        "",
    ]
    if cl:
        lines += [
            "## Closed loop (filtered policy in the Gymnasium environment, starts in the true safe set)",
            "",
            f"- nominal policy: {cl['nominal_policy']}; {cl['episodes']} rollouts of up to {cl['horizon']} steps",
            f"- failures: {cl['failures']} → failure rate {_pct(cl['failure_rate'])}, Clopper–Pearson 95 % "
            f"interval [{_pct(cl['failure_rate_ci95'][0])}, {_pct(cl['failure_rate_ci95'][1])}]",
            f"- shield rate: {_pct(cl['shield_rate'])}",
            f"- scenario bound (β = {cl['scenario']['beta']:g}): ε = {cl['scenario']['epsilon']:.4g} "
            f"({'valid' if cl['scenario']['valid'] else 'not applicable: failures observed'})",
            "",
        ]
    lines += ["## Figures", "", "![error histogram](error_histogram.png)", ""]
    lines += [f"![{p.stem}](slices/{p.name})" for p in slices]
    path = out_dir / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path

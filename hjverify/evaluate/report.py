"""Markdown audit reports with figures, rendered from an :class:`~hjverify.audit.AuditReport` alone.

The report leads with what is certain (the certified rates and the closed-loop table with its baselines), then the
picture of the critic against certified verdicts, then the grid comparisons and the contraction check. Paths are
shown relative to the working folder; names taken from files are escaped.
"""

from __future__ import annotations

import os
import re
import shlex
import unicodedata
from pathlib import Path

import numpy as np

from ..plotting import new_figure, plot_solutions, save_png
from ..safeio import atomic_path, check_output


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{100 * x:.2f} %"


def _interval(d) -> str:
    return f"[{_pct(d['lower'])}, {_pct(d['upper'])}]"


def _one_line(text) -> str:
    """One line of printable text: every run of whitespace or line breaks (\\r, \\u2028…) one space, control and
    format characters (escape sequences, bidirectional overrides) removed."""
    text = " ".join(str(text).split())
    return "".join(c for c in text if not unicodedata.category(c).startswith("C"))


def escape(text) -> str:
    """Text from a file or a user, safe inside Markdown: one line, no markup characters."""
    return re.sub(r"([\\`*_\[\]|<>#&])", r"\\\1", _one_line(text))


def display_path(path) -> str:
    """A path as a report shows it: relative to the working folder when it lies inside it, else its name."""
    if path is None:
        return "(computed in memory)"
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return os.path.basename(str(path))


def display_command(command: str) -> str:
    """The command line with absolute paths shown as :func:`display_path` shows them."""
    try:
        tokens = shlex.split(command)
    except ValueError:
        return command
    return shlex.join(display_path(t) if os.path.isabs(t) else t for t in tokens)


def code_span(text) -> str:
    """Text from a file or a user as a Markdown code span (shown literally): one line, no backtick to end it."""
    return "`" + _one_line(text).replace("`", "'") + "`"



def _checked_words(checked) -> str:
    """How a certificate read from a file was checked before use (nothing to say for one computed now)."""
    if not checked:
        return " (computed for this audit)"
    parts = [f"{v['n']} {k.replace('_', ' ')}: {v['checked']}" for k, v in checked.items() if v.get("n")]
    return " (read from a file; " + escape("; ".join(parts)) + ")" if parts else " (read from a file)"

def _truth_line(name: str, t: dict) -> str:
    bound = "" if t["gamma"] == 1 else f", error bound {t['error_bound']:.3g}"
    return (f"- {name}: {code_span(display_path(t['path']))}, sha256 {code_span(t['sha256'] or 'n/a')} "
            f"({escape(t['status'])}{bound})")


def _ci(pair) -> str:
    if not pair:
        return "–"
    return f"[{_pct(pair[0])}, {_pct(pair[1])}]"


def _certified(c: dict) -> list[str]:
    h = "forever" if c["horizon"] is None else f"{c['horizon']} steps"
    return [
        f"## Certified rates (against proven verdicts for \"safe for {h}\")",
        "",
        f"{c['n']} states uniform in the sample box and inside the constraint set: {c['safe']} certified safe, "
        f"{c['unsafe']} certified unsafe, {c['undecided']} undecided ({_pct(c['undecided_share'])}). The intervals "
        "run over every possible truth of the undecided states.",
        "",
        "| rate | on the sample | over the sample box (95 %, sampling) |",
        "|---|---|---|",
        f"| false-safe (critic safe, truly unsafe) | {_interval(c['false_safe_rate'])} | "
        f"{_ci(c.get('sampling_ci95', {}).get('false_safe_rate'))} |",
        f"| false-unsafe (critic unsafe, truly safe) | {_interval(c['false_unsafe_rate'])} | "
        f"{_ci(c.get('sampling_ci95', {}).get('false_unsafe_rate'))} |",
        f"| critic calls safe | {_pct(c['critic_safe_share'])} of the states | |",
        "",
        "The last column adds the sampling error: the Clopper–Pearson bounds of the interval's ends, so the rate "
        "over the whole sample box lies within it with 95 % confidence for each end.",
        "",
    ]


def _left_on(fs: dict | None) -> str:
    if not fs or not fs["examined"]:
        return ""
    return f"{fs['trusted']} / {fs['fallback']} / {fs['unattributed']}"


def _closed_loop(cl, fh: dict | None = None) -> list[str]:
    if not cl:
        return []
    lines = [
        f"## Closed loop ({cl['episodes']} episodes per row, up to {cl['horizon']} steps, threshold "
        f"{cl['threshold']:g})",
        "",
        "Same starts and nominal seeds in every row of a block. Zero failures: the bound ln(1/β)/N with "
        f"β = {cl['beta']:g} (and the scenario bound ε). *Certified* counts the starts proven safe for the "
        "episode; the certified shield vouches only for those, so its failures are counted over them (its "
        "pass-through episodes from the other starts are in the last column).",
        "",
        *([f"The filter's horizon: on the exact Q_γ the filter is proven to hold for {fh['horizon']} steps at "
           f"thresholds of at least L(1 − γ^H) = {fh['value']:.4g}, from starts of at least that value (L = "
           f"{fh['margin_max_on_nodes']:.4g}, the largest margin on the grid nodes); a critic's error adds about "
           f"2H times itself (docs/method.md). This critic's threshold is "
           f"{'at or above' if fh['threshold_at_or_above'] else 'below'} it.", ""] if fh else []),
        "*Left on*: for up to 30 failed episodes of a filtered row, the step on which the episode went from a state "
        "certified safe for the episode to one certified unsafe (bisection along the episode) — a trusted step "
        "(the nominal action kept) / a fallback step (overridden, the critic's own best action) / unattributed "
        "(the start not certified safe, or the step's state undecided).",
        "",
        "| starts | nominal | filter | certified | failures | rate [95 % CI] | shield rate | mean length | mean return |"
        " bound if 0 | uncertified starts failed | left on: trusted / fallback / ? |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in cl["rows"]:
        ci = r["failure_rate_ci95"]
        bound = ""
        if "zero_failure_bound" in r:
            eps = r["scenario_epsilon"]
            bound = f"{_pct(r['zero_failure_bound'])} (ε {_pct(eps) if eps < 1 else 'vacuous'})"
        lines.append(f"| {r['starts']} | {r['nominal']} | {r['filter']} | {r.get('certified_starts', '–')} | "
                     f"{r['failures']}/{r['episodes']} | "
                     + (f"{_pct(r['failure_rate'])} [{_pct(ci[0])}, {_pct(ci[1])}] | {_pct(r['shield_rate'])} | "
                        f"{r['mean_length']:.1f} | {r.get('mean_return', float('nan')):.1f} | " if r["episodes"]
                        else "n/a | n/a | n/a | n/a | ")
                     + f"{bound} | {r.get('uncertified_starts_failed', '')} | {_left_on(r.get('failure_steps'))} |")
    return lines + [""]


def _grid(name: str, m: dict) -> list[str]:
    acc = m["grid_accuracy"]
    t, sa, ve = m.get("tolerant", {}), m.get("state_action", {}), m["value_error"]
    return [
        f"### Agreement with {name}",
        "",
        f"On the {m['n_states']} grid nodes inside the constraint set. The grid value itself, against the "
        f"certificate: of its positive states {_pct(acc['positive']['certified_unsafe']['share'])} are certified "
        f"unsafe, of its non-positive states {_pct(acc['nonpositive']['certified_safe']['share'])} certified safe.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| critic safe where the grid value is not (of its non-positive nodes) | {_pct(m['false_safe_rate'])} |",
        f"| critic unsafe where the grid value is positive | {_pct(m['false_unsafe_rate'])} |",
        f"| the same, ignoring nodes next to the grid's boundary | {_pct(t.get('false_safe_rate'))} / "
        f"{_pct(t.get('false_unsafe_rate'))} |",
        f"| state-action disagreement (safe / unsafe) | {_pct(sa.get('false_safe_rate'))} / "
        f"{_pct(sa.get('false_unsafe_rate'))} |",
        f"| value difference max / mean / 99 % (abs) | {ve['max_abs']:.4g} / {ve['mean_abs']:.4g} / "
        f"{ve['q99_abs']:.4g} |",
        "",
    ]


def _contraction(c) -> list[str]:
    return [
        "## Contraction check (grid MDP, known model)",
        "",
        f"- Bellman residual ‖TQ̂ − Q̂‖∞ = {c['bellman_residual']:.4g}",
        f"- implied bound ‖Q̂ − Q*‖∞ ≤ r/(1−γ) = {c['error_bound']:.4g}; measured {c['measured_error']:.4g} "
        f"({'respected' if c['bound_respected'] else 'VIOLATED'})",
        f"- grid nodes whose sign (for the grid MDP) the bound fixes: {_pct(c['grid_mdp_sign_fraction'])}",
        "",
    ]


def _verdict_picture(rep, out_dir: Path) -> Path | None:
    sl = rep.verdict_slice
    if not sl:
        return None
    from matplotlib.lines import Line2D

    system = rep.solutions["discounted"].system
    i, j = sl["axes"]
    n = sl["n"]
    S = sl["states"]
    fig = new_figure((5.6, 5.4))
    ax = fig.add_subplot()
    colors = {1: "tab:green", -1: "tab:red", 0: "0.6"}
    for v, c in colors.items():
        m = sl["verdict"] == v
        ax.scatter(S[m, i], S[m, j], s=14, color=c, marker="s", linewidths=0)
    U, W = S[:, i].reshape(n, n), S[:, j].reshape(n, n)
    crit = sl["critic"].reshape(n, n) - rep.threshold
    crit_drawn = bool(crit.min() < 0 < crit.max())
    if crit_drawn:
        ax.contour(U, W, crit, levels=[0.0], colors=["k"], linewidths=1.8)
    vg = rep.solutions["discounted"].value_at(S).reshape(n, n)
    grid_drawn = bool(np.nanmin(vg) < 0 < np.nanmax(vg))
    if grid_drawn:
        ax.contour(U, W, vg, levels=[0.0], colors=["tab:blue"], linewidths=1.2, linestyles="--")
    crit_safe = float(np.mean(crit > 0))
    crit_label = (f"critic: max Q̂ = threshold {rep.threshold:g} ({crit_safe:.1%} of the slice safe)" if crit_drawn
                  else f"critic: no boundary here, max Q̂ {'>' if crit_safe else '≤'} threshold {rep.threshold:g} "
                       "everywhere")
    names, units = system.state_names, system.state_units
    ax.set(xlabel=f"{names[i]} [{units[i]}]", ylabel=f"{names[j]} [{units[j]}]")
    fixed = ", ".join(f"{names[int(k)]} = {v:g}" for k, v in sl["fixed"].items())
    h = "forever" if sl["horizon"] is None else f"{sl['horizon']} steps"
    ax.set_title(f"critic vs certified verdicts (safe for {h}){', ' + fixed if fixed else ''}", fontsize=8)
    handles = [Line2D([], [], color="k", label=crit_label),
               Line2D([], [], color="tab:blue", ls="--", label="grid V_γ = 0" + ("" if grid_drawn else
                                                                                   " (no boundary here)")),
               Line2D([], [], color="tab:green", marker="s", ls="", label="certified safe"),
               Line2D([], [], color="tab:red", marker="s", ls="", label="certified unsafe"),
               Line2D([], [], color="0.6", marker="s", ls="", label="undecided")]
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2,
              frameon=False)  # below the axes: it never covers a verdict
    fig.tight_layout()
    counts = {name: int(np.sum(sl["verdict"] == v)) for v, name in ((1, "safe"), (-1, "unsafe"), (0, "undecided"))}
    return save_png(fig, out_dir / "critic_vs_certified.png",
                    {"legend": [h.get_label() for h in handles], "threshold": rep.threshold,
                     "critic_safe_fraction": crit_safe, "critic_drawn": crit_drawn, "verdicts": counts})


def _error_histogram(rep, out_dir: Path) -> Path:
    fig = new_figure((10, 3.6))
    axes = fig.subplots(1, 2)
    discounted, undiscounted = rep.solutions["discounted"], rep.solutions["undiscounted"]
    for a, sol, name in ((axes[0], discounted, f"V_γ (γ={discounted.gamma:g})"), (axes[1], undiscounted, "V_∞")):
        inside = (sol.margin >= 0).reshape(-1)
        a.hist((rep.critic_values - sol.values).reshape(-1)[inside], bins=120, color="tab:blue")
        a.axvline(0, color="k", lw=0.8)
        a.set(xlabel=f"max_a Q̂ − {name}", ylabel="grid nodes", title=f"value difference against {name}")
        a.set_yscale("log")
    fig.tight_layout()
    return save_png(fig, out_dir / "error_histogram.png")


def check_report_folder(out_dir) -> None:
    """Every file the report writes can be written (checked before the audit's work; creates nothing)."""
    out_dir = Path(out_dir)
    for name in ("report.md", "critic_vs_certified.png", "error_histogram.png", "slices/slice.png"):
        check_output(out_dir / name, param="report")


def write_audit_report(rep, out_dir, command: str) -> Path:
    """Write ``report.md`` with its figures under ``out_dir``; return the report's path."""
    out_dir = Path(out_dir)
    check_report_folder(out_dir)
    picture = _verdict_picture(rep, out_dir)
    slices = plot_solutions([rep.solutions["discounted"], rep.solutions["undiscounted"]], out_dir / "slices",
                            extra=[("learned critic", rep.critic_values, rep.threshold)])
    _error_histogram(rep, out_dir)
    crit = rep.critic
    shape = rep.truths["discounted"]["grid_shape"]
    cert = rep.certified["certificate"]
    lines = [
        f"# Audit of a learned safety critic: {escape(rep.system)}, γ = {rep.gamma:g}, threshold {rep.threshold:g}",
        "",
        f"Command: {code_span(display_command(command))}",
        "",
        f"- model: {code_span(display_path(crit['path']))} ({escape(crit['kind'])}), sha256 {code_span(crit['sha256'])}",
        *([f"- evaluated {escape(crit['evaluation'])}"] if crit.get("evaluation") else []),
        f"- certificate: {code_span(display_path(cert['path']))}, sha256 {code_span(cert['sha256'] or 'n/a')}"
        + _checked_words(cert.get("checked")),
        _truth_line("V_γ truth (the critic's target)", rep.truths["discounted"]),
        _truth_line("undiscounted (horizon) value", rep.truths["undiscounted"]),
        f"- grid: {'x'.join(map(str, shape))}; the critic calls a state safe iff max_a Q̂ > {rep.threshold:g}",
    ]
    if rep.allow_unconverged:
        lines.append("- **unconverged truths were allowed for this audit**")
    for w in rep.info.get("truth_warnings", []):
        lines.append(f"- note: {escape(w)}")
    if rep.info.get("horizon_note"):
        lines.append(f"- note: {escape(rep.info['horizon_note'])}")
    lines += ["", *_certified(rep.certified), *_closed_loop(rep.closed_loop, rep.info.get("filter_horizon"))]
    if picture:
        lines += [f"![critic against certified verdicts]({picture.name})", ""]
    lines += ["## Grid comparisons", "",
              *_grid("V_γ, the critic's target", rep.grid["discounted"]),
              *_grid("the undiscounted (horizon) value", rep.grid["undiscounted"]),
              *_contraction(rep.contraction),
              "## Figures", "", "![value differences](error_histogram.png)", "",
              *[f"![{p.stem}](slices/{p.name})" for p in slices]]
    path = out_dir / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path

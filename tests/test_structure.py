"""The package's structure: imports point one way, modules stay small, the command line answers at once.

The stages are ranked; a module may import its own stage and the stages below it, never one above, and the import
graph of hjverify's modules (imports inside functions included) has no cycle. Imports of hjverify's own modules
inside functions are kept for start-up time only (a command's heavy modules), and counted.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "hjverify"

#: stage -> rank: an import may only go to an equal or lower rank
RANKS = {
    "errors": 0, "_json": 0, "horizon": 1, "cluster": 1, "stats": 0, "entrypoints": 1, "progress": 0, "cores": 0, "safeio": 1, "options": 1,
    "systems": 2, "solving": 3, "certify": 4, "io": 5, "cache": 6, "plotting": 7, "agent": 8, "evaluate": 9,
    "learning": 10, "bench": 11, "cli": 12, "__main__": 13, "": 14,
}
MAX_LAZY_OWN_IMPORTS = 15
MAX_FUNCTION_LINES, MAX_COMPILED_LINES = 60, 100


def _modules() -> dict[str, Path]:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


MODULES = _modules()


def _targets(module: str, node) -> list[str]:
    """The hjverify modules an import statement depends on (``from pkg import sub`` names ``pkg.sub`` only)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in MODULES]
    is_pkg = MODULES[module].name == "__init__.py"
    base = node.module or ""
    if node.level:
        pkg = module.split(".") if is_pkg else module.split(".")[:-1]
        pkg = pkg[: len(pkg) - node.level + 1]
        base = ".".join(pkg + ([node.module] if node.module else []))
    subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES]
    return subs or ([base] if base in MODULES else [])


def _graph():
    edges, lazy = {m: set() for m in MODULES}, []
    for m, f in MODULES.items():
        tree = ast.parse(f.read_text())
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                targets = _targets(m, node)
                edges[m].update(t for t in targets if t != m)
                if targets and id(node) not in top:
                    lazy.append(f"{m}:{node.lineno}")
    return edges, lazy


def _stage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_imports_point_down_the_stages():
    edges, _ = _graph()
    assert set(_stage(m) for m in MODULES) <= set(RANKS), "a new stage needs a rank here"
    upward = [f"{a} -> {b}" for a, bs in edges.items() for b in bs
              if b != "hjverify" and RANKS[_stage(b)] > RANKS[_stage(a)]]
    assert not upward, "imports that run up the stages: " + ", ".join(sorted(upward))


def test_the_import_graph_has_no_cycle():
    edges, _ = _graph()
    state, cycles = {}, []

    def visit(u, stack):
        state[u] = 1
        stack.append(u)
        for v in edges[u]:
            if state.get(v) == 1:
                cycles.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v, stack)
        stack.pop()
        state[u] = 2

    for m in MODULES:
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles[:3])


def test_own_imports_inside_functions_are_few():
    _, lazy = _graph()
    assert len(lazy) <= MAX_LAZY_OWN_IMPORTS, f"{len(lazy)} imports of hjverify modules inside functions: {lazy}"


def _compiled(node) -> bool:
    for d in node.decorator_list:
        f = d.func if isinstance(d, ast.Call) else d
        if getattr(f, "id", getattr(f, "attr", "")) == "njit":
            return True
    return False


def test_functions_are_short():
    long = []
    for m, f in MODULES.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                limit = MAX_COMPILED_LINES if _compiled(node) else MAX_FUNCTION_LINES
                if n > limit:
                    long.append(f"{m}.{node.name} ({n} lines)")
    assert not long, "functions over the limit: " + ", ".join(long)


def test_the_command_line_modules_are_thin():
    for f in (ROOT / "cli").glob("*.py"):
        assert len(f.read_text().splitlines()) <= 350, f.name


@pytest.mark.parametrize("argv", [["--help"], ["solve", "cartpol"], ["audit", "--help"], ["solve", "cartpole",
                                                                                             "--grid", "x"]])
def test_help_and_usage_errors_import_neither_torch_nor_jax(argv):
    code = ("import sys; from hjverify.cli import main; rc = main(sys.argv[1:]); "
            "print('HEAVY', sorted(m for m in ('torch', 'jax') if m in sys.modules), file=sys.stderr)")
    res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120)
    assert "HEAVY []" in res.stderr, res.stderr[-800:]

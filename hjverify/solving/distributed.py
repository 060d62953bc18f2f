"""Value iteration with the grid's tables sharded over several processes (``jax.distributed``), on CPU.

:func:`initialize` joins this process to a group of ``num_processes`` (one local CPU device each, cross-process
collectives over gloo); :func:`~hjverify.solver.solve` with ``SolverSettings(devices=n, kernel="gather")`` then
places the per-node tables on a mesh of the ``n`` global devices, every process runs the same sweeps, XLA moves
the values the gathers need between processes, and every process returns the whole value array. The sweeps are
the same float operations as on one device, so the values agree with a one-process solve to float rounding.

Worker, one per process (all with the same arguments except ``--process-id``)::

    python -m hjverify.solving.distributed --coordinator HOST:PORT --processes N --process-id I \\
        --system double-integrator --grid 41,41 --gamma 0.9 --out values.npy

Process 0 writes the grid-shaped values (``np.save``) and, next to them, ``values.json`` (iterations, status,
error bound, process and device counts); both are written atomically (a temporary file in the same folder,
renamed). Bad arguments give one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .._json import dumps
from ..errors import HjverifyError, InputError
from ..options import Parser, finite_float, parse_grid
from ..safeio import atomic_path, check_output
from ..systems import get_system
from .grid import Grid
from .solver import SolverSettings, solve

PROG = "python -m hjverify.solving.distributed"


def parse_coordinator(text: str) -> tuple[str, int]:
    """``(host, port)`` of ``"HOST:PORT"`` (an IPv6 host in brackets, ``"[::1]:1234"``)."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise InputError(f"coordinator {text!r} is not HOST:PORT with a port in [1, 65535]", param="coordinator")
    return host, int(port)


def initialize(coordinator: str, num_processes: int, process_id: int, timeout: int = 120) -> None:
    """Join the group of ``num_processes`` processes coordinated at ``coordinator`` (``"HOST:PORT"``; process 0
    serves it there) as process ``process_id``, with one local CPU device and gloo collectives across processes.

    Must run before anything else in the process uses JAX. Blocks until every process has joined, at most
    ``timeout`` seconds. Afterwards ``jax.devices()`` lists the devices of all processes, ordered by process.
    """
    import jax
    from jax._src import xla_bridge

    parse_coordinator(coordinator)
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise InputError(f"num_processes must be an integer >= 1, got {num_processes!r}", param="num_processes")
    if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise InputError(f"process_id must be an integer in [0, {num_processes - 1}], got {process_id!r}",
                         param="process_id")
    if xla_bridge.backends_are_initialized():
        raise InputError("JAX is already initialised in this process; call hjverify.solving.distributed.initialize before "
                         "anything uses JAX")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.config.update("jax_num_cpu_devices", 1)
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
                               cluster_detection_method="deactivate", initialization_timeout=int(timeout))


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="One process of a sharded value iteration (see hjverify.solving.distributed).")
    p.add_argument("--coordinator", required=True, help="HOST:PORT of process 0's coordination service")
    p.add_argument("--processes", required=True, type=_int, help="number of processes in the group")
    p.add_argument("--process-id", required=True, type=_int, help="this process's index, 0 .. processes-1")
    p.add_argument("--system", required=True, help="system name (see hjverify solve --help)")
    p.add_argument("--grid", default=None, help="nodes per axis: N or N1,N2,... (default: the system's grid)")
    p.add_argument("--gamma", type=finite_float, default=0.99, help="discount in (0, 1)")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"), help="type of the sweeps")
    p.add_argument("--timeout", type=_int, default=120, help="seconds to wait for every process to join")
    p.add_argument("--out", required=True, help="values file (.npy), written by process 0")
    return p


def run(args) -> int:
    """Validate everything, join the group, solve, and (process 0) write the values and their summary."""
    parse_coordinator(args.coordinator)
    if args.processes < 1:
        raise InputError(f"--processes must be >= 1, got {args.processes}", param="processes")
    if not 0 <= args.process_id < args.processes:
        raise InputError(f"--process-id must be in [0, {args.processes - 1}], got {args.process_id}",
                         param="process_id")
    if args.timeout < 1:
        raise InputError(f"--timeout must be >= 1 second, got {args.timeout}", param="timeout")
    system = get_system(args.system)
    grid = Grid.for_system(system, parse_grid(args.grid))
    settings = SolverSettings(gamma=args.gamma, dtype=args.dtype, devices=args.processes, kernel="gather")
    out = check_output(args.out)
    summary_path = out.with_suffix(".json")
    if summary_path == out:
        raise InputError(f"--out {args.out!r}: the summary (.json) would replace the values; give a file name "
                         "ending in .npy", param="out")

    # every argument is good: only now wait for the others (a bad one fails here, not after the join)
    initialize(args.coordinator, args.processes, args.process_id, timeout=args.timeout)
    import jax

    if len(jax.devices()) != args.processes:
        raise InputError(f"expected one device per process ({args.processes}), JAX sees {len(jax.devices())}; "
                         "unset --xla_force_host_platform_device_count", param="processes")
    sol = solve(system, grid, settings)
    if jax.process_index() == 0:
        _write(out, summary_path, sol)
    jax.distributed.shutdown()  # waits for every process, so process 0's service outlives the others' use of it
    return 0


def _write(out: Path, summary_path: Path, sol) -> None:
    """The values (``np.save``) and a JSON summary, each written under a temporary name and renamed."""
    import jax

    summary = {**sol.summary(), "processes": jax.process_count(), "devices": len(jax.devices()),
               "values": out.name}
    with atomic_path(summary_path) as tmp:
        tmp.write_text(dumps(summary, indent=1) + "\n")
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        np.save(f, sol.values)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, or a one-line usage error (already printed)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return run(args)
    except HjverifyError as exc:
        flag = "--" + exc.param.replace("_", "-") if exc.param else ""
        where = f" ({flag})" if flag and flag not in str(exc) else ""
        print(f"{PROG}: error: {' '.join(str(exc).split())}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""The sharded value iteration as two processes (``jax.distributed`` on CPU) gives the one-process values."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from hjverify import Grid, SolverSettings, get_system, solve
from hjverify.solving.distributed import main

TIMEOUT = 240  # seconds for the whole two-process solve (a few seconds normally)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker_env(tmp_path) -> dict:
    """CPU only, one device per process (no forced host device count), grids cached under ``tmp_path``."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": " ".join(flags),
            "HJVERIFY_GRIDS": str(tmp_path / "grids")}


def test_two_processes_give_the_one_process_values(tmp_path):
    out = tmp_path / "values.npy"
    coordinator = f"127.0.0.1:{_free_port()}"
    env = _worker_env(tmp_path)
    procs = [
        subprocess.Popen([sys.executable, "-m", "hjverify.solving.distributed", "--coordinator", coordinator,
                          "--processes", "2", "--process-id", str(i), "--system", "double-integrator",
                          "--grid", "41,41", "--gamma", "0.9", "--timeout", "120", "--out", str(out)],
                         env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    results = []
    try:
        for p in procs:
            results.append(p.communicate(timeout=TIMEOUT))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    for i, (p, (_, err)) in enumerate(zip(procs, results)):
        assert p.returncode == 0, f"process {i} exited {p.returncode}:\n{err[-3000:]}"

    values = np.load(out)
    summary = json.loads((tmp_path / "values.json").read_text())
    assert summary["processes"] == 2 and summary["devices"] == 2 and summary["kernel"] == "gather"
    assert not list(tmp_path.glob(".values.*"))  # no temporary file left behind

    system = get_system("double-integrator")
    one = solve(system, Grid.for_system(system, [41, 41]), SolverSettings(gamma=0.9, kernel="gather", devices=1))
    assert values.shape == one.values.shape == (41, 41) and values.dtype == one.values.dtype
    np.testing.assert_allclose(values, one.values, rtol=0, atol=1e-6)
    assert summary["iterations"] == one.iterations
    assert summary["status"] == one.status == "converged"


@pytest.mark.parametrize("change, message", [
    ({"--coordinator": "localhost"}, "not HOST:PORT"),
    ({"--coordinator": "localhost:70000"}, "not HOST:PORT"),
    ({"--process-id": "2"}, "--process-id must be in [0, 1]"),
    ({"--processes": "two"}, "'two' is not an integer"),
    ({"--system": "no-such-system"}, "unknown system"),
    ({"--grid": "41,x"}, "--grid"),
    ({"--gamma": "1.5"}, "gamma must be in (0, 1]"),
])
def test_bad_arguments_are_one_line_errors(change, message, tmp_path, capsys):
    args = {"--coordinator": "127.0.0.1:1", "--processes": "2", "--process-id": "0", "--system": "double-integrator",
            "--grid": "5,5", "--gamma": "0.9", "--out": str(tmp_path / "v.npy"), **change}
    assert main([x for kv in args.items() for x in kv]) == 2  # refused before joining any group
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("python -m hjverify.solving.distributed: error:")
    assert not (tmp_path / "v.npy").exists()

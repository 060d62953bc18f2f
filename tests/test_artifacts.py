import json
import zipfile

import numpy as np
import pytest

from hjverify import Grid, get_system, load_solution, save_solution, solve
from hjverify.errors import ArtifactError
from hjverify.safeio import atomic_path
from hjverify.solving.kernels import auto_kernel


@pytest.fixture(scope="module")
def sol():
    di = get_system("double-integrator")
    return solve(di, Grid.for_system(di, 21), gamma=0.95)


def test_round_trip_and_metadata(sol, tmp_path):
    path = save_solution(sol, tmp_path / "s.npz")
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) >= {"values", "axis_0", "axis_1", "metadata"}
        meta = json.loads(str(z["metadata"]))
        np.testing.assert_array_equal(z["axis_1"], sol.grid.axes[1])
    assert meta["format"] == "hjverify.solution" and meta["format_version"] == 2
    assert meta["system"]["name"] == "double-integrator"
    assert meta["system"]["params"]["tau"] == 0.05
    assert meta["system"]["state_names"] == ["p", "v"]
    assert meta["gamma"] == 0.95 and meta["success"] is True
    assert meta["kernel"] == sol.kernel == auto_kernel(sol.system)  # the kernel that ran (auto's choice)
    assert "numpy" in meta["libraries"] and "jax" in meta["libraries"] and len(meta["sha256"]) == 64
    back = load_solution(path)
    np.testing.assert_array_equal(back.values, sol.values)
    np.testing.assert_array_equal(back.residuals, sol.residuals)
    for key in ("grid", "gamma", "iterations", "status", "message", "kernel", "success", "box_exit_fraction"):
        assert getattr(back, key) == getattr(sol, key), key
    assert back.source == str(path) and back.sha256 == meta["sha256"] == sol.sha256
    assert back.provenance()["sha256"] == meta["sha256"]


def _rewrite(path, out, edit):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["metadata"]))
    edit(meta, arrays)
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize("edit", [
    lambda m, a: m.update(gamma=0.9) or m["settings"].update(gamma=0.9),  # relabel gamma consistently
    lambda m, a: m["system"]["params"].update(tau=0.04),  # change a system parameter
    lambda m, a: m.update(status="converged", success=True, iterations=3),
    lambda m, a: a.update(residuals=a["residuals"][:-1]),
])
def test_edited_metadata_or_arrays_are_refused(sol, tmp_path, edit):
    path = save_solution(sol, tmp_path / "s.npz")
    bad = _rewrite(path, tmp_path / "bad.npz", edit)
    with pytest.raises(ArtifactError, match="sha256"):
        load_solution(bad)


def test_format_1_files_still_load(sol, tmp_path):
    """A file in the layout of format 1 (hash over the values only, a 'convergence' block)."""
    from hjverify.io.artifact import array_hash

    path = save_solution(sol, tmp_path / "s.npz")

    def to_v1(meta, arrays):
        conv = {k: meta.pop(k) for k in ("iterations", "status", "message", "seconds", "box_exit_fraction",
                                          "box_face_fraction")}
        conv["converged"] = meta.pop("success")
        for k in ("kernel", "sha256"):
            meta.pop(k)
        meta.update(format_version=1, convergence=conv, values_sha256=array_hash(arrays["values"]))

    old = load_solution(_rewrite(path, tmp_path / "v1.npz", to_v1))
    np.testing.assert_array_equal(old.values, sol.values)
    assert old.iterations == sol.iterations and old.success and old.kernel is None and old.gamma == sol.gamma


def test_tampered_values_are_refused(sol, tmp_path):
    path = save_solution(sol, tmp_path / "s.npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["values"] = arrays["values"] + 1e-3
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ArtifactError, match="sha256"):
        load_solution(tmp_path / "bad.npz")


def test_wrong_format_and_garbage_are_refused(sol, tmp_path):
    np.savez(tmp_path / "other.npz", metadata=np.array(json.dumps({"format": "x"})), values=np.zeros(3))
    with pytest.raises(ArtifactError, match="format"):
        load_solution(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ArtifactError):
        load_solution(tmp_path / "junk.npz")
    # an object array (pickle) inside is never loaded
    np.savez(tmp_path / "pickled.npz", metadata=np.array([{"a": 1}], dtype=object), values=np.zeros(3))
    with pytest.raises(ArtifactError):
        load_solution(tmp_path / "pickled.npz")


def test_atomic_write_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out.npz"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"partial")
        raise RuntimeError("crash mid-write")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_interrupted_save_keeps_previous_file(sol, tmp_path, monkeypatch):
    path = save_solution(sol, tmp_path / "s.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(KeyboardInterrupt):
        save_solution(sol, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]
    assert zipfile.is_zipfile(path)

"""A certificate read from a file is checked before it is used: a re-hashed file with edited verdicts, a
relabelled horizon or dropped witnesses is refused; what was checked is said."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hjverify import FOREVER, get_system
from hjverify.certify import SAFE, UNSAFE, certify_states, sample_states
from hjverify.cli import main
from hjverify.errors import ArtifactError
from hjverify.io import load_certificate, save_certificate, save_solution
from hjverify.io.artifact import read_artifact, write_artifact
from hjverify.solving import SolverSettings, solve
from hjverify.solving.grid import Grid

DI = get_system("double-integrator")


@pytest.fixture(scope="module")
def di_certs(tmp_path_factory):
    """A finite-horizon and an H = inf certificate of the double integrator, as files."""
    d = tmp_path_factory.mktemp("certs")
    states = sample_states(DI, 300, seed=4)
    finite = save_certificate(certify_states(DI, states, 50), d / "h50.npz")
    forever = save_certificate(certify_states(DI, states, FOREVER), d / "inf.npz")
    return finite, forever


def _edited(path, tmp_path, name, edit):
    """A copy of the certificate at ``path`` with ``edit(meta, arrays)`` applied and a fresh, valid hash."""
    meta, arrays = read_artifact(path, "hjverify.certificate", (2,), "certificate")
    meta, arrays = json.loads(json.dumps(meta)), {k: np.array(v) for k, v in arrays.items()}
    edit(meta, arrays)
    out, _ = write_artifact(tmp_path / f"{name}.npz", meta, arrays)
    return out


def test_genuine_certificates_load_and_say_what_was_checked(di_certs):
    for path in di_certs:
        cert = load_certificate(path)
        assert cert.checked["safe"]["n"] == int(np.sum(cert.verdict == SAFE)) > 50
        assert "replayed" in cert.checked["safe"]["checked"]
        assert cert.checked["unsafe"]["checked"].startswith("trusted")
    cert = load_certificate(di_certs[0], recheck=True)
    assert cert.checked["unsafe"]["checked"] == "re-proven" and cert.checked["unsafe"]["n"] > 20
    # H = inf certificates keep each safe state's prefix into the invariant set
    inf = load_certificate(di_certs[1])
    assert inf.horizon is FOREVER and inf.witness_actions is not None and inf.witness_actions.shape[0] == inf.n


def _flip_all(meta, a):
    v = a["verdict"]
    a["verdict"] = -v
    a["refuted_by"] = np.where(-v == UNSAFE, 3, -1).astype(np.int32)
    a["method"] = np.where(v == 0, -1, 0).astype(np.int8)


def _safe_to_unsafe(meta, a):
    safe = a["verdict"] == SAFE
    a["verdict"][safe] = UNSAFE
    a["refuted_by"][safe] = 3
    a["witness_actions"][safe] = -1


def test_edited_verdicts_are_refused(di_certs, tmp_path):
    finite, forever = di_certs
    for src in di_certs:
        with pytest.raises(ArtifactError, match="'safe' verdicts with"):
            load_certificate(_edited(src, tmp_path, "flipped", _flip_all))
    # safe -> unsafe hides behind the trust in refutations, until they are re-proven
    quiet = _edited(finite, tmp_path, "quiet", _safe_to_unsafe)
    assert load_certificate(quiet).checked["unsafe"]["checked"].startswith("trusted")
    with pytest.raises(ArtifactError, match="could not be re-proven"):
        load_certificate(quiet, recheck=True)

    def start(meta, a):  # "failed at the start" for a state that has not failed
        i = int(np.flatnonzero(a["verdict"] == SAFE)[0])
        a["verdict"][i], a["refuted_by"][i], a["witness_actions"][i] = UNSAFE, 0, -1
    with pytest.raises(ArtifactError, match="at the start"):
        load_certificate(_edited(finite, tmp_path, "start", start))

    def wrong_witness(meta, a):
        i = np.flatnonzero(a["verdict"] == SAFE)
        a["witness_actions"][i] = (a["witness_actions"][i] + 1) % DI.n_actions
    with pytest.raises(ArtifactError, match="do not survive replay"):
        load_certificate(_edited(finite, tmp_path, "wrong", wrong_witness))


def test_a_finite_certificate_relabelled_forever_is_refused(di_certs, tmp_path):
    finite, _ = di_certs
    states = sample_states(DI, 200, seed=9)
    short = save_certificate(certify_states(DI, states, 5), tmp_path / "h5.npz")
    with pytest.raises(ArtifactError, match="invariant set"):  # 5-step witnesses that end outside the set
        load_certificate(_edited(short, tmp_path, "relabel5", lambda m, a: m.update(horizon=None)))
    # where the relabelled witnesses do end in the certified invariant set, the verdicts are true: accepted
    cert = load_certificate(_edited(finite, tmp_path, "relabel", lambda m, a: m.update(horizon=None)))
    safe = cert.verdict == SAFE
    assert safe.any() and not np.any(safe & ~DI.exact_kernel(cert.states))

    def dropped(meta, a):
        meta["horizon"] = None
        del a["witness_actions"]
    with pytest.raises(ArtifactError, match="no prefixes"):
        load_certificate(_edited(finite, tmp_path, "dropped", dropped))

    def longer(meta, a):  # a 50-step certificate claiming 80 steps with its witnesses padded
        meta["horizon"] = 80
        w = a["witness_actions"]
        a["witness_actions"] = np.concatenate([w, np.where(w[:, :30] >= 0, 0, -1)], axis=1).astype(np.int16)
    with pytest.raises(ArtifactError):
        load_certificate(_edited(finite, tmp_path, "longer", longer))


def test_validate_with_a_certificate_says_what_it_trusted(di_certs, tmp_path, capsys):
    finite, _ = di_certs
    sol = solve(DI, Grid.for_system(DI, 41), SolverSettings(gamma=1.0, horizon=50))
    sol_path = save_solution(sol, tmp_path / "di.npz")
    assert main(["validate", str(sol_path), "--certificate", str(finite)]) == 0
    out = capsys.readouterr().out
    assert "checked: safe" in out and "witness replayed" in out and "trusted" in out
    assert main(["validate", str(sol_path), "--certificate", str(finite), "--recheck", "--format", "json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["certificate_checked"]["unsafe"]["checked"] == "re-proven"
    bad = _edited(finite, tmp_path, "bad", _safe_to_unsafe)
    assert main(["validate", str(sol_path), "--certificate", str(bad), "--recheck"]) == 2
    err = capsys.readouterr().err.strip()
    assert "could not be re-proven" in err and len(err.splitlines()) == 1
    assert main(["validate", "--help"]) == 0
    assert "replayed" in capsys.readouterr().out

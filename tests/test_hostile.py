"""Hostile and broken inputs. Each attack is built for real; the tests assert that nothing in the file ran, that no
file outside the output appeared or changed, and that the command line answers with one line and exit status 2
(130 / 143 for Ctrl-C / SIGTERM)."""

import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import torch

from hjverify import Grid, get_system, load_solution, save_solution, solve
from hjverify.agent.checkpoint import load_checkpoint, save_checkpoint
from hjverify.agent.config import TrainConfig
from hjverify.cache import default_solution_path
from hjverify.cli import main
from hjverify.errors import ArtifactError, CheckpointError, InputError
from hjverify.evaluate.critics import CriticError, TrustedCodeWarning, load_critic
from hjverify.io import load_states
from tests.helpers import one_line_error

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning", "ignore::DeprecationWarning")


class _Mkdir:
    """Unpickling this creates the folder ``flag``: proof that a pickle ran."""

    def __init__(self, flag):
        self.flag = str(flag)

    def __reduce__(self):
        return (os.mkdir, (self.flag,))


@pytest.fixture(scope="module")
def sol():
    cp = get_system("cartpole")
    return solve(cp, Grid.for_system(cp, (5, 5, 7, 7)), gamma=0.9, tol=1e-6)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from hjverify.learning.train import train

    res = train("cartpole", TrainConfig(episodes=1, learning_starts=10, batch_size=8, hidden=(8, 8)))
    return save_checkpoint(res.agent, get_system("cartpole"), res.config,
                           tmp_path_factory.mktemp("ck") / "ck.safetensors"), res


# ---------------------------------------------------------------------------------------------------------
# Model files that carry code


def _tampered_pt2(path, flag):
    m = torch.nn.Sequential(torch.nn.Linear(4, 2))
    torch.export.save(torch.export.export(m, (torch.zeros(3, 4),)), path)
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    cfg_name = next(n for n in members if n.endswith("model_weights_config.json"))
    cfg = json.loads(members[cfg_name])
    first = next(iter(cfg["config"]))
    cfg["config"][first]["use_pickle"] = True
    members[cfg_name] = json.dumps(cfg).encode()
    weight = cfg_name.rsplit("/", 1)[0] + "/" + cfg["config"][first]["path_name"]
    members[weight] = pickle.dumps(_Mkdir(flag))
    with zipfile.ZipFile(path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    return path


def test_tampered_pt2_runs_nothing(tmp_path, capsys):
    flag = tmp_path / "pwned"
    pt2 = _tampered_pt2(tmp_path / "critic.pt2", flag)
    with pytest.raises(CriticError, match="carries code"):
        load_critic(pt2, "cartpole", 0.9)
    assert not flag.exists()
    one_line_error(capsys, main(["audit", str(pt2), "--system", "cartpole", "--gamma", "0.9"]), "--trust-model")
    assert not flag.exists()
    # the attack is real: loading the file the way torch does runs the pickle
    try:
        torch.export.load(str(pt2))
    except Exception:
        pass
    if not flag.exists():
        pytest.skip("this torch no longer unpickles use_pickle weights (the refusal above is still checked)")


class FromFileInForward(torch.nn.Module):
    def __init__(self, target: str):
        super().__init__()
        self.target = target
        self.lin = torch.nn.Linear(4, 2)

    def forward(self, x):
        t = torch.from_file(self.target, True, 8)  # shared=True creates the file
        return self.lin(x) + 0.0 * t.sum()


class FromFileInSetstate(torch.nn.Module):
    def __init__(self, target: str):
        super().__init__()
        self.target = target
        self.w = torch.zeros(4, 2)

    def forward(self, x):
        return x @ self.w

    @torch.jit.export
    def __getstate__(self):
        return (self.target, self.w, self.training)

    @torch.jit.export
    def __setstate__(self, state: tuple[str, torch.Tensor, bool]):
        self.target = state[0]
        written = torch.from_file(self.target, True, 8)  # runs inside torch.jit.load
        self.w = state[1] + 0.0 * written.sum()
        self.training = state[2]


HAS_TORCHSCRIPT = hasattr(torch.jit, "save") and hasattr(torch.jit, "script")  # torch 2.16 removed TorchScript


@pytest.mark.skipif(not HAS_TORCHSCRIPT, reason=f"torch {torch.__version__} cannot write TorchScript")
@pytest.mark.parametrize("cls", [FromFileInForward, FromFileInSetstate])
def test_torchscript_touching_files_is_refused_without_trust(tmp_path, capsys, cls):
    target = tmp_path / "written_by_the_model"
    path = tmp_path / "critic.pt"
    torch.jit.save(torch.jit.script(cls(str(target))), path)
    target.unlink(missing_ok=True)  # scripting may have run __setstate__'s pair already
    with pytest.raises(CriticError, match="carries code"):
        load_critic(path, "cartpole", 0.9)
    one_line_error(capsys, main(["audit", str(path), "--system", "cartpole", "--gamma", "0.9"]), "refused")
    assert not target.exists()
    # with --trust-model the user is warned, and the file's code does run: the attack is real
    with pytest.warns(TrustedCodeWarning):
        try:
            load_critic(path, "cartpole", 0.9, trust_model=True)
        except CriticError:  # __setstate__ ran, and then the load failed: the file was written all the same
            assert cls is FromFileInSetstate
    assert target.exists()


def test_a_torchscript_archive_is_refused_and_trusted_says_when_torch_cannot_read_it(tmp_path, capsys, monkeypatch):
    # the layout TorchScript writes (a zip with code/ beside data.pkl), made by hand: no torch needed to make it
    path = tmp_path / "critic.pt"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("critic/code/__torch__.py", "class Critic(Module):\n  pass\n")
        z.writestr("critic/data.pkl", pickle.dumps(_Mkdir(tmp_path / "pwned")))
        z.writestr("critic/version", "3\n")
    with pytest.raises(CriticError, match="torchscript file carries code"):
        load_critic(path, "cartpole", 0.9)
    one_line_error(capsys, main(["audit", str(path), "--system", "cartpole", "--gamma", "0.9"]), "refused")
    monkeypatch.delattr(torch.jit, "load", raising=False)  # what torch >= 2.16 is
    with pytest.raises(CriticError, match=r"no longer reads TorchScript; export the critic to ONNX"):
        load_critic(path, "cartpole", 0.9, trust_model=True)
    rc = main(["audit", str(path), "--system", "cartpole", "--gamma", "0.9", "--trust-model"])
    one_line_error(capsys, rc, "no longer reads TorchScript")
    assert not (tmp_path / "pwned").exists()


# ---------------------------------------------------------------------------------------------------------
# Pickles in every slot


def _legacy_zip_with_pickle(path, flag):
    torch.save({"format": "hjverify.checkpoint", "metadata": "{}", "x": _Mkdir(flag)}, path)
    return path


def test_pickles_in_every_slot_run_nothing(tmp_path, capsys, sol):
    flag = tmp_path / "pwned"
    evil = pickle.dumps(_Mkdir(flag))
    for name in ("m.safetensors", "m.pt", "m.onnx", "m.bin"):
        (tmp_path / name).write_bytes(evil)
        with pytest.raises(CriticError):
            load_critic(tmp_path / name, "cartpole", 0.9)
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / name)
    legacy = _legacy_zip_with_pickle(tmp_path / "legacy.pt", flag)
    with pytest.raises(CriticError, match="nothing in it was run"):
        load_critic(legacy)
    # object arrays (pickles) inside .npz solutions, certificates and .npy states
    np.savez(tmp_path / "s.npz", metadata=np.array(json.dumps({"format": "hjverify.solution"})),
             values=np.array([_Mkdir(flag)], dtype=object))
    with pytest.raises(ArtifactError, match="pickle"):
        load_solution(tmp_path / "s.npz")
    np.save(tmp_path / "states.npy", np.array([_Mkdir(flag)], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickle"):
        load_states(tmp_path / "states.npy")
    sol_path = save_solution(sol, tmp_path / "good.npz")
    for argv in (["audit", str(tmp_path / "m.pt")], ["audit", str(legacy)],
                 ["audit", str(tmp_path / "m.onnx"), "--system", "cartpole", "--gamma", "0.9"],
                 ["validate", str(tmp_path / "s.npz")],
                 ["validate", str(sol_path), "--certificate", str(tmp_path / "s.npz")],
                 ["certify", "cartpole", "--states", str(tmp_path / "states.npy")],
                 ["plot", str(tmp_path / "s.npz")]):
        one_line_error(capsys, main(argv))
    assert not flag.exists()


# ---------------------------------------------------------------------------------------------------------
# Archives and declared sizes


def _npz_with(path, members: dict[str, bytes], compression=zipfile.ZIP_DEFLATED):
    with zipfile.ZipFile(path, "w", compression) as z:
        for n, b in members.items():
            z.writestr(n, b)
    return path


def _npy_bytes(a) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _declare_size(path, member: str, size: int):
    """Rewrite the uncompressed size the archive's central directory declares for ``member`` (what a crafted
    zip bomb lies about), without writing the data."""
    import struct

    raw = bytearray(path.read_bytes())
    name = member.encode()
    at = raw.rfind(b"PK\x01\x02")
    while at >= 0:
        n_len = struct.unpack_from("<H", raw, at + 28)[0]
        if bytes(raw[at + 46:at + 46 + n_len]) == name:
            struct.pack_into("<I", raw, at + 24, size)
            break
        at = raw.rfind(b"PK\x01\x02", 0, at)
    path.write_bytes(bytes(raw))
    return path


def test_zip_bomb_traversal_and_huge_headers_are_refused_before_reading(tmp_path, capsys):
    meta = _npy_bytes(np.array(json.dumps({"format": "hjverify.solution", "format_version": 2})))
    # a member that claims to expand 3 GiB from a few kilobytes: refused by its ratio, before anything is read
    bomb = _declare_size(_npz_with(tmp_path / "bomb.npz", {"metadata.npy": meta,
                                                           "values.npy": _npy_bytes(np.zeros(1 << 16))}),
                         "values.npy", 3 << 30)
    with pytest.raises(ArtifactError, match="zip bomb"):
        load_solution(bomb)
    bomb_pt = _declare_size(_npz_with(tmp_path / "bomb.pt", {"archive/data.pkl": bytes(1 << 16)}),
                            "archive/data.pkl", 3 << 30)
    with pytest.raises(CriticError, match="zip bomb"):
        load_critic(bomb_pt)
    # members that together claim more than the 4 GiB an archive may expand to
    many = _npz_with(tmp_path / "many.npz", {"metadata.npy": meta, **{f"a{i}.npy": _npy_bytes(np.zeros(3))
                                                                       for i in range(20)}})
    for i in range(20):
        _declare_size(many, f"a{i}.npy", 250 << 20)
    with pytest.raises(ArtifactError, match="expands to"):
        load_solution(many)
    # a highly compressible member of modest size is an ordinary array (our own viability kernels are like it)
    ok = _npz_with(tmp_path / "zeros.npz", {"metadata.npy": meta, "values.npy": _npy_bytes(np.zeros(8 << 20))})
    with pytest.raises(ArtifactError, match="sha256"):
        load_solution(ok)  # gets past the archive checks to the (deliberately absent) content hash
    trav = _npz_with(tmp_path / "trav.npz", {"metadata.npy": meta, "../../evil.npy": _npy_bytes(np.zeros(3))})
    with pytest.raises(ArtifactError, match="leaves the archive"):
        load_solution(trav)
    # an .npy header that declares far more data than the file holds
    header = _npy_bytes(np.zeros((2, 4)))
    huge = header.replace(b"(2, 4)", b"(10000000000000, 4)".ljust(len("(2, 4)")))
    if huge == header:  # the header pads to 64 bytes: rebuild it by hand
        import io

        from numpy.lib import format as npy

        buf = io.BytesIO()
        npy.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (10**13, 4)})
        huge = buf.getvalue() + bytes(64)
    (tmp_path / "huge.npy").write_bytes(huge)
    with pytest.raises(InputError, match="more than the file holds"):
        load_states(tmp_path / "huge.npy")
    _npz_with(tmp_path / "huge.npz", {"metadata.npy": meta, "values.npy": huge})
    with pytest.raises(ArtifactError, match="more than the file holds"):
        load_solution(tmp_path / "huge.npz")
    (tmp_path / "trunc.npz").write_bytes(bomb.read_bytes()[:300])
    for f in ("bomb.npz", "trav.npz", "huge.npz", "trunc.npz"):
        one_line_error(capsys, main(["plot", str(tmp_path / f)]))
    one_line_error(capsys, main(["certify", "cartpole", "--states", str(tmp_path / "huge.npy")]), "--states")


@pytest.mark.parametrize("edit", [
    lambda m: [1, 2],
    lambda m: {k: v for k, v in m.items() if k != "grid"},
    lambda m: {**m, "grid": {"low": [0, 0], "high": [1], "shape": [5]}},
    lambda m: {**m, "grid": "5x5"},
    lambda m: {**m, "system": {"name": "cartpole", "params": {"gravity": "strong"}}},
    lambda m: {**m, "system": {"name": "cartpole", "params": {"no_such_parameter": 1.0}}},
    lambda m: {**m, "settings": {**m["settings"], "gamma": 7.0}},
    lambda m: {**m, "settings": None},
    lambda m: {**m, "iterations": "many"},
    lambda m: {**m, "grid": {**m["grid"], "shape": [float(n) + 0.5 for n in m["grid"]["shape"]]}},
    lambda m: {**m, "grid": {**m["grid"], "periodic": [True] * 4}},
])
def test_solution_metadata_with_a_valid_hash_is_still_validated(sol, tmp_path, capsys, edit):
    from hjverify.io.artifact import write_artifact
    from hjverify.io.solution import solution_metadata

    meta = edit(solution_metadata(sol))
    arrays = {"values": np.asarray(sol.values), "residuals": np.asarray(sol.residuals)}
    if isinstance(meta, dict):
        path, _ = write_artifact(tmp_path / "s.npz", meta, arrays)  # the hash matches the edited metadata
    else:
        path = tmp_path / "s.npz"
        np.savez(path, metadata=np.array(json.dumps(meta)), **arrays)
    with pytest.raises(ArtifactError):
        load_solution(path)
    one_line_error(capsys, main(["plot", str(path)]), "s.npz")
    (tmp_path / "plain.npy").write_bytes(_npy_bytes(np.zeros(3)))
    with pytest.raises(ArtifactError):
        load_solution(tmp_path / "plain.npy")


def test_odd_model_files_get_messages_that_say_what_they_are(tmp_path, checkpoint):
    (tmp_path / "empty.safetensors").write_bytes(b"")
    (tmp_path / "text.pt").write_text("just some text, not a model\n")
    (tmp_path / "trunc.safetensors").write_bytes(checkpoint[0].read_bytes()[:200])
    torch.save({"w": torch.zeros(3)}, tmp_path / "z.pt")
    (tmp_path / "trunc.pt").write_bytes((tmp_path / "z.pt").read_bytes()[:100])
    for name, words in (("empty.safetensors", "empty"), ("text.pt", "not an hjverify checkpoint"),
                        ("trunc.safetensors", "safetensors"), ("trunc.pt", "archive")):
        with pytest.raises(CriticError) as info:
            load_critic(tmp_path / name)
        msg = str(info.value)
        assert words in msg and "pickle" not in msg and "weights_only=False" not in msg, msg
    with pytest.raises(CriticError) as info:
        load_critic(_legacy_zip_with_pickle(tmp_path / "evil.pt", tmp_path / "flag"))
    assert "weights_only" not in str(info.value) and len(str(info.value).splitlines()) == 1


def test_sigterm_during_a_save_leaves_no_temporary_file(sol, tmp_path, monkeypatch):
    from hjverify.safeio import Terminated, interrupts_at_safe_points

    path = save_solution(sol, tmp_path / "s.npz")
    before = path.read_bytes()
    real_savez = np.savez_compressed

    def slow_savez(f, **arrays):
        real_savez(f, **arrays)
        os.kill(os.getpid(), signal.SIGTERM)  # arrives while the temporary file is written

    monkeypatch.setattr(np, "savez_compressed", slow_savez)
    with interrupts_at_safe_points(), pytest.raises(Terminated):
        save_solution(sol, path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]


def _rewrite_metadata(src, dst, edit):
    from safetensors import safe_open
    from safetensors.torch import save

    with safe_open(str(src), framework="pt") as f:
        meta = json.loads(f.metadata()["hjverify"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    edit(meta)
    dst.write_bytes(save(tensors, metadata={"hjverify": json.dumps(meta)}))
    return dst


@pytest.mark.parametrize("edit, field", [
    (lambda m: m["architecture"].update(hidden=[20000, 20000]), "architecture.hidden"),
    (lambda m: m["architecture"].update(hidden=[4096] * 8), "parameters"),
    (lambda m: m.pop("threshold"), "threshold"),
    (lambda m: m.update(threshold=None), "threshold"),
    (lambda m: m.update(gamma_safety=1.0), "gamma_safety"),
    (lambda m: m.update(gamma_safety=1.5), "gamma_safety"),
    (lambda m: m.update(system={"name": "kart", "params": {}}), "observation.names"),
    (lambda m: m.update(system="cartpole"), "system"),
    (lambda m: m.update(architecture=None), "architecture"),
    (lambda m: m["architecture"].update(hidden=[16, 16]), "tensor"),  # declared shapes differ from the tensors
    (lambda m: m.update(format_version=9), "format_version"),
])
def test_bad_checkpoint_metadata_is_refused_before_allocating(checkpoint, tmp_path, capsys, monkeypatch, edit,
                                                             field):
    import hjverify.agent.checkpoint as ck

    bad = _rewrite_metadata(checkpoint[0], tmp_path / "bad.safetensors", edit)

    def no_tensors(path):
        raise AssertionError("tensors were read before the metadata was validated")

    monkeypatch.setattr(ck, "_tensors", no_tensors)
    with pytest.raises(CheckpointError, match=field):
        load_checkpoint(bad)
    one_line_error(capsys, main(["audit", str(bad)]), "bad.safetensors")


def test_valid_checkpoint_and_legacy_round_trip(checkpoint, tmp_path):
    path, res = checkpoint
    agent, meta = load_checkpoint(path, "cartpole")
    x = torch.randn(4, 4)
    torch.testing.assert_close(agent.safety(x), res.agent.safety(x))
    # a version-1 archive (torch.save of tensors and JSON) still loads, through weights_only=True
    from hjverify.agent.checkpoint import agent_tensors

    flat = agent_tensors(res.agent)
    state = {p: {k[len(p) + 1:]: v for k, v in flat.items() if k.startswith(p + ".")}
             for p in ("policy", "q1", "q2", "safety")}
    state["log_alpha"] = flat["log_alpha"]
    legacy = {"format": "hjverify.checkpoint", "metadata": json.dumps({**meta, "format_version": 1}), "state": state}
    torch.save(legacy, tmp_path / "v1.pt")
    agent1, _ = load_checkpoint(tmp_path / "v1.pt")
    torch.testing.assert_close(agent1.safety(x), res.agent.safety(x))


# ---------------------------------------------------------------------------------------------------------
# ONNX graphs that are not plain feed-forward data


def _onnx(nodes, inits=(), inputs=None, outputs=None, opset=("", 17), props=None):
    from onnx import TensorProto, helper

    inputs = inputs or [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 4])]
    outputs = outputs or [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["n", 2])]
    graph = helper.make_graph(nodes, "critic", inputs, outputs, list(inits))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid(*opset)])
    for k, v in (props or {}).items():
        model.metadata_props.add(key=k, value=v)
    return model


def test_onnx_graphs_outside_the_safe_subset_are_refused(tmp_path):
    """(Sizes, batch dependence, randomness, types and time: tests/test_onnx_gate.py.)"""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.ones((4, 2), np.float32), "w")
    good = _onnx([helper.make_node("MatMul", ["obs", "w"], ["q"])], [w])
    onnx.save(good, tmp_path / "good.onnx")
    c = load_critic(tmp_path / "good.onnx", "cartpole", 0.9)
    np.testing.assert_allclose(c(np.ones((3, 4))), 4.0)
    cases = {
        "custom": (_onnx([helper.make_node("Evil", ["obs"], ["q"], domain="com.evil")], [],
                         opset=("com.evil", 1)), "custom"),
        "twoinputs": (_onnx([helper.make_node("Add", ["obs", "b"], ["q"])], [],
                            inputs=[helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 4]),
                                    helper.make_tensor_value_info("b", TensorProto.FLOAT, ["n", 4])]), "inputs"),
        "wrongdim": (_onnx([helper.make_node("Identity", ["obs"], ["q"])],
                           inputs=[helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 3])]), "[N, 4]"),
    }
    ext = numpy_helper.from_array(np.ones((4, 2), np.float32), "w")
    ext.data_location = TensorProto.EXTERNAL
    ext.ClearField("raw_data")
    ext.external_data.add(key="location", value="/etc/passwd")
    cases["external"] = (_onnx([helper.make_node("MatMul", ["obs", "w"], ["q"])], [ext]), "beside the model")
    for name, (model, why) in cases.items():
        p = tmp_path / f"{name}.onnx"
        onnx.save(model, p)
        with pytest.raises(CriticError, match="refused") as info:
            load_critic(p, "cartpole", 0.9)
        assert why in str(info.value), (name, str(info.value))
    (tmp_path / "text.onnx").write_text("hello")
    with pytest.raises(CriticError, match="not a readable ONNX model"):
        load_critic(tmp_path / "text.onnx", "cartpole", 0.9)


# ---------------------------------------------------------------------------------------------------------
# Where hjverify writes


def test_device_fifo_and_directory_targets_are_refused(tmp_path, capsys):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for target in (os.devnull, str(fifo), str(tmp_path)):
        one_line_error(capsys, main(["solve", "double-integrator", "--grid", "5", "--out", target]), "--out")
        one_line_error(capsys, main(["certify", "double-integrator", "--samples", "3", "--out", target]), "--out")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and stat.S_ISCHR(os.stat(os.devnull).st_mode)
    # reading a FIFO or a device is refused up front (reading them would block or never end)
    for model in (str(fifo), "/dev/zero", str(tmp_path)):
        one_line_error(capsys, main(["audit", model, "--system", "cartpole", "--gamma", "0.9"]), "regular file")
    # an unusable report folder is found before the audit's work, not after
    (tmp_path / "afile").write_text("x")
    ck = tmp_path / "c.onnx"
    import onnx
    from onnx import helper, numpy_helper

    onnx.save(_onnx([helper.make_node("MatMul", ["obs", "w"], ["q"])],
                    [numpy_helper.from_array(np.ones((4, 2), np.float32), "w")]), ck)
    t0 = time.perf_counter()
    one_line_error(capsys, main(["audit", str(ck), "--system", "cartpole", "--gamma", "0.9", "--report",
                                 str(tmp_path / "afile" / "rep")]), "--report")
    assert time.perf_counter() - t0 < 10.0 and not (tmp_path / "grids").exists()


def test_refused_work_creates_no_folders(tmp_path, capsys):
    out = tmp_path / "new" / "sub" / "x.npz"
    one_line_error(capsys, main(["solve", "cartpole", "--grid", "2000", "--out", str(out)]), "GiB")
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_follow_the_umask(sol, tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        path = save_solution(sol, tmp_path / "s.npz")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(path).st_mode) == mode


def test_full_disk_loses_nothing(sol, tmp_path, monkeypatch, capsys):
    import errno

    path = save_solution(sol, tmp_path / "s.npz")
    before = path.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(InputError, match="No space left"):
        save_solution(sol, path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]


def test_default_names_encode_gamma_without_collisions():
    names = {default_solution_path("cartpole", g, (3, 3), root="g").name
             for g in (1.0, 0.9999999, 0.99999999, 0.99, 0.9, 0.999)}
    assert len(names) == 6
    assert default_solution_path("cartpole", 0.99, (3, 3), root="g").name == "cartpole_gamma0.99_3x3.npz"


# ---------------------------------------------------------------------------------------------------------
# Values where they enter


def test_bad_values_are_refused_where_they_enter(capsys, checkpoint):
    for argv, words in ((["train", "cartpole", "--seed", "-1"], "--seed"),
                        (["train", "cartpole", "--seed", str(2**40)], "--seed"),
                        (["train", "cartpole", "--threshold", "nan"], "--threshold"),
                        (["train", "cartpole", "--gamma-safety", "1.0"], "gamma_safety"),
                        (["train", "cartpole", "--hidden", "20000,20000"], "hidden"),
                        (["solve", "cartpole", "--gamma", "nan"], "--gamma"),
                        (["solve", "cartpole", "--gamma", "inf"], "--gamma"),
                        (["audit", str(checkpoint[0]), "--gamma", "nan"], "--gamma"),
                        (["audit", str(checkpoint[0]), "--gamma", "0.5"], "gamma"),
                        (["audit", str(checkpoint[0]), "--threshold", "inf"], "--threshold"),
                        (["certify", "cartpole", "--samples", "3", "--seed", "-5"], "--seed"),
                        (["solve", "cartpole", "--no-such-option"], "unrecognized")):
        one_line_error(capsys, main(argv), words)
    for kw in (dict(seed=-1), dict(seed=2**32), dict(seed=1.5), dict(threshold=float("nan")), dict(lr=0.0)):
        with pytest.raises(InputError):
            TrainConfig(**kw)


# ---------------------------------------------------------------------------------------------------------
# Signals during a solve


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signals_stop_a_solve_and_keep_the_previous_output(tmp_path, sig, code):
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous output")
    env = {**os.environ, "HJVERIFY_GRIDS": str(tmp_path / "grids"), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-m", "hjverify", "solve", "cartpole", "--grid", "41",  # minutes
                             "--gamma", "0.9999", "--tol", "1e-10", "--dtype", "float64",
                             "--max-iterations", "1000000", "--out", str(out), "--force"], env=env,
                            stderr=subprocess.PIPE,
                            text=True)
    try:
        time.sleep(8.0)  # past the imports, inside the sweeps
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        proc.kill()
    err = proc.stderr.read().strip()
    proc.stderr.close()
    assert rc == code, err
    assert "no partial output" in err.splitlines()[-1]
    assert out.read_bytes() == b"previous output"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "grids") == ["out.npz"]


def test_sigterm_stops_a_long_certification_within_seconds(tmp_path):
    env = {**os.environ, "HJVERIFY_GRIDS": str(tmp_path / "grids"), "JAX_PLATFORMS": "cpu"}
    out = tmp_path / "cert.npz"
    proc = subprocess.Popen([sys.executable, "-m", "hjverify", "certify", "cartpole", "--samples", "3000",
                             "--horizon", "inf", "--beam", "8192", "--adaptive-runs", "20000", "--out", str(out)],
                            env=env, stderr=subprocess.PIPE, text=True)  # many minutes of work
    try:
        time.sleep(10.0)  # past the imports, inside the proof or the stages
        assert proc.poll() is None, proc.stderr.read()
        t0 = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        waited = time.perf_counter() - t0
    finally:
        proc.kill()
    err = proc.stderr.read().strip()
    proc.stderr.close()
    assert rc == 143 and "no partial output" in err.splitlines()[-1], err
    assert waited < 10 and not out.exists()


# ---------------------------------------------------------------------------------------------------------
# Second round: more hostile inputs (sizes that escape the checks, layouts, encodings, consistency)


def _legacy_big_pickle(path, n):
    torch.save({"a": 1}, tmp := path.with_suffix(".base"))
    with zipfile.ZipFile(tmp) as zin, zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith("data.pkl"):
                data = b"\x80\x02" + b"}" * n + b"."  # an unpickler memory bomb: ~100 bytes of memory per byte
            zout.writestr(info.filename, data)
    return path


def test_safetensors_layout_json_and_pickle_size_are_checked(checkpoint, tmp_path, capsys):
    import struct

    raw = checkpoint[0].read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header, data = json.loads(raw[8:8 + n]), raw[8 + n:]

    def write(name, text):
        b = text.encode()
        (tmp_path / name).write_bytes(struct.pack("<Q", len(b)) + b + data)
        return tmp_path / name

    bad = {}
    h = json.loads(json.dumps(header))
    h["log_alpha"]["data_offsets"] = [0, 10**9]
    bad["oob"] = json.dumps(h)
    h = json.loads(json.dumps(header))
    h["log_alpha"]["dtype"] = "float32"
    bad["dtype"] = json.dumps(h)
    h = json.loads(json.dumps(header))
    h["__metadata__"]["x"] = 5
    bad["meta"] = json.dumps(h).replace('"x": "5"', '"x": 5')
    meta = json.loads(header["__metadata__"]["hjverify"])
    h = json.loads(json.dumps(header))
    h["__metadata__"]["hjverify"] = json.dumps({**meta, "threshold": 0}).replace('"threshold": 0', '"threshold": 1' + "0" * 400)
    bad["hugeint"] = json.dumps(h)
    h = json.loads(json.dumps(header))
    h["__metadata__"]["hjverify"] = '{"a":' + "[" * 100000 + "]" * 100000 + "}"
    bad["deep"] = json.dumps(h)
    for name, text in bad.items():
        path = write(f"{name}.safetensors", text)
        with pytest.raises(CheckpointError):
            load_checkpoint(path)
        one_line_error(capsys, main(["audit", str(path)]))
    bomb = _legacy_big_pickle(tmp_path / "pkl.pt", 3 << 20)
    with pytest.raises(CriticError, match="small data.pkl"):
        load_critic(bomb)


def test_zip_members_encrypted_or_oddly_compressed_are_refused(sol, tmp_path, capsys):
    import struct

    good = save_solution(sol, tmp_path / "s.npz").read_bytes()
    for name, sig, off, val in (("enc", b"PK\x01\x02", 8, 1), ("method", b"PK\x01\x02", 10, 99)):
        b = bytearray(good)
        i = 0
        while (i := b.find(sig, i)) >= 0:
            struct.pack_into("<H", b, i + off, val)
            i += 4
        (tmp_path / f"{name}.npz").write_bytes(bytes(b))
        with pytest.raises(ArtifactError):
            load_solution(tmp_path / f"{name}.npz")
        one_line_error(capsys, main(["plot", str(tmp_path / f"{name}.npz")]))


def test_solutions_and_certificates_must_agree_with_their_system(sol, tmp_path, capsys):
    from hjverify.certify import certify_states
    from hjverify.io import save_certificate
    from hjverify.io.artifact import write_artifact
    from hjverify.io.solution import solution_metadata

    meta = solution_metadata(sol)
    arrays = {"values": np.asarray(sol.values), "residuals": np.asarray(sol.residuals)}
    one_d = {**meta, "grid": {**meta["grid"], "low": meta["grid"]["low"][:1], "high": meta["grid"]["high"][:1],
                               "shape": [int(np.prod(sol.grid.shape))]}}
    cases = {"ndim": (one_d, {"values": arrays["values"].ravel(), "residuals": arrays["residuals"]}),
             "nan": (meta, {**arrays, "values": np.full_like(arrays["values"], np.nan)}),
             "extra": (meta, {**arrays, "junk": np.zeros(3)})}
    for name, (m, a) in cases.items():
        path, _ = write_artifact(tmp_path / f"{name}.npz", m, a)
        with pytest.raises(ArtifactError):
            load_solution(path)
        one_line_error(capsys, main(["plot", str(path)]))
    di = get_system("double-integrator")
    cert = certify_states(di, np.array([[0.0, 0.0], [0.9, 1.9], [0.1, -0.2]]), 5)
    good = save_certificate(cert, tmp_path / "c.npz")
    from hjverify.io import load_certificate
    from hjverify.io.artifact import read_artifact

    meta_c, arr_c = read_artifact(good, "hjverify.certificate", (2,), "certificate")
    # an undecided state (method -1, no witness, not refuted) is a valid certificate entry
    und = dict(arr_c)
    und["verdict"], und["method"], und["refuted_by"] = (und["verdict"].copy(), und["method"].copy(),
                                                         und["refuted_by"].copy())
    und["verdict"][0], und["method"][0], und["refuted_by"][0] = 0, -1, -1
    und["witness_actions"] = und["witness_actions"].copy()
    und["witness_actions"][0] = -1
    path, _ = write_artifact(tmp_path / "c_und.npz", meta_c, und)
    assert load_certificate(path).verdict[0] == 0
    for name, edit in (("verdict7", lambda m, a: a.update(verdict=np.full(3, 7, np.int8))),
                       ("nomethod", lambda m, a: a.update(method=np.full(3, -1, np.int8))),
                       ("short", lambda m, a: a.update(verdict=a["verdict"][:2])),
                       ("horizon", lambda m, a: m.update(horizon=-3)),
                       ("states", lambda m, a: a.update(states=np.zeros((3, 1))))):
        m, a = json.loads(json.dumps(meta_c)), dict(arr_c)
        edit(m, a)
        path, _ = write_artifact(tmp_path / f"c_{name}.npz", m, a)
        with pytest.raises(ArtifactError, match="certificate"):
            load_certificate(path)


def test_report_and_log_targets_are_checked_before_the_work(tmp_path, capsys):
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "slices").write_text("a file where a folder goes")
    import onnx
    from onnx import helper, numpy_helper

    ck = tmp_path / "c.onnx"
    onnx.save(_onnx([helper.make_node("MatMul", ["obs", "w"], ["q"])],
                    [numpy_helper.from_array(np.ones((4, 2), np.float32), "w")]), ck)
    one_line_error(capsys, main(["audit", str(ck), "--system", "cartpole", "--gamma", "0.9", "--report",
                                 str(tmp_path / "rep")]), "slices")
    assert sorted(p.name for p in (tmp_path / "rep").iterdir()) == ["slices"]
    (tmp_path / "tr").mkdir()
    (tmp_path / "tr" / "ck.jsonl").mkdir()
    one_line_error(capsys, main(["train", "cartpole", "--recipe", "paper", "--episodes", "1", "--out",
                                 str(tmp_path / "tr" / "ck.safetensors")]), "directory")
    assert not (tmp_path / "tr" / "ck.safetensors").exists()


def _solution_bytes(sol, tmp_path, **arrays):
    from hjverify.io.artifact import write_artifact
    from hjverify.io.solution import solution_metadata

    base = {"values": np.asarray(sol.values), "residuals": np.asarray(sol.residuals)}
    path, _ = write_artifact(tmp_path / "s.npz", solution_metadata(sol), {**base, **arrays})
    return path


def test_damaged_archives_and_odd_arrays_get_one_line_errors(sol, tmp_path, capsys):
    """Archives that make zipfile or numpy raise something other than BadZipFile (a version field from the
    future, a local header running off the end, an unterminated .npy header), values in another byte order or
    precision (hash recomputed), and extra axis arrays: refused with one line, as a solution and as a critic."""
    import struct

    ok = save_solution(sol, tmp_path / "ok.npz").read_bytes()
    bad = {}
    b = bytearray(ok)
    struct.pack_into("<H", b, b.find(b"PK\x01\x02") + 6, 100)
    bad["version.npz"] = bytes(b)
    b = bytearray(ok)
    b[29] = 0xFF
    bad["eof.npz"] = bytes(b)
    hdr = b"{'descr': '<f8', 'fortran_order': False, 'shape': (2,), 'x': (".ljust(117) + b"\n"
    member = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr + b"\0" * 16
    with zipfile.ZipFile(tmp_path / "ok.npz") as src, zipfile.ZipFile(tmp_path / "token.npz", "w") as z:
        for n in src.namelist():
            z.writestr(n, member if n == "residuals.npy" else src.read(n))
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
    paths = [tmp_path / n for n in (*bad, "token.npz")]
    for dtype in (">f8", np.float16):
        p = _solution_bytes(sol, tmp_path, values=np.asarray(sol.values).astype(dtype))
        paths.append(p.rename(tmp_path / f"dtype{len(paths)}.npz"))
    p = _solution_bytes(sol, tmp_path, axis_7=np.zeros(3))
    paths.append(p.rename(tmp_path / "axes.npz"))
    for path in paths:
        with pytest.raises(InputError):
            load_solution(path)
        with pytest.raises(InputError):
            load_critic(path)
        one_line_error(capsys, main(["audit", str(path), "--samples", "10", "--rollouts", "0"]), path.name)


def test_a_solution_of_other_physics_is_a_critic_only_with_those_parameters(tmp_path):
    """A grid solution records its physics: refused as a critic for the defaults, read with the same parameters."""
    heavy = get_system("cartpole", {"gravity": 19.6})
    path = save_solution(solve(heavy, Grid.for_system(heavy, (5, 5, 7, 7)), gamma=0.9, tol=1e-6), tmp_path / "h.npz")
    with pytest.raises(CriticError, match="other parameters of cartpole than the defaults"):
        load_critic(path)
    assert load_critic(path, params={"gravity": 19.6}).system.params.gravity == 19.6


@pytest.mark.slow
def test_certifying_a_cartpole_the_ellipsoid_does_not_fit_is_an_input_error():
    """The shipped invariant ellipsoid's proof fails for doubled gravity (a minute or more): a one-line
    InputError, not a traceback."""
    from hjverify.certify import certify_states

    with pytest.raises(InputError, match="cannot be certified") as exc:
        certify_states(get_system("cartpole", {"gravity": 19.6}), np.zeros((2, 4)), 20)
    assert "\n" not in str(exc.value)

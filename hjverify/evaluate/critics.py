"""Loading critics to audit. A model file someone hands you is untrusted: none of these paths runs its code.

A critic, for the audit, is a function from a float32 array ``[N, state_dim]`` (the system's raw observation order)
to safety Q-values ``[N, n_actions]``; a state is judged safe iff ``max_a Q(s, a) > threshold``.

* **hjverify checkpoints** (``.safetensors``, or legacy ``.pt``): weights and JSON metadata, validated field by field
  before anything is allocated (:mod:`hjverify.learning.checkpoint`); nothing is unpickled.
* **ONNX** (``.onnx``) — the format for critics from elsewhere (``torch.onnx.export`` writes it). The graph is
  checked before it is handed to onnxruntime: no external data, only the standard ONNX operator set (no custom
  domains, no functions), one float32 input ``[N, state_dim]`` and one output, bounded sizes. A standard-operator
  graph is data: onnxruntime evaluates it without running code from the file. Metadata properties
  ``hjverify.system``, ``hjverify.gamma`` and ``hjverify.threshold`` (written by ``hjverify export``) describe it.
* **Grid solutions** (``.npz`` from ``hjverify solve``): the grid's own interpolated ``Q_γ`` as a reference critic
  (γ < 1), read as the solution format is (checked and hashed, ``allow_pickle=False``).
* **TorchScript and torch.export programs** (``.pt``, ``.pt2``) carry code: loading them can run it (TorchScript
  can open files; a ``.pt2`` can unpickle objects). They are refused unless the caller says ``trust_model=True``
  (``--trust-model``), and then a warning says that the file's code will run. TorchScript needs a torch that
  still reads it (before 2.16); with a newer one a trusted TorchScript file is a one-line error.
"""

from __future__ import annotations

import json
import math
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..agent.checkpoint import load_checkpoint
from ..errors import ArtifactError, CheckpointError, CriticError, InputError
from ..io.artifact import file_hash
from ..io.solution import load_solution
from ..safeio import check_interrupt, regular_file
from ..solving.interpolation import interpolate
from ..systems import get_system
from .onnx_gate import MAX_ONNX_BYTES, check_graph, embed_external_data
from .onnx_runtime import OnnxFunction

MAX_MODEL_BYTES = 256 << 20


class TrustedCodeWarning(UserWarning):
    """A model file's code is about to run, because the caller trusted it."""


@dataclass
class Critic:
    fn: object  #: callable float32 numpy [N, d] -> [N, A] (numpy or torch)
    kind: str  #: "hjverify-checkpoint", "onnx", "torchscript", "torch-export", "grid", ...
    system_name: str
    gamma: float
    path: str
    sha256: str
    n_actions: int
    agent: object | None = None  #: the trained agent (checkpoints only): its policy is the nominal policy
    threshold: float = 0.0
    metadata: dict = field(default_factory=dict)
    torch_input: bool = True  #: fn takes a torch tensor (else a numpy array)
    batch: int = 65536  #: states per evaluation call
    system_obj: object | None = field(default=None, repr=False)  #: the system (built from the metadata if None)
    params_given: bool = False  #: the system's parameters were passed explicitly (``load_critic(params=...)``)

    @property
    def system(self):
        """The system the critic is for, with the parameters its file records (defaults if it records none)."""
        if self.system_obj is None:
            desc = self.metadata.get("system")
            params = desc.get("params") if isinstance(desc, dict) else None
            self.system_obj = get_system(self.system_name, params or None)
        return self.system_obj

    def provenance(self) -> dict:
        """What a report cites about the critic."""
        out = {"kind": self.kind, "path": self.path, "sha256": self.sha256, "system": self.system_name,
               "gamma": self.gamma, "threshold": self.threshold,
               "training_summary": self.metadata.get("training_summary")}
        if getattr(self.fn, "mode", None):
            out["evaluation"] = self.fn.mode  # an ONNX critic: batched where proven, else one row at a time
        return out

    def __call__(self, states: np.ndarray, batch: int | None = None) -> np.ndarray:
        batch = batch or self.batch
        x = np.asarray(states, dtype=np.float32)
        outs = []
        for i in range(0, len(x), batch):
            check_interrupt()  # a slow critic can still be stopped between batches
            try:
                outs.append(self._eval(x[i : i + batch]))
            except CriticError:
                raise
            except Exception as exc:  # whatever the model's runtime raises
                msg = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]
                raise CriticError(f"{self.path}: the critic failed on a batch of {len(x[i:i + batch])} states "
                                  f"({msg})") from None
        outs = outs or [np.zeros((0, self.n_actions))]
        q = np.concatenate(outs)
        if q.ndim != 2 or q.shape != (len(x), self.n_actions):
            raise CriticError(f"{self.path}: critic returned shape {tuple(q.shape)} for input {tuple(x.shape)}; "
                              f"expected [N, {self.n_actions}] safety Q-values")
        if not np.all(np.isfinite(q)):
            bad = int(np.sum(~np.isfinite(q).all(axis=1)))
            raise CriticError(f"{self.path}: critic returned NaN or infinite values for {bad} of {len(x)} states")
        return q.astype(np.float64)

    def _eval(self, x: np.ndarray) -> np.ndarray:
        if not self.torch_input:
            return np.asarray(self.fn(np.ascontiguousarray(x)), dtype=np.float64)
        import torch

        with torch.no_grad():
            out = self.fn(torch.from_numpy(np.ascontiguousarray(x)))
        if isinstance(out, (tuple, list)) or not hasattr(out, "detach"):
            raise CriticError(f"{self.path}: critic returned a {type(out).__name__}, expected one tensor")
        return np.asarray(out.detach().cpu().numpy(), dtype=np.float64)


def _kind(path: Path) -> str:
    """What the file is, from its bytes and name (never from unpickling)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(9)
    if head[:4] == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, RuntimeError):
            return "broken-zip"
        if "metadata.npy" in names:
            return "grid-solution"  # an hjverify artifact (.npz): read as a solution, the grid's own critic
        if any("/code/" in n for n in names):
            return "torchscript"
        if any(n.endswith("/archive_format") or "/models/" in n for n in names):
            return "torch-export"
        return "torch-save"
    if len(head) == 9 and 2 <= int.from_bytes(head[:8], "little") <= size - 8 and head[8:9] == b"{":
        return "safetensors"
    if path.suffix == ".onnx":
        return "onnx"
    if head[:1] == b"\x80":
        return "pickle"
    return "unknown"


def _check_foreign_args(path, system_name, gamma):
    if system_name is None or gamma is None:
        raise CriticError(f"{path}: a foreign critic needs its system and gamma (what it was trained for)",
                          param="system")
    try:
        system = get_system(system_name)
    except ValueError as exc:
        raise CriticError(str(exc), param="system") from None
    if not (isinstance(gamma, (int, float)) and not isinstance(gamma, bool) and 0.0 < gamma < 1.0):
        raise CriticError(f"gamma {gamma} is outside (0, 1); a safety critic is trained with a discount",
                          param="gamma")
    return system


def _probe(crit: Critic, d: int, n_actions: int) -> Critic:
    """Evaluate once, so a wrong shape or a broken graph fails here with a clear message."""
    try:
        crit(np.zeros((2, d), np.float32))
    except CriticError as exc:
        raise CriticError(f"{exc}; it must map [N, {d}] float32 to [N, {n_actions}]") from None
    except Exception as exc:  # whatever the foreign model raises
        msg = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]
        raise CriticError(f"{crit.path}: critic failed on input [2, {d}] float32 ({msg}); it must map [N, {d}] to "
                          f"[N, {n_actions}]") from None
    return crit


def load_critic(path, system_name: str | None = None, gamma: float | None = None, *,
                trust_model: bool = False, params: dict | None = None) -> Critic:
    """Load a critic from ``path``; ``system_name``/``gamma`` are required for foreign files that do not say.

    ``params``: the system's parameters, when they are not its defaults (a foreign critic is taken to be for the
    defaults otherwise). A checkpoint records the parameters it was trained with: ``params``, if given, must equal
    them, and :func:`hjverify.evaluate.audit.run_audit` refuses a checkpoint trained on other physics than the
    defaults unless they were given (``Critic.params_given``), so an audit is never silently run on other physics."""
    path = regular_file(path, "model file", "model", MAX_MODEL_BYTES, error=CriticError)
    try:
        kind = _kind(path)
        digest = file_hash(path)
    except OSError as exc:
        raise CriticError(f"model file {str(path)!r} cannot be read ({exc.strerror})", param="model") from None
    if kind in ("safetensors", "torch-save"):
        return _checkpoint_critic(path, digest, system_name, gamma, params)
    if kind == "onnx":
        return _with_params(_onnx_critic(path, digest, system_name, gamma), params)
    if kind == "grid-solution":
        return _solution_critic(path, system_name, gamma, params)
    if kind in ("torchscript", "torch-export"):
        if not trust_model:
            raise CriticError(f"{path}: a {kind} file carries code that runs when it is loaded; refused. Export the "
                              "critic to ONNX (torch.onnx.export), or pass trust_model (--trust-model) if you trust "
                              "this file", param="model")
        return _with_params(_trusted_torch_critic(path, digest, kind, system_name, gamma), params)
    if kind == "pickle":
        raise CriticError(f"{path}: a bare pickle; never loaded, since unpickling can run code. Give an hjverify "
                          "checkpoint or an ONNX file", param="model")
    if kind == "broken-zip":
        raise CriticError(f"{path}: a damaged or truncated archive", param="model")
    raise CriticError(f"{path}: not an hjverify checkpoint (.safetensors, .pt), an ONNX file (.onnx) or a grid "
                      "solution (.npz)",
                      param="model")


def _with_params(crit: Critic, params: dict | None) -> Critic:
    """A foreign critic on the system with ``params`` (else the defaults)."""
    if params:
        try:
            crit.system_obj = get_system(crit.system_name, params)
        except ValueError as exc:
            raise CriticError(str(exc), param="params") from None
        crit.params_given = True
    return crit


def other_physics(crit: Critic, params: dict | None = None) -> str | None:
    """Where a checkpoint was trained on other code of its system (another fingerprint) or its recorded system
    parameters differ from ``params`` (default: the system's defaults), the refusal in words; else None."""
    desc = crit.metadata.get("system")
    if crit.kind != "hjverify-checkpoint" or not isinstance(desc, dict):
        return None
    name, theirs = desc["name"], desc["params"]
    try:
        system = get_system(name, params)
    except ValueError as exc:
        raise CriticError(str(exc), param="params") from None
    recorded, current = desc.get("fingerprint"), system.fingerprint()
    if isinstance(recorded, str) and current is not None and recorded != current:
        return (f"{crit.path}: the checkpoint was trained on other code of system {name!r} (fingerprint "
                f"{recorded}, the code now gives {current}); audit it with the code it was trained on, or train "
                "it again on the current system")
    want = system.describe()["params"]
    diff = {k: v for k, v in theirs.items() if want.get(k) != v}
    if not diff:
        return None
    shown = ", ".join(f"{k} = {v!r} (not {want.get(k)!r})" for k, v in list(diff.items())[:4])
    given = "the parameters given" if params else "the defaults"
    return (f"{crit.path}: the checkpoint was trained on {name} with other parameters than {given}: {shown}; to "
            f"audit it on that system pass its parameters explicitly (--system-params '{json.dumps(diff)}')")


def _checkpoint_critic(path, digest, system_name, gamma, params=None) -> Critic:
    try:
        agent, meta = load_checkpoint(path, system_name)
    except CheckpointError as exc:
        raise CriticError(str(exc), param=exc.param) from None
    g = float(meta["gamma_safety"])
    if gamma is not None and not (isinstance(gamma, (int, float)) and abs(gamma - g) <= 1e-12):
        raise CriticError(f"{path}: the checkpoint's safety critic has gamma {g}, not {gamma}; leave gamma out",
                          param="gamma")
    crit = Critic(agent.safety, "hjverify-checkpoint", meta["system"]["name"], g, str(path), digest,
                  int(meta["n_actions"]), agent=agent, threshold=float(meta["threshold"]), metadata=meta)
    if params:
        why = other_physics(crit, params)
        if why:
            raise CriticError(why, param="params")
        crit.params_given = True
    return crit


def _solution_critic(path, system_name, gamma, params=None) -> Critic:
    """A saved grid solution (``hjverify solve``'s ``.npz``) as a critic: its interpolated ``Q_γ`` — what the grid
    itself would do as the learned critic's stand-in, behind any threshold (a reference, not a trained model)."""
    try:
        sol = load_solution(path)
    except (ArtifactError, InputError) as exc:
        raise CriticError(str(exc), param="model") from None
    name, g = sol.system.name, float(sol.gamma)
    if system_name is not None and system_name != name:
        raise CriticError(f"{path}: the solution is for {name!r}, not {system_name!r}; leave --system out",
                          param="system")
    if gamma is not None and not (isinstance(gamma, (int, float)) and abs(gamma - g) <= 1e-12):
        raise CriticError(f"{path}: the solution has gamma {g}, not {gamma}; leave gamma out", param="gamma")
    if not g < 1.0:
        raise CriticError(f"{path}: an undiscounted (gamma = 1) solution is the audit's truth, not a critic of the "
                          "discounted equation; give a solution with gamma < 1", param="model")
    if not sol.success:
        raise CriticError(f"{path}: the solution did not converge ({sol.status}); a reference critic is a converged "
                          "solve", param="model")
    try:
        want = get_system(name, params).describe()
    except ValueError as exc:
        raise CriticError(str(exc), param="params") from None
    if want != sol.system.describe():
        given = "those given" if params else "the defaults (pass them with --system-params)"
        raise CriticError(f"{path}: the solution was computed with other parameters of {name} than {given}",
                          param="params")
    crit = grid_critic(sol, str(path))
    crit.kind, crit.params_given = "grid-solution", True  # the file records its physics: no other_physics check
    crit.metadata = {"system": sol.system.describe(), "solution": sol.provenance()}
    return crit


# ---------------------------------------------------------------------------------------------------------
# ONNX


def _onnx_critic(path, digest, system_name, gamma) -> Critic:
    try:
        import onnx
    except ImportError:  # pragma: no cover - a dependency
        raise CriticError("reading ONNX critics needs the onnx package") from None
    if path.stat().st_size > MAX_ONNX_BYTES:
        raise CriticError(f"{path}: {path.stat().st_size / 2**20:.0f} MiB, more than the {MAX_ONNX_BYTES >> 20} MiB "
                          "hjverify reads for an ONNX critic", param="model")
    try:
        model = onnx.load_model(str(path), load_external_data=False)
    except Exception as exc:
        raise CriticError(f"{path}: not a readable ONNX model ({str(exc).splitlines()[0][:120]})",
                          param="model") from None
    props = {p.key: p.value for p in model.metadata_props}
    system_name = system_name or props.get("hjverify.system")
    if gamma is None and "hjverify.gamma" in props:
        try:
            gamma = float(props["hjverify.gamma"])
        except ValueError:
            raise CriticError(f"{path}: metadata hjverify.gamma {props['hjverify.gamma']!r} is not a number",
                              param="model") from None
    system = _check_foreign_args(path, system_name, gamma)
    external = embed_external_data(path, model)
    facts = check_graph(path, model, system.state_dim, system.n_actions)
    threshold = 0.0
    if "hjverify.threshold" in props:
        try:
            threshold = float(props["hjverify.threshold"])
        except ValueError:
            threshold = float("nan")
        if not math.isfinite(threshold):
            raise CriticError(f"{path}: metadata hjverify.threshold is not a finite number", param="model")
    fn = OnnxFunction(path, model, facts)
    crit = Critic(fn, "onnx", system.name, float(gamma), str(path), digest, system.n_actions, threshold=threshold,
                  metadata={"onnx_metadata": props, "external_data_sha256": external}, torch_input=False,
                  batch=facts.batch_size())
    return _probe(crit, system.state_dim, system.n_actions)


# ---------------------------------------------------------------------------------------------------------
# TorchScript and torch.export, only when trusted


def _trusted_torch_critic(path, digest, kind, system_name, gamma) -> Critic:
    import torch

    system = _check_foreign_args(path, system_name, gamma)
    if kind == "torchscript" and not hasattr(torch.jit, "load"):
        raise CriticError(f"{path}: a TorchScript file, and torch {torch.__version__} no longer reads TorchScript; "
                          "export the critic to ONNX (or torch.export, .pt2) with the torch that made it, or load "
                          "it under torch < 2.16", param="model")
    warnings.warn(f"{path}: loading a {kind} file runs the code it carries (trusted by the caller)",
                  TrustedCodeWarning, stacklevel=3)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            if kind == "torchscript":
                fn = torch.jit.load(str(path), map_location="cpu")
                fn.eval()
            else:
                fn = torch.export.load(str(path)).module()
    except Exception as exc:
        msg = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]
        raise CriticError(f"{path}: cannot load as {kind} ({msg})", param="model") from None
    crit = Critic(fn, kind, system.name, float(gamma), str(path), digest, system.n_actions)
    return _probe(crit, system.state_dim, system.n_actions)


def agent_critic(agent, system, threshold: float = 0.0) -> Critic:
    """An agent being trained (or just trained) as a critic: its safety network at its current γ."""
    return Critic(agent.safety, "training run", system.name, agent.gamma_safety, "", "", system.n_actions,
                  agent=agent, threshold=threshold, system_obj=system)


def grid_critic(solution, path: str = "<grid solution>") -> Critic:
    """A grid solution as a critic (Q from the solution, interpolated between nodes): the audit's baseline."""
    q = solution.q_values()
    grid = solution.grid

    def fn(x):
        # float32 inputs can fall a rounding error outside the box: clamp (the critic is defined everywhere)
        pts = np.clip(np.asarray(x, np.float64), grid.low, grid.high)
        return np.stack([interpolate(q[a], grid, pts) for a in range(q.shape[0])], axis=1)

    return Critic(fn, "grid", solution.system.name, solution.gamma, path, solution.sha256 or "", q.shape[0],
                  torch_input=False, system_obj=solution.system)

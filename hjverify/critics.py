"""Loading critics to audit: hjverify checkpoints, TorchScript files and ``torch.export`` programs.

A critic, for the audit, is a function from a float32 array ``[N, state_dim]`` (the system's raw observation
order) to safety Q-values ``[N, n_actions]``; a state is judged safe iff ``max_a Q(s, a) > 0``.

Nothing here unpickles arbitrary objects: checkpoints go through ``torch.load(weights_only=True)``, TorchScript
through ``torch.jit.load`` and exported programs through ``torch.export.load``. A file that is none of these
(a plain pickle that would run code, say) is refused before anything in it runs.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CheckpointError, CriticError


@dataclass
class Critic:
    fn: object  #: callable float32 [N, d] -> [N, A]
    kind: str  #: "hjverify-checkpoint", "torchscript" or "torch-export"
    system_name: str
    gamma: float
    path: str
    sha256: str
    n_actions: int
    agent: object | None = None  #: the trained agent (checkpoints only): its policy is the nominal policy
    threshold: float = 0.0
    metadata: dict = field(default_factory=dict)

    def provenance(self) -> dict:
        """What a report cites about the critic."""
        return {"kind": self.kind, "path": self.path, "sha256": self.sha256, "system": self.system_name,
                "gamma": self.gamma, "threshold": self.threshold,
                "training_summary": self.metadata.get("training_summary")}

    def __call__(self, states: np.ndarray, batch: int = 65536) -> np.ndarray:
        x = np.asarray(states, dtype=np.float32)
        outs = [self._eval(x[i : i + batch]) for i in range(0, len(x), batch)] or [np.zeros((0, self.n_actions))]
        q = np.concatenate(outs)
        if q.ndim != 2 or q.shape != (len(x), self.n_actions):
            raise CriticError(
                f"{self.path}: critic returned shape {tuple(q.shape)} for input {tuple(x.shape)}; expected "
                f"[N, {self.n_actions}] safety Q-values"
            )
        if not np.all(np.isfinite(q)):
            bad = int(np.sum(~np.isfinite(q).all(axis=1)))
            raise CriticError(f"{self.path}: critic returned NaN or infinite values for {bad} of {len(x)} states")
        return q.astype(np.float64)

    def _eval(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.fn(torch.from_numpy(np.ascontiguousarray(x)))
        if isinstance(out, (tuple, list)):
            raise CriticError(f"{self.path}: critic returned a {type(out).__name__}, expected one tensor")
        return np.asarray(out.detach().cpu().numpy(), dtype=np.float64)


def _is_zip(path: Path) -> bool:
    return zipfile.is_zipfile(path)


def _zip_names(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as z:
        return z.namelist()


def _archive_kind(names: list[str]) -> str:
    if any("/code/" in n for n in names):
        return "torchscript"
    if any(n.endswith("/archive_format") or n.endswith("models/model.json") for n in names):
        return "torch-export"
    return "torch-save"


def load_critic(path, system_name: str | None = None, gamma: float | None = None) -> Critic:
    """Load a critic from ``path``; ``system_name``/``gamma`` are required for foreign (non-hjverify) files."""
    import torch

    from .artifacts import file_hash
    from .learning.checkpoint import load_checkpoint
    from .systems import get_system

    path = Path(path)
    if not path.exists():
        raise CriticError(f"model file {str(path)!r} does not exist", param="model")
    digest = file_hash(path)
    if not _is_zip(path):
        raise CriticError(
            f"{path}: not a torch checkpoint, TorchScript or .pt2 archive (a bare pickle is never loaded, since "
            "unpickling can run code); save the critic with torch.jit.save or torch.export.save"
        )
    kind = _archive_kind(_zip_names(path))
    if kind == "torch-save":
        # a torch.save archive: only an hjverify checkpoint is accepted, and only through weights_only
        try:
            agent, meta = load_checkpoint(path, system_name)
        except CheckpointError as exc:
            raise CriticError(str(exc)) from None
        g = float(meta["gamma_safety"])
        if gamma is not None and abs(gamma - g) > 1e-12:
            raise CriticError(f"{path}: the checkpoint's safety critic has gamma {g}, not {gamma}; leave gamma out",
                              param="gamma")
        name = meta["system"]["name"]
        return Critic(agent.safety, "hjverify-checkpoint", name, g, str(path), digest, int(meta["n_actions"]),
                      agent=agent, threshold=float(meta.get("threshold", 0.0)), metadata=meta)
    if system_name is None or gamma is None:
        raise CriticError(f"{path}: a foreign critic needs its system and gamma (what it was trained for)",
                          param="system")
    try:
        system = get_system(system_name)
    except ValueError as exc:
        raise CriticError(str(exc), param="system") from None
    if not (0.0 < gamma < 1.0):
        raise CriticError(f"gamma {gamma} is outside (0, 1); a safety critic is trained with a discount",
                          param="gamma")
    try:
        if kind == "torchscript":
            fn = torch.jit.load(str(path), map_location="cpu")
            fn.eval()
        else:
            fn = torch.export.load(str(path)).module()
    except Exception as exc:
        raise CriticError(f"{path}: cannot load as {kind}: {str(exc).splitlines()[0][:200]}") from None
    crit = Critic(fn, kind, system.name, float(gamma), str(path), digest, system.n_actions)
    # probe once so a wrong shape fails early with a clear message
    try:
        crit(np.zeros((2, system.state_dim), np.float32))
    except CriticError as exc:
        raise CriticError(f"{exc}; it must map [N, {system.state_dim}] float32 to [N, {system.n_actions}]") from None
    except Exception as exc:
        raise CriticError(
            f"{path}: critic failed on input [2, {system.state_dim}] float32 ({str(exc).splitlines()[0][:160]}); "
            f"it must map [N, {system.state_dim}] to [N, {system.n_actions}]"
        ) from None
    return crit


def grid_critic(solution, path: str = "<grid solution>") -> Critic:
    """Wrap a grid solution as a critic (Q from the solution, interpolated between nodes). For tests and baselines."""
    import torch

    from .interpolation import interpolate

    q = solution.q_values()

    def fn(x):
        # float32 inputs can fall a rounding error outside the box: clamp (the critic is defined everywhere)
        pts = np.clip(x.numpy().astype(np.float64), solution.grid.low, solution.grid.high)
        vals = np.stack([interpolate(q[a], solution.grid, pts) for a in range(q.shape[0])], axis=1)
        return torch.from_numpy(vals)

    return Critic(fn, "grid", solution.system.name, solution.gamma, path, "", q.shape[0])

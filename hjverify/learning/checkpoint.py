"""Self-describing checkpoints that load with ``torch.load(path, weights_only=True)``.

Contents: ``format``, ``format_version``, ``metadata`` (a JSON string: system, observation layout, action set,
γ of the safety critic, architecture, filter threshold, training configuration, library versions) and
``state`` (a dict of plain ``state_dict``s: policy, q1, q2, safety). No pickled Python objects.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .._json import dumps
from ..errors import CheckpointError

FORMAT = "hjverify.checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(agent, system, cfg, path, extra: dict | None = None) -> Path:
    from ..artifacts import atomic_path, check_writable, library_versions
    from ..bellman import BELLMAN_FORM

    path = check_writable(path)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "system": system.describe(),
        "observation": {"names": list(system.state_names), "units": list(system.state_units), "dtype": "float32"},
        "n_actions": system.n_actions,
        "gamma_safety": cfg.gamma_safety,
        "threshold": cfg.threshold,
        "filter": cfg.filter,
        "bellman_form": BELLMAN_FORM,
        "safe_iff": "max_a Q_safe(s, a) > 0",
        "architecture": {
            "type": "mlp-relu",
            "hidden": list(cfg.hidden),
            "obs_scale": agent.policy.obs_scale.tolist(),
            "margin_scale": float(agent.safety.out_scale),
            "safety_critic": "twin, min of the two",
        },
        "config": cfg.describe(),
        "libraries": library_versions(),
        **(extra or {}),
    }
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "metadata": dumps(meta),
        "state": {
            "policy": agent.policy.state_dict(),
            "q1": agent.q1.state_dict(),
            "q2": agent.q2.state_dict(),
            "safety": agent.safety.state_dict(),
            "log_alpha": agent.log_alpha.detach().clone(),
        },
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def read_checkpoint(path) -> tuple[dict, dict]:
    """``(metadata, state)`` of an hjverify checkpoint; never unpickles arbitrary objects."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # weights_only refuses anything but tensors and plain containers
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: refused to load (not a plain-tensor checkpoint; nothing in it was run): {first[:200]}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an hjverify checkpoint (format {payload.get('format') if isinstance(payload, dict) else type(payload).__name__!r})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {payload.get('format_version')} is not supported")
    return json.loads(payload["metadata"]), payload["state"]


def load_checkpoint(path, system_name: str | None = None):
    """Rebuild the agent from a checkpoint. ``system_name`` (if given) must match the checkpoint's system."""
    from .agent import Agent
    from .config import TrainConfig

    meta, state = read_checkpoint(path)
    name = meta["system"]["name"]
    if system_name is not None and system_name != name:
        raise CheckpointError(f"{path}: checkpoint is for system {name!r}, not {system_name!r}")
    cfg_d = dict(meta["config"])
    cfg_d["hidden"] = tuple(cfg_d["hidden"])
    cfg = TrainConfig(**cfg_d)
    arch = meta["architecture"]
    obs_dim = len(meta["observation"]["names"])
    agent = Agent(obs_dim, int(meta["n_actions"]), cfg, arch["obs_scale"], arch["margin_scale"])
    try:
        agent.policy.load_state_dict(state["policy"])
        agent.q1.load_state_dict(state["q1"])
        agent.q2.load_state_dict(state["q2"])
        agent.safety.load_state_dict(state["safety"])
        agent.log_alpha.data.copy_(state["log_alpha"])
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: weights do not match the recorded architecture ({str(exc)[:200]})") from None
    agent.eval()
    return agent, meta

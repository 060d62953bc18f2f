"""Self-describing checkpoints without pickle: weights in safetensors, metadata as JSON in its header.

Format ``hjverify.checkpoint`` version 2 is one ``.safetensors`` file: the tensors of the policy, the twin Q
networks and the twin safety critic (keys ``policy.…``, ``q1.…``, ``q2.…``, ``safety.…``, ``log_alpha``) and, in the
header's metadata, ``hjverify`` = a JSON object (system with parameters, observation layout, action count, γ of the
safety critic, architecture, filter threshold, training configuration, library versions). Nothing is unpickled.

Reading validates everything before anything is allocated: the file (a regular file of bounded size, a header of
bounded size), every metadata field (types, ranges, the system and its parameters, the architecture's size), and
every tensor's name, dtype and shape against the declared architecture. Version 1 checkpoints (a ``torch.save``
archive) are still read, through ``torch.load(weights_only=True)`` after the archive is checked, with the same
validation.
"""

from __future__ import annotations

import math
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np

from .._json import dumps, loads_untrusted
from ..errors import CheckpointError, InputError
from ..io.artifact import library_versions
from ..safeio import atomic_path, check_output, check_zip, regular_file
from ..solving.bellman import BELLMAN_FORM
from ..systems import get_system, system_class
from .config import TrainConfig

FORMAT = "hjverify.checkpoint"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
MAX_BYTES = 256 << 20  #: largest checkpoint file read
MAX_HEADER = 16 << 20  #: largest safetensors header read
MAX_WIDTH = 4096  #: widest hidden layer accepted
MAX_LAYERS = 8
MAX_PARAMETERS = 20_000_000  #: all networks together
MAX_LEGACY_PICKLE = 1 << 20  #: a format-1 archive's data.pkl (tensors live in their own records)


# ---------------------------------------------------------------------------------------------------------
# Writing


def checkpoint_metadata(agent, system, cfg, extra: dict | None = None, threshold_choice: dict | None = None) -> dict:
    choice = threshold_choice or {"rule": "fixed", "threshold": float(cfg.threshold)}

    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "system": system.describe(),
        "observation": {"names": list(system.state_names), "units": list(system.state_units), "dtype": "float32"},
        "n_actions": system.n_actions,
        "gamma_safety": cfg.final_gamma_safety,
        "gamma_schedule": {"start": cfg.gamma_safety, "end": cfg.gamma_safety_end,
                           "period": cfg.gamma_safety_period, "decay": cfg.gamma_safety_decay},
        "threshold": float(choice["threshold"]),
        "threshold_choice": choice,
        "filter": cfg.filter,
        "bellman_form": BELLMAN_FORM,
        "safe_iff": "max_a Q_safe(s, a) > threshold",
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


def agent_tensors(agent) -> dict:
    """The agent's tensors under the checkpoint's names."""
    out = {f"policy.{k}": v.detach().contiguous() for k, v in agent.policy.state_dict().items()}
    for prefix, twin in (("", agent.q), ("safety.", agent.safety.twin)):
        for i in (0, 1):
            out.update({f"{prefix}q{i + 1}.{k}": v for k, v in twin.member_state(i).items()})
    out["safety.out_scale"] = agent.safety.out_scale.detach().clone()
    out["log_alpha"] = agent.log_alpha.detach().clone().reshape(())
    return out


def save_checkpoint(agent, system, cfg, path, extra: dict | None = None, threshold_choice: dict | None = None) -> Path:
    """Write the agent as a version-2 checkpoint (safetensors + JSON metadata), atomically. ``threshold_choice``
    (a :attr:`TrainingResult.threshold_choice`) sets the deployed threshold; default: the configuration's."""
    from safetensors.torch import save

    path = check_output(path)
    meta = checkpoint_metadata(agent, system, cfg, extra, threshold_choice)
    blob = save(agent_tensors(agent), metadata={"hjverify": dumps(meta)})
    with atomic_path(path) as tmp:
        tmp.write_bytes(blob)
    return path


# ---------------------------------------------------------------------------------------------------------
# Reading


def _bad(path, field: str, why: str):
    return CheckpointError(f"{path}: checkpoint field {field!r} {why}", param="model")


def _mlp_shapes(prefix: str, d_in: int, n_out: int, hidden) -> dict:
    shapes, d, layer = {}, d_in, 0
    for h in (*hidden, n_out):
        shapes[f"{prefix}net.{layer}.weight"] = (h, d)
        shapes[f"{prefix}net.{layer}.bias"] = (h,)
        d, layer = h, layer + 2
    shapes[f"{prefix}obs_scale"] = (d_in,)
    return shapes


def expected_shapes(obs_dim: int, n_actions: int, hidden) -> dict:
    """Every tensor of a checkpoint with this architecture, with its shape."""
    shapes = {}
    for part in ("policy", "q1", "q2"):
        shapes.update(_mlp_shapes(f"{part}.", obs_dim, n_actions, hidden))
    for twin in ("q1", "q2"):
        shapes.update(_mlp_shapes(f"safety.{twin}.", obs_dim, n_actions, hidden))
    shapes["safety.out_scale"] = ()
    shapes["log_alpha"] = ()
    return shapes


def _architecture(path, arch, system):
    """The declared network: ``(hidden, tensor shapes, obs_scale, margin_scale)``, each field checked."""
    if not isinstance(arch, dict):
        raise _bad(path, "architecture", "is missing")
    for key, want in (("type", "mlp-relu"), ("safety_critic", "twin, min of the two")):
        if arch.get(key, want) != want:
            raise _bad(path, f"architecture.{key}", f"is {str(arch.get(key))[:60]!r}; hjverify checkpoints hold a "
                                                    f"{want!r} network (export other critics to ONNX)")
    hidden = arch.get("hidden")
    if (not isinstance(hidden, list) or not 1 <= len(hidden) <= MAX_LAYERS
            or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= MAX_WIDTH for h in hidden)):
        raise _bad(path, "architecture.hidden", f"must be 1 to {MAX_LAYERS} widths in [1, {MAX_WIDTH}], got "
                                                f"{str(hidden)[:80]}")
    d, A = system.state_dim, system.n_actions
    shapes = expected_shapes(d, A, hidden)
    n_params = sum(int(np.prod(s)) for s in shapes.values())
    if n_params > MAX_PARAMETERS:
        raise _bad(path, "architecture.hidden", f"declares {n_params:,} parameters, more than {MAX_PARAMETERS:,}")
    scale = arch.get("obs_scale")
    if (not isinstance(scale, list) or len(scale) != d
            or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in scale)):
        raise _bad(path, "architecture.obs_scale", f"must be {d} finite positive numbers")
    ms = arch.get("margin_scale")
    if not isinstance(ms, (int, float)) or not math.isfinite(ms) or ms <= 0:
        raise _bad(path, "architecture.margin_scale", "must be a finite positive number")
    return hidden, shapes, scale, ms


def validate_metadata(meta, path) -> dict:
    """Check every field a checkpoint's metadata must have; return what loading needs (raises CheckpointError)."""
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: checkpoint metadata is a {type(meta).__name__}, not a JSON object",
                              param="model")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an hjverify checkpoint (format {meta.get('format')!r})", param="model")
    if meta.get("format_version") not in READABLE_VERSIONS:
        raise _bad(path, "format_version", f"is {meta.get('format_version')!r}; this hjverify reads "
                                           f"{', '.join(map(str, READABLE_VERSIONS))}")
    sysd = meta.get("system")
    if not isinstance(sysd, dict) or not isinstance(sysd.get("name"), str) or not isinstance(sysd.get("params"), dict):
        raise _bad(path, "system", "is missing or not {name, params}")
    try:
        system = get_system(sysd["name"], sysd["params"])
    except InputError as exc:
        raise _bad(path, "system", f"is not usable ({exc})") from None
    obs = meta.get("observation")
    if not isinstance(obs, dict) or obs.get("names") != list(system.state_names):
        raise _bad(path, "observation.names", f"must be {list(system.state_names)}")
    if meta.get("n_actions") != system.n_actions or isinstance(meta.get("n_actions"), bool):
        raise _bad(path, "n_actions", f"must be {system.n_actions} for {system.name}")
    g = meta.get("gamma_safety")
    if not isinstance(g, (int, float)) or isinstance(g, bool) or not 0.0 < g < 1.0:
        raise _bad(path, "gamma_safety", f"must be a number in (0, 1), got {g!r}")
    thr = meta.get("threshold")
    if not isinstance(thr, (int, float)) or isinstance(thr, bool) or not math.isfinite(thr):
        raise _bad(path, "threshold", f"must be a finite number, got {thr!r}")
    hidden, shapes, scale, ms = _architecture(path, meta.get("architecture"), system)
    cfg_d = meta.get("config")
    if not isinstance(cfg_d, dict):
        raise _bad(path, "config", "is missing")
    try:
        cfg = TrainConfig(**{**cfg_d, "hidden": tuple(cfg_d.get("hidden", ()))})
    except (InputError, TypeError, ValueError) as exc:
        raise _bad(path, "config", f"is not a valid training configuration ({str(exc)[:120]})") from None
    if list(cfg.hidden) != hidden or abs(cfg.final_gamma_safety - g) > 1e-12:
        raise _bad(path, "config", "disagrees with architecture.hidden or gamma_safety (the schedule's end)")
    return {"system": system, "config": cfg, "shapes": shapes, "obs_scale": scale, "margin_scale": float(ms)}


def _read_safetensors(path: Path):

    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise CheckpointError(f"{path}: too short to be a checkpoint", param="model")
        (n,) = struct.unpack("<Q", head)
        if not 2 <= n <= min(MAX_HEADER, size - 8):
            raise CheckpointError(f"{path}: neither a safetensors checkpoint nor a torch.save archive (header "
                                  f"length {n} does not fit the file)", param="model")
        try:
            header = loads_untrusted(f.read(n))
        except (ValueError, UnicodeDecodeError):
            raise CheckpointError(f"{path}: not a safetensors checkpoint (its header is not JSON)",
                                  param="model") from None
    if not isinstance(header, dict) or not isinstance(header.get("__metadata__"), dict) or \
            "hjverify" not in header["__metadata__"]:
        raise CheckpointError(f"{path}: a safetensors file without hjverify metadata; audit foreign critics as "
                              "ONNX", param="model")
    try:
        meta = loads_untrusted(header["__metadata__"]["hjverify"])
    except (ValueError, TypeError):
        raise CheckpointError(f"{path}: checkpoint metadata is not JSON", param="model") from None
    if not all(isinstance(v, str) for v in header["__metadata__"].values()):
        raise CheckpointError(f"{path}: safetensors metadata values must be strings", param="model")
    info = {k: v for k, v in header.items() if k != "__metadata__"}
    _check_layout(path, info, size - 8 - n)
    return meta, info, lambda: _tensors(path)


def _ints(xs) -> bool:
    return isinstance(xs, list) and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in xs)


def _check_layout(path, info: dict, data_bytes: int) -> None:
    """What the safetensors reader requires, checked here so a bad header is a one-line error: float32 tensors
    with integer shapes whose byte ranges tile the data section exactly."""
    spans = []
    for name, t in info.items():
        if not isinstance(t, dict):
            raise CheckpointError(f"{path}: tensor {name!r} has no description", param="model")
        shape, offs = t.get("shape"), t.get("data_offsets")
        if t.get("dtype") != "F32" or not _ints(shape) or not _ints(offs) or len(offs) != 2:
            raise CheckpointError(f"{path}: tensor {name!r} is not described as float32 with integer shape and "
                                  "offsets", param="model")
        if offs[1] - offs[0] != 4 * int(np.prod(shape, dtype=object)):
            raise CheckpointError(f"{path}: tensor {name!r}'s bytes do not match its shape", param="model")
        spans.append(tuple(offs))
    pos = 0
    for a, b in sorted(spans):
        if a != pos:
            raise CheckpointError(f"{path}: tensor data overlaps or leaves gaps", param="model")
        pos = b
    if pos != data_bytes:
        raise CheckpointError(f"{path}: the data section holds {data_bytes} bytes, the tensors {pos}",
                              param="model")


def _tensors(path):
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # the reader's own checks, should a header pass ours
        raise CheckpointError(f"{path}: unreadable tensors ({str(exc).splitlines()[0][:120]})",
                              param="model") from None


def _check_tensor_table(path, got: dict, shapes: dict) -> None:
    """``got``: name -> (dtype string, shape) from the file; must be exactly the declared architecture's."""
    missing = sorted(set(shapes) - set(got))
    extra = sorted(set(got) - set(shapes))
    if missing or extra:
        raise CheckpointError(f"{path}: tensors do not match the declared architecture (missing "
                              f"{missing[:3]}, unexpected {extra[:3]})", param="model")
    for name, shape in shapes.items():
        dtype, have = got[name]
        if tuple(have) != tuple(shape) or dtype not in ("F32", "float32", "torch.float32"):
            raise CheckpointError(f"{path}: tensor {name!r} is {dtype} {list(have)}, expected float32 {list(shape)}",
                                  param="model")


def _read_legacy(path: Path):
    """A version-1 ``torch.save`` archive, after checking the archive, through ``weights_only=True``."""
    import torch

    names = check_zip(path, "checkpoint", "model", max_total=MAX_BYTES, error=CheckpointError)
    with zipfile.ZipFile(path) as z:
        pickles = [i for i in z.infolist() if i.filename.endswith(".pkl")]
    if len(pickles) != 1 or pickles[0].file_size > MAX_LEGACY_PICKLE:
        raise CheckpointError(f"{path}: not a format-1 checkpoint (expected one small data.pkl among "
                              f"{len(names)} members)", param="model")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # weights_only refuses anything but tensors and plain containers
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        # torch's message opens with advice to load with weights_only=False: keep only what it found
        found = [ln for ln in lines if not ln.startswith(("Weights only load failed", "Check the documentation",
                                                          "Please file an issue"))
                 and "weights_only" not in ln]
        first = (found[0] if found else type(exc).__name__)[:160]
        raise CheckpointError(f"{path}: refused to load (not a plain-tensor checkpoint; nothing in it was run): "
                              f"{first}", param="model") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or not isinstance(payload.get("metadata"), str):
        raise CheckpointError(f"{path}: not an hjverify checkpoint", param="model")
    try:
        meta = loads_untrusted(payload["metadata"])
    except ValueError:
        raise CheckpointError(f"{path}: checkpoint metadata is not JSON", param="model") from None
    state = payload.get("state")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: checkpoint has no state", param="model")
    flat = {}
    for part in ("policy", "q1", "q2", "safety"):
        sd = state.get(part)
        if not isinstance(sd, dict):
            raise CheckpointError(f"{path}: checkpoint state has no {part!r}", param="model")
        flat.update({f"{part}.{k}": v for k, v in sd.items()})
    flat["log_alpha"] = state.get("log_alpha")
    if not all(isinstance(v, torch.Tensor) for v in flat.values()):
        raise CheckpointError(f"{path}: checkpoint state holds something other than tensors", param="model")
    info = {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in flat.items()}
    return meta, info, lambda: flat


def read_checkpoint(path):
    """``(validated, tensors)`` of an hjverify checkpoint (version 1 or 2), everything checked before the tensors
    are loaded."""
    path = regular_file(path, "checkpoint", "model", MAX_BYTES, error=CheckpointError)
    with open(path, "rb") as f:
        magic = f.read(8)
    if not magic:
        raise CheckpointError(f"{path}: the file is empty, not a checkpoint", param="model")
    if magic[:1] == b"\x80" and magic[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        raise CheckpointError(f"{path}: a bare pickle, refused unread (a pickle can run code); hjverify "
                              "checkpoints are .safetensors files", param="model")
    reader = _read_legacy if magic[:4] == b"PK\x03\x04" else _read_safetensors
    meta, info, load = reader(path)
    valid = validate_metadata(meta, path)
    got = {k: (v.get("dtype"), v.get("shape", [])) for k, v in info.items() if isinstance(v, dict)}
    _check_tensor_table(path, got, valid["shapes"])
    return {**valid, "metadata": meta}, load()


def _check_scales(path, tensors: dict, valid: dict) -> None:
    """The metadata's observation and margin scales are the ones the tensors hold (what the network uses)."""
    scale = np.asarray(valid["obs_scale"], np.float32)
    for name, t in tensors.items():
        if name.endswith("obs_scale") and not np.array_equal(t.detach().cpu().numpy().astype(np.float32), scale):
            raise _bad(path, "architecture.obs_scale", f"disagrees with tensor {name!r}")
    out = tensors.get("safety.out_scale")
    if out is not None and np.float32(out.reshape(()).item()) != np.float32(valid["margin_scale"]):
        raise _bad(path, "architecture.margin_scale", "disagrees with tensor 'safety.out_scale'")


def load_checkpoint(path, system_name: str | None = None):
    """``(agent, metadata)`` rebuilt from a checkpoint; ``system_name`` (if given) must match its system."""
    import torch

    from .agent import Agent

    valid, tensors = read_checkpoint(path)
    system, cfg = valid["system"], valid["config"]
    if system_name is not None and system_class(system_name).name != system.name:  # a name or module:Class
        raise CheckpointError(f"{path}: checkpoint is for system {system.name!r}, not {system_name!r}",
                              param="system")
    for name, t in tensors.items():
        if not torch.all(torch.isfinite(t)):
            raise CheckpointError(f"{path}: tensor {name!r} holds NaN or infinite values", param="model")
    _check_scales(path, tensors, valid)
    agent = Agent(system.state_dim, system.n_actions, cfg, valid["obs_scale"], valid["margin_scale"])

    def part(prefix):
        return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}

    agent.policy.load_state_dict(part("policy."))
    agent.q.load_members([part("q1."), part("q2.")])
    agent.safety.twin.load_members([part("safety.q1."), part("safety.q2.")])
    with torch.no_grad():
        agent.safety.out_scale.copy_(tensors["safety.out_scale"].reshape(()))
        agent.log_alpha.copy_(tensors["log_alpha"].reshape(()))
    agent.safety_target.load_state_dict(agent.safety.state_dict())
    agent.q_target.load_state_dict(agent.q.state_dict())
    agent.gamma_safety = float(valid["metadata"]["gamma_safety"])
    agent.eval()
    return agent, valid["metadata"]

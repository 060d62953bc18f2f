"""``hjverify export``: a checkpoint's safety critic as an ONNX model any tool can evaluate.

The model maps float32 ``[N, state_dim]`` (the system's raw observation order) to the conservative safety
Q-values ``[N, n_actions]`` (the min over the twin critics, in the margin's units), so a state is safe for the
filter iff ``max_a Q > threshold``. Its metadata properties carry ``hjverify.system``, ``hjverify.gamma``,
``hjverify.threshold`` (what the audit reads), the system's parameters and the checkpoint's sha256. Only standard
operators are used (the audit's ONNX checks accept it).
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import torch

from ..io.artifact import file_hash
from ..safeio import atomic_path, check_output
from .checkpoint import load_checkpoint
from .networks import MLP

OPSET = 17


def _plain_critic(agent):
    """The safety critic as two separate MLPs (matrix products and ReLUs only: Gemm/Relu/Min/Mul in ONNX)."""
    twin = agent.safety.twin
    d_in, n_out = twin.weights[0].shape[1], twin.weights[-1].shape[2]
    hidden = tuple(int(w.shape[2]) for w in twin.weights[:-1])
    nets = []
    for i in (0, 1):
        m = MLP(d_in, n_out, hidden)
        m.load_state_dict(twin.member_state(i))
        nets.append(m.eval())

    class Critic(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.q1, self.q2 = nets
            self.register_buffer("out_scale", agent.safety.out_scale.detach().clone())

        def forward(self, x):
            return torch.minimum(self.q1(x), self.q2(x)) * self.out_scale

    return Critic().eval()


def export_onnx(checkpoint, out) -> Path:
    """Write ``checkpoint``'s safety critic to ``out`` (ONNX), atomically; return the path."""
    import onnx

    out = check_output(out)
    agent, meta = load_checkpoint(checkpoint)
    d = len(meta["observation"]["names"])
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter announces its deprecation
        torch.onnx.export(_plain_critic(agent), (torch.zeros(2, d),), buf, input_names=["obs"], output_names=["q_safe"],
                          dynamic_axes={"obs": {0: "n"}, "q_safe": {0: "n"}}, opset_version=OPSET, dynamo=False)
    model = onnx.load_model_from_string(buf.getvalue())
    props = {"hjverify.system": meta["system"]["name"], "hjverify.gamma": repr(float(meta["gamma_safety"])),
             "hjverify.threshold": repr(float(meta["threshold"])),
             "hjverify.system_params": json.dumps(meta["system"]["params"], sort_keys=True),
             "hjverify.observation": json.dumps(meta["observation"]["names"]),
             "hjverify.source_sha256": file_hash(checkpoint),
             "hjverify.threshold_choice": json.dumps(meta.get("threshold_choice", {}), sort_keys=True)}
    for k, v in props.items():
        model.metadata_props.add(key=k, value=v)
    model.producer_name = "hjverify"
    onnx.checker.check_model(model)
    with atomic_path(out) as tmp:
        tmp.write_bytes(model.SerializeToString())
    return out

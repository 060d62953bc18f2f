"""What a training run returns: the trained agent, its per-episode log, the threshold with its reason, the times."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from ..agent.agent import Agent
from ..agent.config import TrainConfig
from ..safeio import atomic_path
from .starts import from_reset


@dataclass
class TrainingResult:
    system_name: str
    config: TrainConfig
    agent: Agent
    log: list[dict] = field(default_factory=list)  #: one record per episode
    seconds: float = 0.0
    env_steps: int = 0
    threshold_choice: dict = field(default_factory=dict)  #: the deployed threshold and how it was chosen
    gradient_updates: int = 0  #: minibatch updates made (safety critic and SAC); 0 means nothing was learned
    timing: dict = field(default_factory=dict)  #: wall seconds by stage

    @property
    def threshold_verified(self) -> bool | None:
        """Whether the closed-loop check of the threshold passed (None: the rule has no such check)."""
        return self.threshold_choice.get("verified")

    def warnings(self) -> list[str]:
        """What a user must not miss: no learning at all, a threshold whose check failed."""
        out = []
        if self.gradient_updates == 0:
            out.append(f"no gradient updates were made: updates start after {self.config.learning_starts} "
                       f"environment steps and once the replay holds batch_size = {self.config.batch_size} "
                       f"transitions, and this run had {self.env_steps} steps; train for more episodes")
        if self.threshold_verified is False:
            c = self.threshold_choice
            out.append(f"the threshold's closed-loop check failed: {c['failures']} of {c['episodes']} held-out "
                       f"episodes failed even at threshold {c['threshold']:.6g}; the filter is not verified")
        return out

    @property
    def threshold(self) -> float:
        """The threshold the trained filter is deployed with (the fixed one, or the certified rule's)."""
        return float(self.threshold_choice.get("threshold", self.config.threshold))

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> dict:
        """The run's figures. Returns, failures and shield rates are those of the episodes that started from the
        reset distribution (every episode unless the run had exploring starts, which are counted apart)."""
        reset_log = from_reset(self.log)
        reset = reset_log or self.log  # every episode explored: its figures are those of all of them
        ret = np.array([r["return"] for r in reset])
        fails = np.array([r["failed"] for r in reset])
        shield = np.array([r["shield_rate"] for r in reset])
        k = min(10, len(ret))
        return {
            "system": self.system_name,
            "filter": self.config.filter,
            "seed": self.config.seed,
            "episodes": len(reset),
            "env_steps": self.env_steps,
            "returns": ret.tolist(),
            "mean_return": float(ret.mean()),
            "mean_return_first10": float(ret[:k].mean()),
            "mean_return_last10": float(ret[-k:].mean()),
            "failures": int(fails.sum()),
            "exploring_episodes": len(self.log) - len(reset_log),
            "exploring_failures": int(sum(r["failed"] for r in self.log if r.get("start", "reset") != "reset")),
            "shield_rate": float(np.sum([r["overrides"] for r in reset]) / max(sum(r["length"] for r in reset), 1)),
            "shield_rate_last10": float(shield[-k:].mean()),
            "seconds": self.seconds,
            "steps_per_second": self.steps_per_second,
            "gamma_safety_final": self.config.final_gamma_safety,
            "threshold": self.threshold,
            "threshold_choice": self.threshold_choice,
            "threshold_verified": self.threshold_verified,
            "gradient_updates": self.gradient_updates,
            "warnings": self.warnings(),
            "timing": self.timing,
            "monitor": [{"episode": r["episode"], **r["monitor"]} for r in self.log if "monitor" in r],
        }

    def write_log(self, path) -> None:
        """The per-episode records as JSON lines (written atomically)."""
        with atomic_path(path) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in self.log))

    def rows(self) -> list[tuple[str, object]]:
        """The labelled summary ``hjverify train`` prints."""
        s = self.summary()
        return [
            ("system", s["system"]), ("filter", s["filter"]), ("seed", s["seed"]), ("episodes", s["episodes"]),
            ("env steps", s["env_steps"]), ("mean return", s["mean_return"]),
            ("mean return, first 10", s["mean_return_first10"]), ("mean return, last 10", s["mean_return_last10"]),
            ("failures", s["failures"]), ("shield rate", s["shield_rate"]),
            ("final gamma_safety", s["gamma_safety_final"]),
            ("gradient updates", s["gradient_updates"]),
            ("threshold", f"{s['threshold']:.6g} ({_threshold_words(s)})"),
            ("training seconds", s["seconds"]), ("env steps / s", s["steps_per_second"]),
        ]


def _threshold_words(s: dict) -> str:
    rule, ok = s["threshold_choice"]["rule"], s["threshold_verified"]
    if ok is None:
        return rule
    c = s["threshold_choice"]
    return (f"{rule}: 0 of {c['episodes']} check episodes failed" if ok else
            f"{rule}: CHECK FAILED, {c['failures']} of {c['episodes']} check episodes failed")

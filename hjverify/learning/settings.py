"""What an experiment runs: the configurations compared and :class:`ExperimentSettings` (its size, and the
``quick`` preset). Kept apart from :mod:`.experiment` so the command line reads the options without importing
torch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from ..agent.config import RECIPES, TrainConfig
from ..cluster import address_option
from ..errors import InputError
from ..options import setting

CONFIGS = {
    "sac": {"filter": "none", **RECIPES["paper"]},
    "paper": {"filter": "lrsf", **RECIPES["paper"]},
    "annealed": {"filter": "lrsf", **RECIPES["annealed"]},
    "explore": {"filter": "lrsf", **RECIPES["guided"], "explore_from": "box"},
    "guided": {"filter": "lrsf", **RECIPES["guided"]},
    "guided_uniform": {"filter": "lrsf", **RECIPES["guided_uniform"]},
    "shield": {"filter": "shield", **RECIPES["paper"]},
    "penalty": dict(RECIPES["penalty"]),
}
LABELS = {"sac": "SAC (no filter)", "paper": "filter, paper (γ 0.99, thr 0)",
          "annealed": "filter, annealed γ, certified + closed-loop thr",
          "annealed_certified": "filter, annealed γ, certified thr only",
          "explore": "filter, exploring starts (box), certified + closed-loop thr",
          "explore_certified": "filter, exploring starts (box), certified thr only",
          "guided": "filter, counterexample-guided starts, certified + closed-loop thr",
          "guided_certified": "filter, counterexample-guided starts, certified thr only",
          "guided_uniform": "filter, counterexample-guided starts, random nominal there, certified + closed-loop thr",
          "guided_uniform_certified": "filter, counterexample-guided starts, random nominal there, certified thr only",
          "shield": "certified shield",
          "penalty": "soft-penalty actor (β 100, no filter)"}
COLORS = {"sac": "tab:gray", "paper": "tab:orange", "annealed": "tab:blue", "annealed_certified": "tab:purple",
          "explore": "tab:brown", "explore_certified": "tab:pink", "guided": "tab:cyan",
          "guided_certified": "tab:olive", "guided_uniform": "navy", "guided_uniform_certified": "teal",
          "shield": "tab:green", "penalty": "tab:red"}
EVAL_SAMPLES = 2000  #: certified evaluation states (seed 0)
SHIELD_ROLLOUTS = 20  #: closed-loop episodes per start kind for the shield (zero failures by construction)


@dataclass(frozen=True)
class ExperimentSettings:
    """The size of an experiment. The fields' metadata carries the help text the command line shows."""

    seeds: int = setting(10, "seeds per configuration")
    episodes: int = setting(100, "training episodes per run")
    rollouts: int = setting(100, "closed-loop episodes per start kind and run")
    workers: int = setting(2, "parallel training processes")
    cluster: str | None = setting(None, "run the seeds x configurations on a Dask cluster instead: local:N (N worker "
                                  "processes) or a scheduler address (needs the distributed extra)",
                                  parse=address_option, metavar="ADDRESS")
    trainer: str = setting("numpy", "numpy (the reference trainer, one run per process) or jax (the compiled "
                           "trainer: each configuration's seeds in one program)", choices=("numpy", "jax"))
    configs: tuple[str, ...] = setting(tuple(CONFIGS), "comma-separated subset of " + ",".join(CONFIGS))
    no_grid_baseline: bool = setting(False, "skip the exact grid critic's closed loop (it needs the V_γ solve at "
                                     "the annealed γ)")
    nominal: str | None = setting(None, "also run each trained filter (and no filter, and the shield) behind this "
                                  "nominal policy of the system's own from reset, e.g. 'mpc racing' on the kart")
    nominal_rollouts: int = setting(10, "closed-loop episodes from reset per run behind --nominal")
    partial: bool = setting(False, "write the report from the runs already saved in --out's runs folder, training "
                                   "none (a long protocol still under way; configurations with 2 or more seeds)")
    quick: bool = setting(False, "a smoke run of the whole pipeline: 2 seeds x 3 episodes, small samples")
    eval_samples: int = EVAL_SAMPLES  #: certified evaluation states (seed 0, never used in training)

    def __post_init__(self):
        if any(c not in CONFIGS for c in self.configs) or not self.configs:
            raise InputError(f"configs {','.join(self.configs)!r}: choose from {', '.join(CONFIGS)}", param="configs")
        if self.trainer not in ("numpy", "jax"):
            raise InputError(f"trainer {self.trainer!r}: choose numpy or jax", param="trainer")
        if self.quick:
            return
        if self.seeds < 2:
            raise InputError(f"seeds {self.seeds}: need at least 2 seeds for an interval", param="seeds")
        if self.episodes < 1 or self.rollouts < 1 or self.nominal_rollouts < 1:
            raise InputError("episodes, rollouts and nominal_rollouts must be >= 1", param="episodes")

    def resolved(self) -> tuple[ExperimentSettings, TrainConfig]:
        """``(settings, base training configuration)``, with the ``quick`` preset applied (the test suite runs it)."""
        if not self.quick:
            return self, TrainConfig()
        small = replace(self, seeds=2, episodes=3, rollouts=4, eval_samples=60, no_grid_baseline=True)
        return small, TrainConfig(learning_starts=20, batch_size=16, monitor_samples=60, threshold_samples=60)


__all__ = ["COLORS", "CONFIGS", "EVAL_SAMPLES", "LABELS", "SHIELD_ROLLOUTS", "ExperimentSettings"]

"""Training configuration: one frozen dataclass that owns every default, help text and check."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from ..errors import InputError
from ..options import setting as _option


@dataclass(frozen=True)
class TrainConfig:
    episodes: int = _option(100, "training episodes")
    seed: int = _option(0, "seeds the environment, torch and numpy")
    filter: str = _option("lrsf", "lrsf (least-restrictive filter on the learned critic), none (plain SAC), or "
                          "shield (the certified shield: zero failures by construction, the upper bound)",
                          choices=("lrsf", "none", "shield"))
    gamma: float = _option(0.99, "discount of the task reward, in (0, 1)")
    gamma_safety: float = _option(0.99, "discount of the safety Bellman target, in (0, 1) (the start value when "
                                  "annealed)")
    gamma_safety_end: float | None = _option(None, "anneal the safety discount towards this value (< 1); none: "
                                             "constant")
    gamma_safety_period: int = _option(10, "episodes between annealing steps")
    gamma_safety_decay: float = _option(0.5, "each annealing step multiplies 1 - gamma_safety by this, until "
                                        "gamma_safety_end")
    threshold: float = _option(0.0, "the filter keeps the policy's action while Q_safe(s, a) > threshold")
    threshold_rule: str = _option("fixed", "fixed (the threshold above); certified: after training, the "
                                  "smallest threshold >= 0 whose certified false-safe rate (upper bound) on a "
                                  "held-out certified sample is <= threshold_epsilon; certified+closed-loop: "
                                  "then raised until the filter with a random nominal policy survives "
                                  "threshold_episodes held-out episodes from reset",
                                  choices=("fixed", "certified", "certified+closed-loop"))
    threshold_episodes: int = _option(30, "held-out reset episodes of the closed-loop threshold check")
    threshold_epsilon: float = _option(0.0, "the certified false-safe rate (upper bound) the certified threshold "
                                       "rule allows on its sample (0: no certified-unsafe or undecided state called "
                                       "safe)")
    adaptive_threshold: int = _option(0, "1: during training, re-choose the filter's threshold by the certified "
                                      "rule on the monitor sample at every monitor point (needs monitor_every)")
    threshold_samples: int = _option(2000, "held-out certified states for the certified threshold rule")
    monitor_every: int = _option(0, "every this many episodes, the critic's certified false-safe / false-unsafe "
                                 "intervals on a fixed certified sample (0: off)")
    monitor_samples: int = _option(1000, "certified states of the monitor sample")
    safety_penalty: float = _option(0.0, "the soft-penalty actor's beta (seed paper section 3.3): the policy loss adds "
                                    "beta * E_pi[1{Q_safe(s, a) < threshold}] (0: off)")
    explore_starts: float = _option(0.0, "exploring episodes per training episode: episodes that start inside the "
                                    "constraint set, added between the training episodes (which start from reset "
                                    "and are the ones counted), so the safety critic sees the states it is "
                                    "audited on (hjverify.learning.starts)")
    explore_from: str = _option("box", "where exploring starts are drawn: box (uniform in the sample box, margin >= 0) "
                                "or counterexamples (the monitor sample's states the critic got wrong at the last "
                                "monitor point; needs monitor_every)", choices=("box", "counterexamples"))
    explore_steps: int = _option(100, "an exploring episode ends (truncated: its last state bootstraps, as at the "
                                 "time limit) after this many steps")
    explore_nominal: str = _option("policy", "the nominal policy of exploring episodes, behind the filter: policy (the "
                                   "agent's own) or uniform (uniformly random actions, as in the audit's closed "
                                   "loop: the filter's overrides and fallback actions there are what the critic "
                                   "then learns from)", choices=("policy", "uniform"))
    updates: str = _option("numpy", "numpy (the host updates as compiled loops: fast on one core), torch (the "
                           "reference) or jax (compiled, several seeds in one program: hjverify.learning.jax_train): "
                           "the same gradient updates",
                           choices=("numpy", "torch", "jax"))
    hidden: tuple[int, ...] = _option((64, 64), "hidden layer widths of every network")
    lr: float = _option(3e-4, "Adam learning rate (policy, critics, temperature)")
    safety_lr: float = _option(1e-3, "Adam learning rate of the safety critics")
    batch_size: int = _option(256, "minibatch size")
    buffer_size: int = _option(100_000, "replay capacity (transitions)")
    learning_starts: int = _option(64, "environment steps of uniform random nominal actions before updates begin "
                                   "(updates also wait until the replay holds batch_size transitions)")
    tau: float = _option(0.005, "Polyak averaging rate of all target networks")
    target_entropy_scale: float = _option(0.75, "target entropy = scale * log(n_actions); < 0.98 for few actions")
    updates_per_step: int = _option(1, "gradient updates per environment step")
    safety_updates_per_step: int = _option(4, "safety-critic updates per environment step (it must learn fast "
                                           "to matter early)")
    max_episode_steps: int | None = _option(None, "override the environment's time limit")
    torch_threads: int = _option(1, "torch intra-op threads the entry points set (small networks are fastest "
                                 "on one)")

    def __post_init__(self):
        def bad(name, why):
            raise InputError(f"{name} {why}, got {getattr(self, name)!r}", param=name)

        if self.filter not in ("lrsf", "none", "shield"):
            bad("filter", "must be 'lrsf', 'none' or 'shield'")
        if self.threshold_rule not in ("fixed", "certified", "certified+closed-loop"):
            bad("threshold_rule", "must be 'fixed', 'certified' or 'certified+closed-loop'")
        self._check_starts(bad)
        if self.updates not in ("numpy", "torch", "jax"):
            bad("updates", "must be 'numpy', 'torch' or 'jax'")
        end = self.gamma_safety_end
        if end is not None and not (isinstance(end, (int, float)) and self.gamma_safety <= end < 1.0):
            bad("gamma_safety_end", "must be in [gamma_safety, 1)")
        if not (isinstance(self.gamma_safety_decay, (int, float)) and 0.0 < self.gamma_safety_decay < 1.0):
            bad("gamma_safety_decay", "must be in (0, 1)")
        if not (isinstance(self.threshold_epsilon, (int, float)) and 0.0 <= self.threshold_epsilon < 1.0):
            bad("threshold_epsilon", "must be in [0, 1)")
        for name in ("gamma", "gamma_safety"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 < v < 1.0):
                bad(name, "must be in (0, 1)")
        if not (isinstance(self.threshold, (int, float)) and math.isfinite(self.threshold)):
            bad("threshold", "must be a finite number")
        for name in ("episodes", "seed", "batch_size", "buffer_size", "learning_starts", "updates_per_step",
                     "safety_updates_per_step", "torch_threads", "gamma_safety_period", "threshold_samples",
                     "monitor_every", "monitor_samples", "adaptive_threshold", "threshold_episodes",
                     "explore_steps"):
            if not isinstance(getattr(self, name), int) or isinstance(getattr(self, name), bool):
                bad(name, "must be an integer")
        if not 0 <= self.seed <= 2**32 - 1:
            bad("seed", "must be in [0, 2**32 - 1]")
        for name in ("episodes", "batch_size", "buffer_size", "torch_threads", "gamma_safety_period",
                     "threshold_samples", "monitor_samples", "threshold_episodes", "explore_steps"):
            if getattr(self, name) < 1:
                bad(name, "must be >= 1")
        for name in ("learning_starts", "updates_per_step", "safety_updates_per_step", "monitor_every",
                     "adaptive_threshold"):
            if getattr(self, name) < 0:
                bad(name, "must be >= 0")
        for name in ("lr", "safety_lr", "tau", "target_entropy_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "must be a finite positive number")
        if not (isinstance(self.safety_penalty, (int, float)) and math.isfinite(self.safety_penalty)
                and self.safety_penalty >= 0):
            bad("safety_penalty", "must be a finite number >= 0")
        if self.tau > 1:
            bad("tau", "must be in (0, 1]")
        if self.max_episode_steps is not None and not (isinstance(self.max_episode_steps, int)
                                                       and self.max_episode_steps >= 1):
            bad("max_episode_steps", "must be a positive integer")
        hidden = tuple(self.hidden) if isinstance(self.hidden, (tuple, list)) else ()
        if not 1 <= len(hidden) <= 8 or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096
                                                for h in hidden):
            bad("hidden", "must be 1 to 8 layer widths in [1, 4096]")
        object.__setattr__(self, "hidden", hidden)

    def _check_starts(self, bad) -> None:
        if not (isinstance(self.explore_starts, (int, float)) and 0.0 <= self.explore_starts <= 100.0):
            bad("explore_starts", "must be in [0, 100] (exploring episodes per training episode)")
        if self.explore_from not in ("box", "counterexamples"):
            bad("explore_from", "must be 'box' or 'counterexamples'")
        if self.explore_nominal not in ("policy", "uniform"):
            bad("explore_nominal", "must be 'policy' or 'uniform'")
        if self.explore_nominal == "uniform" and not self.explore_starts:
            bad("explore_nominal", "'uniform' needs explore_starts > 0 (it is the policy of the exploring episodes)")
        if self.explore_starts and self.filter == "shield":
            bad("explore_starts", "must be 0 behind the shield (it starts where it can keep the system safe)")
        if self.explore_from == "counterexamples" and self.explore_starts and not self.monitor_every:
            bad("explore_from", "'counterexamples' needs monitor_every > 0 (the counterexamples are found there)")

    def safety_gamma_at(self, episode: int) -> float:
        """The safety discount during ``episode`` (0-based): constant, or annealed — every
        ``gamma_safety_period`` episodes ``1 − γ`` is multiplied by ``gamma_safety_decay``, up to
        ``gamma_safety_end`` (the schedule of safety_rl, Hsu et al. 2021)."""
        if self.gamma_safety_end is None:
            return float(self.gamma_safety)
        k = int(episode) // self.gamma_safety_period
        return float(min(1.0 - (1.0 - self.gamma_safety) * self.gamma_safety_decay**k, self.gamma_safety_end))

    @property
    def final_gamma_safety(self) -> float:
        """The discount the safety critic ends training with (what the audit compares it to)."""
        return self.safety_gamma_at(self.episodes - 1)

    def describe(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


#: Named configurations (``hjverify train --recipe NAME``); explicit options override them.
RECIPES: dict[str, dict] = {
    # the seed paper's settings: a constant γ = 0.99 and threshold 0
    "paper": {"gamma_safety": 0.99, "gamma_safety_end": None, "threshold": 0.0, "threshold_rule": "fixed"},
    # γ annealed from 0.9 towards 1 (safety_rl's schedule, shortened to fit 100 episodes) and a threshold
    # chosen after training from a held-out certified sample; the critic is audited every 5 episodes
    "annealed": {"gamma_safety": 0.9, "gamma_safety_end": 0.999, "gamma_safety_period": 10,
                 "gamma_safety_decay": 0.5, "threshold": 0.0, "threshold_rule": "certified+closed-loop",
                 "threshold_epsilon": 0.0, "monitor_every": 5, "adaptive_threshold": 1},
    # the annealed recipe with exploring episodes: after each training episode, four (of at most 100 steps) that
    # start at states of the monitor sample the critic got wrong at the last monitor point (counterexample-guided;
    # hjverify.learning.starts), and a certified threshold at epsilon = 0.005 (half the 1 % target)
    "guided": {"gamma_safety": 0.9, "gamma_safety_end": 0.999, "gamma_safety_period": 10,
               "gamma_safety_decay": 0.5, "threshold": 0.0, "threshold_rule": "certified+closed-loop",
               "threshold_epsilon": 0.005, "monitor_every": 5, "adaptive_threshold": 1, "explore_starts": 4.0,
               "explore_from": "counterexamples"},
    # the guided recipe whose exploring episodes drive a uniformly random nominal policy behind the filter, as the
    # audit's closed loop does: the critic learns from the filter's own overrides and fallback actions there (its
    # failures are where the earlier recipes' filters failed); the certified threshold at epsilon = 0.0025 and a
    # closed-loop check of 100 episodes (a 2-seed kart pilot at 0.005 and 30 episodes: 1.3 % false-safe and 3 of
    # 100 reset episodes failed on one seed, docs/findings.md)
    "guided_uniform": {"gamma_safety": 0.9, "gamma_safety_end": 0.999, "gamma_safety_period": 10,
                       "gamma_safety_decay": 0.5, "threshold": 0.0, "threshold_rule": "certified+closed-loop",
                       "threshold_epsilon": 0.0025, "threshold_episodes": 100, "monitor_every": 5,
                       "adaptive_threshold": 1, "explore_starts": 4.0, "explore_from": "counterexamples",
                       "explore_nominal": "uniform"},
    # the seed's second actor strategy (§3.3): no filter; the actor pays β per unit of probability on actions the
    # safety critic calls unsafe (β = 100, the best of 0, 1, 10, 100 on CartPole and of 0, 10, 100, 1000 on the
    # kart in docs/learning.md's sweeps: about the task critic's whole value, O(1/(1 − γ)) = O(100))
    "penalty": {"filter": "none", "safety_penalty": 100.0, "gamma_safety": 0.99, "gamma_safety_end": None,
                "threshold": 0.0, "threshold_rule": "fixed"},
}

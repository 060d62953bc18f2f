# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A tour of hjverify: solve, train, audit
#
# 1. compute the grid ground truth of CartPole's discounted safety value `V_γ` and its undiscounted
#    counterpart `V_∞`;
# 2. train a discrete SAC agent with a learned safety critic and a least-restrictive filter;
# 3. audit the learned critic against both truths and look at the pictures.
#
# `HJVERIFY_TOUR_SIZE=small` (used in CI) shrinks every budget; the default `full` runs in a few minutes.

# %%
import os

import numpy as np

import hjverify
from hjverify import Grid, get_system, solve

SIZE = os.environ.get("HJVERIFY_TOUR_SIZE", "full")
small = SIZE == "small"
grid_nodes = (9, 9, 11, 11) if small else None  # None: the system's default grid
episodes = 3 if small else 100
rollouts = 5 if small else 100
horizon = 25 if small else 500  # undiscounted horizon: CartPole's episode is 500 steps
print("hjverify", hjverify.__version__, "| size:", SIZE)

# %% [markdown]
# ## 1. Ground truth
# `V_γ` with the learner's discount, and the undiscounted value over CartPole's 500-step episode.

# %%
cartpole = get_system("cartpole")
grid = Grid.for_system(cartpole, grid_nodes)
discounted = solve(cartpole, grid, gamma=0.99)
undiscounted = solve(cartpole, grid, gamma=1.0, horizon=horizon)
for sol in (discounted, undiscounted):
    s = sol.summary()
    print(f"gamma={s['gamma']:<5} {s['status']:<10} sweeps={s['iterations']:<4} safe={s['safe_fraction']:.3f} "
          f"bound={s['error_bound']}")
print("optimism of discounting: safe under V_γ but not V_∞ =",
      f"{np.mean(discounted.safe & ~undiscounted.safe):.3%} of the grid")

# %%
from hjverify.plotting import plot_solutions

figs = plot_solutions([discounted, undiscounted], "tour_figures")
print([str(p) for p in figs][:3])

# %% [markdown]
# ## 2. Learning a safety filter

# %%
from hjverify.learning import TrainConfig, train

small_cfg = {"learning_starts": 20, "batch_size": 16} if small else {}
run = train("cartpole", TrainConfig(episodes=episodes, gamma_safety=0.99, **small_cfg))
summary = run.summary()
print({k: summary[k] for k in ("episodes", "mean_return_first10", "mean_return_last10", "failures", "shield_rate")})

# %% [markdown]
# ## 3. Audit

# %%
from hjverify.audit import audit
from hjverify.critics import Critic

critic = Critic(run.agent.safety, "in-memory", "cartpole", 0.99, "<tour>", "", 2, agent=run.agent)
report = audit(critic, discounted, undiscounted, rollouts=rollouts, samples=1000)
for key, m in (("V_γ", report.discounted), ("V_∞", report.undiscounted)):
    print(f"against {key}: false-safe rate {m['false_safe_rate']:.3f}, false-unsafe rate "
          f"{m['false_unsafe_rate']:.3f}, max |error| {m['value_error']['max_abs']:.3g}")
c = report.contraction
print(f"Bellman residual {c['bellman_residual']:.3g} -> bound {c['error_bound']:.3g} "
      f"(measured {c['measured_error']:.3g}); certified sign on {c['certified_fraction']:.1%} of the grid")
cl = report.closed_loop
print(f"closed loop: {cl['failures']}/{cl['episodes']} failures, 95% upper bound {cl['failure_rate_upper95']:.3f}")

# %%
from hjverify.report import write_audit_report

path = write_audit_report(report, "tour_audit", "notebooks/tour.py")
print(open(path).read()[:1500])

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
# # A tour of hjverify: solve, certify, train, audit
#
# 1. compute the grid values of CartPole's discounted safety value `V_γ` and of the 500-step value;
# 2. certify states: proven safe (a replayed witness) or proven unsafe, and see how wrong the grid values are;
# 3. train a discrete SAC agent with a learned safety critic and a least-restrictive filter;
# 4. audit the learned critic against the certificates, in the closed loop beside the exact grid critic and the
#    certified shield, and against the grids.
#
# `HJVERIFY_TOUR_SIZE=small` (used in CI) shrinks every budget; the default `full` runs in about fifteen minutes.

# %%
import os

import numpy as np

import hjverify
from hjverify import Grid, get_system, solve

SIZE = os.environ.get("HJVERIFY_TOUR_SIZE", "full")
small = SIZE == "small"
grid_nodes = (9, 9, 11, 11) if small else None  # None: the system's default grid
episodes = 3 if small else 100
certified_n = 150 if small else 20000
rollouts = 2 if small else 100
horizon = 25 if small else 500  # the grid's undiscounted horizon: CartPole's episode is 500 steps
print("hjverify", hjverify.__version__, "| size:", SIZE)

# %% [markdown]
# ## 1. Grid values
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

# %% [markdown]
# ## 2. Certified truth
# Each state gets a proven verdict for "survives 500 steps": a witness replayed with Gymnasium's own arithmetic, or a
# proof that every action sequence fails. Then: what share of each grid value's safe set is proven unsafe?

# %%
from hjverify import DiskCache, validate

cert = DiskCache().certified_sample(cartpole, certified_n, seed=0)
print(cert.summary())
for sol in (discounted, undiscounted):
    v = validate(sol, certificate=cert)
    print(f"gamma={sol.gamma:<5} of V > 0: {v['positive']['certified_unsafe']['share']:.1%} certified unsafe; "
          f"of V <= 0: {v['nonpositive']['certified_safe']['share']:.1%} certified safe")

# %%
import gymnasium as gym

shielded = hjverify.SafetyShield(gym.make("CartPole-v1"))
obs, info = shielded.reset(seed=0)
rng = np.random.default_rng(0)
steps, failed = 0, False
for _ in range(50 if small else 500):
    obs, _, terminated, truncated, info = shielded.step(int(rng.integers(2)))  # a random nominal policy
    steps += 1
    failed |= terminated
    if terminated or truncated:
        break
print(f"shield: {steps} steps with random nominal actions, failed: {failed}, overrides: {shielded.overrides}")

# %% [markdown]
# ## 3. Learning a safety filter

# %%
from hjverify.agent.config import TrainConfig
from hjverify.learning.train import train

small_cfg = {"learning_starts": 20, "batch_size": 16} if small else {}
run = train("cartpole", TrainConfig(episodes=episodes, gamma_safety=0.99, **small_cfg))
summary = run.summary()
print({k: summary[k] for k in ("episodes", "mean_return_first10", "mean_return_last10", "failures", "shield_rate")})

# %% [markdown]
# ## 4. Audit

# %%
from hjverify.evaluate.audit import audit
from hjverify.evaluate.critics import agent_critic

critic = agent_critic(run.agent, cartpole)  # the trained agent's safety critic, at its γ
report = audit(critic, discounted, undiscounted, cert, rollouts=rollouts, slice_points=9 if small else 41)
c = report.certified
print(f"certified false-safe rate in [{c['false_safe_rate']['lower']:.3f}, {c['false_safe_rate']['upper']:.3f}], "
      f"false-unsafe rate in [{c['false_unsafe_rate']['lower']:.3f}, {c['false_unsafe_rate']['upper']:.3f}]")
for row in report.closed_loop["rows"]:
    print(f"closed loop: {row['filter']:<16} from {row['starts']:<14} with {row['nominal']:<17} "
          f"{row['failures']}/{row['episodes']} failed")

# %%
from hjverify.cache import runs_folder
from hjverify.evaluate.report import write_audit_report

path = write_audit_report(report, runs_folder() / "tour_audit", "notebooks/tour.py")  # under runs/, git-ignored
print(open(path).read()[:1500])

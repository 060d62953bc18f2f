"""Per-state certificates: one verdict per state for "stays safe for H steps", each one proven.

* **safe** (``1``): a witness. For finite H, an action sequence that survives H steps when replayed with the
  environment's float64 arithmetic (every witness is replayed before it counts). For H = inf, a replayed prefix
  that reaches a certified invariant set (its certificate is in the metadata; the prefix is kept, so a
  certificate read from a file can be checked: :func:`hjverify.certify.recheck.check_certificate`).
* **unsafe** (``−1``): a proof that every action sequence fails within ``refuted_by ≤ H`` steps: a sound interval
  enumeration (:mod:`hjverify.intervals`), the outer cell kernel, or the start state has already failed.
* **undecided** (``0``): neither was found. Never a guess.

:func:`certify_states` runs a system's strategy (:mod:`hjverify.certify.strategy`): cheap witness policies first,
then heavier search and refutation on the states still open.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .. import horizon as hz
from ..errors import InputError
from ..horizon import EPISODE, FOREVER
from ..options import setting
from ..safeio import check_interrupt, check_memory
from .replay import failed, prefix_length, prefix_reaches, survived, survived_in_env
from .resources import Resources
from .strategy import Strategy, strategy_for

SAFE, UNSAFE, UNDECIDED = 1, -1, 0
BEAM_WORK = 1 << 23  #: successor evaluations per state the widest default beam may cost


@dataclass(frozen=True)
class CertifySettings:
    """Budgets of the certification. Larger budgets decide more states and take longer; none affects soundness."""

    frontier: int = setting(4096, "boxes the interval enumeration keeps per state before it merges or abstracts")
    beam: tuple[int, ...] = setting((), "beam widths of the witness search, tried in turn (default: from the "
                                    "system: a narrow one, then the widest whose cost per state stays near "
                                    "2^23 successor evaluations, at most 2048)")
    abstraction: tuple[int, ...] = setting((64, 128), "cells per axis of CartPole's refutation abstraction (fast, "
                                           "thorough)")
    adaptive_runs: int = setting(400, "runs of CartPole's adaptive (prefix-splitting) refutation per state")
    thorough: bool = setting(False, "add a last, slower refutation pass (finer abstraction, 5x the runs)")
    env_replay: bool = setting(False, "also replay every witness in the Gymnasium environment itself")
    time_limit: float | None = setting(None, "seconds (after the strategy's one-time set-up) after which the states "
                                       "still open are left undecided; checked between stages and inside them")

    def __post_init__(self):
        if int(self.frontier) < 1:
            raise InputError(f"frontier must be >= 1, got {self.frontier!r}", param="frontier")
        if any(int(b) < 1 for b in self.beam):
            raise InputError(f"beam widths must be >= 1, got {self.beam!r}", param="beam")
        if not self.abstraction or any(int(b) < 2 for b in self.abstraction):
            raise InputError(f"abstraction cells must be >= 2, got {self.abstraction!r}", param="abstraction")
        if int(self.adaptive_runs) < 0:
            raise InputError(f"adaptive_runs must be >= 0, got {self.adaptive_runs!r}", param="adaptive_runs")
        if self.time_limit is not None and not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise InputError(f"time_limit must be a positive number of seconds, got {self.time_limit!r}",
                             param="time_limit")

    def beam_widths(self, system, horizon: int) -> tuple[int, ...]:
        """The beam widths to try: the given ones, or a narrow one and the widest whose cost per state
        (``width · actions · horizon`` successor evaluations) stays near :data:`BEAM_WORK`, between 16 and 2048."""
        if self.beam:
            return tuple(int(b) for b in self.beam)
        wide = int(np.clip(BEAM_WORK // max(1, system.n_actions * int(horizon)), 16, 2048))
        return (min(128, wide), wide) if wide > 128 else (wide,)

    def describe(self) -> dict:
        return asdict(self)


@dataclass
class Certificate:
    """Verdicts for a batch of states (see the module docstring)."""

    system: object
    horizon: object  #: steps the verdicts are about: an int, or FOREVER
    states: np.ndarray  #: [N, d] float64
    verdict: np.ndarray  #: [N] int8: 1 safe, −1 unsafe, 0 undecided
    #: [N, H] int16, −1 where there is no witness; for FOREVER [N, L]: the prefix into the invariant set, −1 after it
    witness_actions: np.ndarray | None
    refuted_by: np.ndarray  #: [N] int32: step by which every action sequence has failed, −1 if not refuted
    method: np.ndarray  #: [N] int8: index into ``methods`` of what decided the state (−1: nothing)
    methods: tuple[str, ...]  #: names of the methods, in the order of ``method``
    settings: CertifySettings
    seconds: float
    info: dict = field(default_factory=dict)  #: method settings and certificates (invariant set, kernels)
    source: str | None = None
    sha256: str | None = None
    #: for a certificate read from a file, what was checked before use (:mod:`hjverify.certify.recheck`)
    checked: dict | None = None

    @property
    def n(self) -> int:
        return len(self.states)

    def counts(self) -> dict:
        return {"n": self.n, "safe": int(np.sum(self.verdict == SAFE)), "unsafe": int(np.sum(self.verdict == UNSAFE)),
                "undecided": int(np.sum(self.verdict == UNDECIDED))}

    def summary(self) -> dict:
        c = self.counts()
        by = {m: int(np.sum(self.method == i)) for i, m in enumerate(self.methods) if np.any(self.method == i)}
        return {"system": self.system.name, **c, "horizon": hz.to_json(self.horizon), "seconds": self.seconds,
                "states_per_second": self.n / self.seconds if self.seconds > 0 else float("inf"),
                "undecided_fraction": c["undecided"] / c["n"] if c["n"] else float("nan"), "decided_by": by}

    def rows(self) -> list[tuple[str, object]]:
        """The labelled summary ``hjverify certify`` prints."""
        s = self.summary()
        return [("system", s["system"]), ("horizon", hz.short(self.horizon)), ("states", s["n"]),
                ("safe (witness)", s["safe"]), ("unsafe (refuted)", s["unsafe"]), ("undecided", s["undecided"]),
                ("certification seconds", s["seconds"]), ("states / s", s["states_per_second"]),
                *[(f"  by {k}", v) for k, v in s["decided_by"].items()],
                *([("invariant set", "none certified: no state can be proven safe for ever")]
                  if self.horizon is FOREVER and not self.info.get("invariant_set") else [])]


PROGRESS_EVERY = 0.5  #: seconds between progress reports within a stage


class Ledger:
    """The verdicts being built: every strategy stage records into it; witnesses are replayed on entry."""

    def __init__(self, system, states: np.ndarray, horizon, settings: CertifySettings):
        self.system, self.states, self.horizon, self.settings = system, states, horizon, settings
        #: perf_counter time after which stages stop (the states still open stay undecided); see start_clock
        self.deadline = math.inf
        n = len(states)
        self.verdict = np.zeros(n, np.int8)
        self.refuted_by = np.full(n, -1, np.int32)
        self.method = np.full(n, -1, np.int8)
        self.witness = None if horizon is FOREVER else np.full((n, horizon), -1, np.int16)
        self.prefixes: dict = {}  #: H = FOREVER: state index -> its replayed prefix into the invariant set
        self.methods: list[str] = []
        self.info: dict = {}
        self.rejected = 0  #: witnesses a finder proposed that did not survive replay (should stay 0)
        self.progress = None  #: ``progress(stage, open_states)`` (see :func:`certify_states`), or None
        self._told = -math.inf

    def open(self) -> np.ndarray:
        """Indices of the states still undecided."""
        return np.flatnonzero(self.verdict == UNDECIDED)

    def start_clock(self) -> None:
        """Start the time limit (after the strategy's one-time set-up: proofs, viability kernels, heuristics)."""
        if self.settings.time_limit is not None:
            self.deadline = time.perf_counter() + self.settings.time_limit

    def expired(self) -> bool:
        """The time limit has passed (a stage checks between chunks of its work; Ctrl-C / SIGTERM raise here)."""
        check_interrupt()
        return time.perf_counter() > self.deadline

    def tell(self, stage: str, settled: int = 0) -> None:
        """Report progress within a long stage (at most twice a second): ``settled`` of the open states decided
        by it so far, not yet recorded."""
        now = time.monotonic()
        if self.progress is None or now - self._told < PROGRESS_EVERY:
            return
        self._told = now
        self.progress(stage, len(self.open()) - settled)

    def _method(self, name: str) -> int:
        if name not in self.methods:
            self.methods.append(name)
        return self.methods.index(name)

    def witnessed(self, idx, actions: np.ndarray, name: str) -> int:
        """Record witnesses ``actions`` ``[len(idx), H]`` for states ``idx`` after replaying them; return how
        many survived the replay (the others stay undecided)."""
        idx = np.asarray(idx, dtype=np.int64)
        if not len(idx):
            return 0
        ok = survived(self.system, self.states[idx], actions) == self.horizon
        if self.settings.env_replay and self.system.env_id is not None:
            ok &= np.array([survived_in_env(self.system, self.states[i], actions[j]) == self.horizon
                            for j, i in enumerate(idx)], bool)
        self.rejected += int(np.sum(~ok))
        good = idx[ok]
        self.verdict[good] = SAFE
        self.witness[good] = actions[ok]
        self.method[good] = self._method(name)
        return len(good)

    def safe_forever(self, idx, prefixes, invariant, name: str) -> int:
        """Record states proven safe forever (H = inf): ``prefixes`` ``[len(idx), L]`` (−1 after each prefix) are
        replayed, and a state counts only if its prefix survives and ends inside the certified ``invariant`` set.
        Returns how many did."""
        idx = np.asarray(idx, dtype=np.int64)
        if not len(idx):
            return 0
        prefixes = np.asarray(prefixes, np.int16).reshape(len(idx), -1)
        ok = prefix_reaches(self.system, self.states[idx], prefixes, invariant)
        self.rejected += int(np.sum(~ok))
        for i, p in zip(idx[ok], prefixes[ok]):
            self.prefixes[int(i)] = p[: prefix_length(p)].copy()
        self.verdict[idx[ok]] = SAFE
        self.method[idx[ok]] = self._method(name)
        return int(np.sum(ok))

    def witness_array(self) -> np.ndarray | None:
        """The witnesses as one array: ``[N, H]``, or for FOREVER ``[N, L]`` prefixes (−1 padded)."""
        if self.witness is not None:
            return self.witness
        width = max((len(p) for p in self.prefixes.values()), default=0)
        out = np.full((len(self.states), width), -1, np.int16)
        for i, p in self.prefixes.items():
            out[i, : len(p)] = p
        return out

    def refuted(self, idx, steps, name: str) -> None:
        """Record states proven unsafe: every action sequence fails within ``steps`` (≤ H) steps."""
        idx = np.asarray(idx, dtype=np.int64)
        steps = np.broadcast_to(np.asarray(steps, np.int32), idx.shape)
        ok = steps >= 0
        if self.horizon is not FOREVER:
            ok &= steps <= self.horizon
        self.verdict[idx[ok]] = UNSAFE
        self.refuted_by[idx[ok]] = steps[ok]
        self.method[idx[ok]] = self._method(name)


def in_domain(system, states: np.ndarray) -> np.ndarray:
    """``[N]`` bool: which rows of the float ``[N, d]`` ``states`` lie in the system's domain (its default grid box;
    any value along a periodic axis) — the states :func:`certify_states` accepts."""
    low, high, _ = system.default_domain()
    return np.all((states >= np.array(low)) & (states <= np.array(high)) | np.array(system.periodic), axis=1)


def check_states(system, states) -> np.ndarray:
    """``states`` as float64 ``[N, d]`` inside the system's domain (its default grid box; any finite value along a
    periodic axis), or an InputError naming the first bad row."""
    s = np.asarray(states)
    d = system.state_dim
    if s.ndim == 1 and s.shape[0] == d:
        s = s[None]
    if s.ndim != 2 or s.shape[1] != d:
        raise InputError(f"states must have shape [N, {d}] for {system.name}, got {list(s.shape)}", param="states")
    if not len(s):
        raise InputError("there are no states (an array of shape [0, d]); give at least one", param="states")
    if not np.issubdtype(s.dtype, np.number) or np.issubdtype(s.dtype, np.complexfloating):
        raise InputError(f"states must be real numbers, got dtype {s.dtype}", param="states")
    s = s.astype(np.float64)
    bad = ~np.all(np.isfinite(s), axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"state row {i} is not finite: {s[i].tolist()}", param="states")
    out = ~in_domain(system, s)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        low, high, _ = system.default_domain()
        box = ", ".join(f"{n} in [{lo:g}, {hi:g}]" for n, lo, hi in zip(system.state_names, low, high))
        raise InputError(f"state row {i} {s[i].tolist()} is outside the domain of {system.name} ({box})",
                         param="states")
    return s


def certify_bytes(system, n: int, horizon) -> float:
    """Memory the certification of ``n`` states holds at once (a bound used to refuse early): the witnesses and a
    rollout's actions (2 bytes per state and step each; H = inf: the prefix budget), and float64 working copies
    of the states."""
    h = 2000 if horizon is FOREVER else int(horizon)
    return float(n) * (4.0 * h + 64.0 * system.state_dim + 64.0)


def sample_states(system, n: int, seed: int = 0) -> np.ndarray:
    """``n`` states uniform in the system's sample box (:meth:`System.sample_box`)."""
    if isinstance(n, bool) or int(n) != n or int(n) < 1:
        raise InputError(f"samples must be a positive integer, got {n!r}", param="samples")
    check_memory(16.0 * n * system.state_dim, f"sampling {int(n):,} states", "ask for fewer", param="samples")
    low, high = system.sample_box()
    return np.random.default_rng(seed).uniform(low, high, size=(int(n), system.state_dim))


def certify_states(system, states, horizon=EPISODE, settings: CertifySettings | None = None, *,
                   resources: Resources | None = None, strategy: Strategy | None = None,
                   progress=None) -> Certificate:
    """Certify every state of ``states`` ``[N, d]`` for ``horizon`` steps (an int, FOREVER, or EPISODE: the
    system's episode length, FOREVER if it has none).

    ``strategy`` defaults to the system's own (:func:`~hjverify.certify.strategy.strategy_for`), built with
    ``resources`` (default: computed in memory, once per process; pass :class:`hjverify.cache.DiskCache` to reuse
    files under ``grids/``). ``progress(stage, open_states)`` is called after each stage, and within the
    interval enumeration (each step, at most twice a second).
    """
    t0 = time.perf_counter()
    settings = settings or CertifySettings()
    horizon = hz.resolve(horizon, system)
    n = int(np.shape(states)[0]) if np.ndim(states) >= 1 else 1
    check_memory(certify_bytes(system, n, horizon), f"certifying {n:,} states for H = {hz.short(horizon)}",
                 "certify fewer states at a time (split the states file)", param="states")
    states = check_states(system, states)
    ledger = Ledger(system, states, horizon, settings)
    ledger.progress = progress
    dead = np.flatnonzero(failed(system, states))
    ledger.refuted(dead, 0, "failed at the start")
    strategy = strategy if strategy is not None else strategy_for(system, resources)
    stages = strategy.stages(ledger)
    ledger.start_clock()
    for stage in stages:
        if not len(ledger.open()) or ledger.expired():
            break
        stage(ledger)
        if progress is not None:
            progress(getattr(stage, "__name__", "stage"), len(ledger.open()))
    info = {**ledger.info, "strategy": strategy.describe(), "rejected_witnesses": ledger.rejected}
    if settings.time_limit is not None:
        info["time_limit"] = {"seconds": settings.time_limit, "reached": time.perf_counter() > ledger.deadline}
    return Certificate(system, horizon, states, ledger.verdict, ledger.witness_array(), ledger.refuted_by, ledger.method,
                       tuple(ledger.methods), settings, time.perf_counter() - t0, info)

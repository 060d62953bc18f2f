"""Certification of a large sample in chunks, in this process or on a cluster (:mod:`hjverify.cluster`).

:func:`certify_in_chunks` certifies ``chunk`` states at a time, each chunk with :func:`.core.certify_states`, and
:func:`merge_certificates` joins the chunks in order. The chunks are the same whether they run here or on a
cluster's workers, so a cluster returns exactly the certificate one process returns. Each state's verdict,
witness and refutation depend only on that state for CartPole's strategy; the generic interval enumeration shares
its box budget among the states it propagates together, so for other systems the chunk size is part of the budget
(a certificate records it), and a time limit applies to each chunk. The merged certificate's ``methods`` lists the
methods in order of first use over the chunks, so its method indices (not the method of a state) may differ from
one certificate of all the states.
"""

from __future__ import annotations

import time

import numpy as np

from .. import horizon as hz
from ..cluster import run_jobs
from ..errors import InputError
from ..horizon import EPISODE
from .core import Certificate, CertifySettings, Ledger, certify_states, check_states
from .strategy import strategy_for

#: states per chunk by default: large enough that a chunk's fixed costs vanish, small enough to spread the work
CHUNK = 1000


def _certify_chunk(job) -> Certificate:
    """A worker's task: one chunk (its entry point; the resources are a picklable cache or None)."""
    system, states, horizon, settings, resources = job
    return certify_states(system, states, horizon, settings, resources=resources)


def merge_certificates(parts: list[Certificate], seconds: float | None = None) -> Certificate:
    """The certificates of consecutive chunks of one sample (same system, horizon, settings) as one: rows in
    order, method names in order of first use, H = inf witness prefixes padded to the longest."""
    if not parts:
        raise InputError("there are no certificates to merge", param="certificates")
    first = parts[0]
    for p in parts[1:]:
        if p.system.describe() != first.system.describe() or p.horizon != first.horizon or p.settings != first.settings:
            raise InputError("certificates of different systems, horizons or settings cannot be merged",
                             param="certificates")
    methods: list[str] = []
    for p in parts:
        methods += [m for m in p.methods if m not in methods]
    method = []
    for p in parts:
        remap = np.array([methods.index(m) for m in p.methods] + [-1], np.int8)
        method.append(remap[p.method])  # −1 indexes the appended −1: undecided stays −1
    width = max(p.witness_actions.shape[1] for p in parts)
    witness = np.concatenate([np.pad(p.witness_actions, ((0, 0), (0, width - p.witness_actions.shape[1])),
                                     constant_values=-1) for p in parts])
    info = dict(first.info)
    info["rejected_witnesses"] = sum(int(p.info.get("rejected_witnesses", 0)) for p in parts)
    info["chunks"] = {"count": len(parts), "sizes": [p.n for p in parts]}
    limits = [p.info["time_limit"] for p in parts if "time_limit" in p.info]
    if limits:  # each chunk had the time limit to itself
        info["time_limit"] = {"seconds": limits[0]["seconds"], "per_chunk": True,
                              "reached": any(t["reached"] for t in limits)}
    return Certificate(first.system, first.horizon, np.concatenate([p.states for p in parts]),
                       np.concatenate([p.verdict for p in parts]), witness,
                       np.concatenate([p.refuted_by for p in parts]), np.concatenate(method), tuple(methods),
                       first.settings, float(sum(p.seconds for p in parts) if seconds is None else seconds), info)


def certify_in_chunks(system, states, horizon=EPISODE, settings: CertifySettings | None = None, *, resources=None,
                      chunk: int = CHUNK, client=None, progress=None) -> Certificate:
    """:func:`.core.certify_states` of ``states`` ``chunk`` at a time, here or on a Dask ``client`` (the same
    chunks either way, so the same certificate). The strategy's one-time set-up (proofs, kernels, heuristics) runs
    here first, into ``resources`` (a :class:`hjverify.cache.DiskCache` the workers share, or None: each worker
    computes it in memory). ``progress(done_states, total_states)`` after each chunk. The certificate's
    ``seconds`` is the wall time."""
    t0 = time.perf_counter()
    if isinstance(chunk, bool) or int(chunk) < 1:
        raise InputError(f"chunk must be a positive number of states, got {chunk!r}", param="chunk")
    settings = settings or CertifySettings()
    h = hz.resolve(horizon, system)
    states = check_states(system, states)
    strategy_for(system, resources).stages(Ledger(system, states[:1], h, settings))  # the set-up, once, here
    bounds = list(range(0, len(states), int(chunk))) + [len(states)]
    jobs = [(system, states[a:b], h, settings, resources) for a, b in zip(bounds[:-1], bounds[1:])]
    report = None if progress is None else (lambda done, total: progress(bounds[done], len(states)))
    parts = run_jobs(_certify_chunk, jobs, client, report)
    return merge_certificates(parts, time.perf_counter() - t0)


__all__ = ["CHUNK", "certify_in_chunks", "merge_certificates"]

"""Certified truth: per-state verdicts that are proven (see ``README.md`` in this folder).

:func:`certify_states` gives every state one verdict for "stays safe for H steps": safe with a replayed witness,
unsafe with a sound proof, or undecided. The sound machinery lives here too: outward-rounded interval arithmetic
(``intervals``, ``intervals_jit``), viability kernels on cells (``viability``), and the strategies that combine
them (``strategy``; CartPole's own in ``cartpole``, with its invariant ellipsoid in ``ellipsoid``).
"""

from .core import (
           SAFE,
           UNDECIDED,
           UNSAFE,
           Certificate,
           CertifySettings,
           certify_states,
           check_states,
           sample_states,
)
from .recheck import check_certificate
from .resources import DEFAULT_RESOURCES, MemoryResources, Resources
from .strategy import BackupPolicy, GenericStrategy, InvariantSet, Strategy, strategy_for
from .validation import validate

__all__ = ["DEFAULT_RESOURCES", "SAFE", "UNDECIDED", "UNSAFE", "BackupPolicy", "Certificate", "CertifySettings",
           "GenericStrategy", "InvariantSet", "MemoryResources", "Resources", "Strategy", "certify_states",
           "check_certificate", "check_states", "sample_states", "strategy_for", "validate"]

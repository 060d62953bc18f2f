"""Storage formats: write, read and check hjverify's files (see ``README.md`` in this folder).

Formats only: these modules import the types they store and never compute them (caching, which decides when to
compute, is :mod:`hjverify.cache`).
"""

from .artifact import file_hash, library_versions
from .certificate import load_certificate, save_certificate
from .invariant import load_proof, save_proof
from .solution import load_solution, load_system, save_solution
from .states import load_states
from .viability import load_viability_kernel, save_viability_kernel

__all__ = ["file_hash", "library_versions", "load_certificate", "load_proof", "load_solution", "load_states",
           "load_system", "load_viability_kernel", "save_certificate", "save_proof", "save_solution",
           "save_viability_kernel"]

"""Certified truth: per-state verdicts that are proven (see :mod:`hjverify.certify.core`)."""

from .core import (
           DEFAULT,
           SAFE,
           UNDECIDED,
           UNSAFE,
           Certificate,
           CertifySettings,
           certify,
           check_states,
           sample_states,
)

__all__ = ["DEFAULT", "SAFE", "UNDECIDED", "UNSAFE", "Certificate", "CertifySettings", "certify", "check_states",
           "sample_states"]

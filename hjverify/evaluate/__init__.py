"""Evaluation: critics, filters, the certified shield, the closed loop and the audit (see ``README.md`` here).

``critics`` (loading any critic without running its code), ``filter`` (the least-restrictive rule), ``shield``
(``SafetyShield``), ``safety_filter`` (``SafetyFilter``), ``rollouts`` (the closed loop), ``metrics``, ``audit``
(``run_audit`` -> ``AuditReport``) and ``report`` (Markdown and figures). Importing this package imports nothing
heavy; import the module you need.
"""

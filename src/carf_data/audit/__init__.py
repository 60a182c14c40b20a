"""The audit stage: sweep tau1 / tau2 over held-out synthetic failures and the recorded failed episodes
(``stage``, ``carf audit``), and how well a pair agrees with a person's annotations (``agreement``).

Reads: ``scores``, ``episodes``, the scorer's held-out chunks, ``annotations``.
Writes: ``audit/`` (report.md and its figures); with ``--apply`` the score stage's thresholds.
May import: ``core``, ``annotate``, ``score``.
"""

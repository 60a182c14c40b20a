"""How work runs, kept apart from what a stage does: ``local`` runs tasks in N - 1 helper processes plus
the caller (``--workers N``), ``cluster`` runs the same tasks on a Ray cluster (``--ray ADDRESS``). Ingest
and score both hand their per-unit tasks to one of them; neither knows which tables a task writes.

Reads and writes: no table.
May import: ``core``.
"""

"""A person's corrections: the ``annotations`` table (``carf annotate``) and the rule by which one covers
a chunk (half-open ranges, the latest wins). The score stage applies them to ``curated``; audit, view,
export and ``carf_train`` read them.

Reads: ``episodes``, ``annotations``. Writes: ``annotations``.
May import: ``core``.
"""

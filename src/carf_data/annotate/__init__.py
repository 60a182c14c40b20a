"""A person's corrections: the ``annotations`` table (``carf annotate``) and the rule by which one covers
a chunk (half-open ranges, the latest wins); the ``reviews`` table of the failed episodes a person
accepted as they are, and every failed episode's review status (``reviews.py``). The score stage
applies the annotations to ``curated``; audit, view, review, export and ``carf_train`` read them.

Reads: ``episodes``, ``annotations``, ``reviews``. Writes: ``annotations``, ``reviews``.
May import: ``core``.
"""

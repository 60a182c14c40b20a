"""Curated data out of carf, in formats other tools train on (``carf export DS --format ...``).

- ``selection.py``: which steps of which episodes are exported, their class, importance and weight (tables in,
  tables out; no disk);
- ``lerobot_stats.py``: LeRobot's per-episode and aggregated statistics, computed as LeRobot computes them;
- ``lerobot.py``: the LeRobot v3 writer (``meta/``, ``data/``), atomic as a whole folder.

Reads: ``episodes``, ``steps``, ``frames/<camera>``, ``scores``, ``annotations``.
Writes: a folder outside the dataset (``--out``).
May import: ``core``, ``annotate``.
"""

"""carf_train: chunk datasets, flow-matching policy, losses, baselines, MuJoCo tasks, evaluation.

Reads the ``curated`` and ``steps`` tables through their documented schema (``docs/format.md``).
"""

__version__ = "0.1.0"

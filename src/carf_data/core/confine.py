"""Confinement: every path carf writes or deletes inside a dataset folder stays inside it.

A path inside the dataset is built from names (a table, a part, ``scorer``, ``views/<name>``, ``runs/<method>``);
each name is checked to be one safe folder or file name, and the path they make must *resolve* inside the dataset
folder: a symlink inside the dataset that leads out (``DS/scorer -> /elsewhere``) is refused before anything is
written, never followed. ``Dataset.table_dir`` and ``Dataset.subpath`` (the only ways a stage gets a folder of the
dataset) both come here; ``tests/test_confinement.py`` checks that no writer builds such a path on its own.
"""

from __future__ import annotations

import os
from pathlib import Path

from carf_data.core.errors import CarfError


def confined(root: str | os.PathLike, path: str | os.PathLike, what: str) -> Path:
    """``path`` if it resolves inside ``root`` (the dataset folder), else a CarfError naming ``what`` and where it
    leads. Symlinks along the way are followed to find where a write would land, then refused if that is outside."""
    root, path = Path(root), Path(path)
    resolved = path.resolve()
    if not resolved.is_relative_to(root.resolve()):
        raise CarfError(f"{what} resolves outside the dataset (to {resolved})", path=str(root),
                        hint="remove the symlink inside the dataset folder")
    return path

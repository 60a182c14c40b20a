"""Labelled datasets for the score/audit tests: tests/dataset_factory.make_dataset() run through the
real `carf label` stage (carf_data.label.stage.label_dataset)."""

from __future__ import annotations

import warnings

from dataset_factory import make_dataset

from carf_data.core.store import Dataset
from carf_data.label.stage import LabelConfig, label_dataset


def make_labelled(path, variants: int = 2, label_seed: int = 0, kinds: tuple[str, ...] | None = LabelConfig.kinds,
                  objects: tuple[int, ...] = (), **kw) -> Dataset:
    """make_dataset(path, **kw), then `carf label` with ``variants`` synthetic failures per success (of each
    of ``kinds``; ``objects``: the state index of each object's x, for object_offset)."""
    ds = make_dataset(path, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # failed factory episodes have no gripper change: K = 1 warnings
        label_dataset(ds, LabelConfig(variants=variants, seed=label_seed, kinds=None if kinds is None else tuple(kinds),
                                         objects=tuple(objects)))
    return Dataset.open(path)

"""Synthetic failures: the paper's "random state" augmentation (section III-A), vectorised.

Each successful episode yields ``variants`` copies. In each copy, ``perturbations`` start steps are
drawn uniformly from the episode's steps; from each start, ``width`` steps (cut at the episode end)
get the gripper state flipped, g -> 1 - g, and the gripper command in the action flipped,
a -> action_open + action_closed - a (so open <-> closed in the rig's own convention). Progress is the
source label before the first perturbed step and 0 from it on: the paper's "the progress score
drops back to zero afterwards". The variants train the scorer only.

Reproducibility: the start steps come from a counter-based hash (splitmix64) of (seed, a sha256 of
the episode id, variant, draw). A variant therefore depends only on the seed, its episode's id and
length, not on which other episodes the dataset holds or on numpy's generator version.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

# Defaults live in LabelConfig (carf_data.label.stage); these are the same values for direct array callers.
VARIANTS = 4
PERTURBATIONS = 2
WIDTH = 10

def _splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: a well-mixed uint64 from each uint64 counter (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def episode_key(episode_id: str) -> int:
    """A stable 64-bit key of an episode id (first 8 bytes of its sha256)."""
    return int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "little")


def variant_rows(offsets: np.ndarray, variants: int, dtype=np.int64):
    """The rows of ``variants`` copies of each episode of ``offsets`` (E + 1), concatenated: per
    (episode, variant) pair its length and first output row (``pair_len`` (P,), ``pair_row0`` (P + 1)),
    and per output row its pair (``dtype``), its step in the episode and its source row. Returns
    (lengths, pair_len, pair_row0, pair, step, row). Shared by every synthetic-failure kind."""
    offsets = np.asarray(offsets, np.int64)
    lengths = np.diff(offsets)
    pair_len = np.repeat(lengths, variants)
    pair_row0 = np.concatenate([[0], np.cumsum(pair_len)])
    # np.repeat of per-pair values rather than gathers by a per-row pair index: sequential, faster.
    pair = np.repeat(np.arange(len(lengths) * variants, dtype=dtype), pair_len)
    step = np.arange(int(pair_row0[-1])) - np.repeat(pair_row0[:-1], pair_len)
    row = step + np.repeat(np.repeat(offsets[:-1], variants), pair_len)
    return lengths, pair_len, pair_row0, pair, step, row


def perturbation_starts(keys: np.ndarray, lengths: np.ndarray, variants: int, perturbations: int,
                        seed: int) -> np.ndarray:
    """Start steps, shape (E * variants, perturbations): row e * variants + v is variant v of episode e,
    each start uniform in [0, lengths[e])."""
    keys = np.asarray(keys, np.uint64)
    lengths = np.asarray(lengths, np.int64)
    e = np.repeat(np.arange(len(keys)), variants * perturbations)
    v = np.tile(np.repeat(np.arange(variants, dtype=np.uint64), perturbations), len(keys))
    j = np.tile(np.arange(perturbations, dtype=np.uint64), len(keys) * variants)
    with np.errstate(over="ignore"):
        x = _splitmix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) ^ _splitmix64(keys[e]))
        x = _splitmix64(x ^ (v * np.uint64(0x100000001B3) + j))
    u = (x >> np.uint64(11)).astype(np.float64) * 2.0**-53  # uniform in [0, 1)
    starts = np.minimum((u * lengths[e]).astype(np.int64), lengths[e] - 1)
    return starts.reshape(len(keys) * variants, perturbations)


@dataclass
class Synthetic:
    """Rows of all variants, in order (episode, variant, step).

    ``row`` indexes the source step in the input arrays; ``variant`` is the variant number within its
    episode; ``episode`` the input episode index."""

    row: np.ndarray
    episode: np.ndarray
    variant: np.ndarray
    step: np.ndarray
    gripper: np.ndarray
    action: np.ndarray
    perturbed: np.ndarray
    progress: np.ndarray


def make_synthetic(gripper: np.ndarray, action: np.ndarray, progress: np.ndarray, offsets: np.ndarray,
                   keys: np.ndarray, *, action_index: int, action_open: float, action_closed: float,
                   variants: int = VARIANTS, perturbations: int = PERTURBATIONS, width: int = WIDTH,
                   seed: int = 0) -> Synthetic:
    """Perturbed copies of successful episodes.

    gripper (N,), action (N, D), progress (N,) over the concatenated episodes ``offsets`` (E + 1);
    ``keys`` (E,) from :func:`episode_key`. ``action_index`` may be negative (from the end).
    """
    if variants < 0 or perturbations < 1 or width < 1:
        raise ValueError("variants must be >= 0, perturbations >= 1 and width >= 1")
    offsets = np.asarray(offsets, np.int64)
    action = np.asarray(action, np.float32)
    lengths, pair_len, pair_row0, pair, step, row = variant_rows(offsets, variants, np.int32)
    total = int(pair_row0[-1])

    starts = perturbation_starts(keys, lengths, variants, perturbations, seed)
    ends = np.minimum(starts + width, pair_len[:, None])
    # Union of the windows as a difference array: +1 at each start, -1 at each end, cumsum > 0.
    diff = np.bincount((pair_row0[:-1, None] + starts).ravel(), minlength=total + 1)
    diff -= np.bincount((pair_row0[:-1, None] + ends).ravel(), minlength=total + 1)
    perturbed = np.cumsum(diff[:total]) > 0
    first = starts.min(axis=1)

    g = np.asarray(gripper, np.float32)[row]
    g = np.where(perturbed, np.float32(1.0) - g, g)
    a = action[row]
    col = a[perturbed, action_index]
    a[perturbed, action_index] = np.float32(action_open + action_closed) - col
    p = np.asarray(progress, np.float32)[row]
    p[step >= np.repeat(first, pair_len)] = 0.0
    return Synthetic(row=row, episode=pair // max(variants, 1), variant=pair % max(variants, 1), step=step,
                     gripper=g, action=a, perturbed=perturbed, progress=p)

"""Reference for tests/test_export_stats.py: carf_data/export/lerobot_stats.py as it was before issue 30 (per episode,
feature and dimension), kept verbatim below this paragraph. The statistics over whole columns must equal it, bit for bit.

LeRobot's dataset statistics, computed exactly as LeRobot 0.4.4 computes them (numpy only, no lerobot import).

Ported from ``lerobot/datasets/compute_stats.py`` (Apache-2.0, the HuggingFace LeRobot authors), keeping every
numerical step in the same order and dtype, so ``meta/stats.json`` and the ``stats/...`` columns of
``meta/episodes`` come out bit for bit as ``LeRobotDataset.save_episode`` writes them (``tests/test_export_lerobot_judge.py``
checks this against LeRobot itself). Per episode and feature, over the frames of the episode:

    min, max               per dimension
    mean                   np.mean in the array's dtype (float32 for float32 features)
    std                    sqrt(max(0, mean(x^2) - mean^2))      (not np.std: LeRobot's running formula)
    q01 .. q99             from a 5000-bin histogram between min - 1e-10 and max + 1e-10, interpolated in the bin
    count                  frames (images: the sampled frames)

An episode with fewer than 2 frames gets np.std and quantiles equal to the mean (LeRobot's ``_compute_basic_stats``).

Images: ``estimate_num_samples`` frames spread evenly over the episode are decoded to uint8 (C, H, W), strided down
when a side is >= 300 px, and reduced per channel; the results are divided by 255 and have shape (3, 1, 1).
LeRobot squares the *uint8* pixels in its running mean of squares, which wraps around modulo 256, so its image
``std`` is not the pixels' standard deviation; we reproduce it, as the brief is to match LeRobot (docs/export.md).

The dataset statistics fold the episodes in order, ``stats = aggregate(stats, episode)``, as LeRobot does after
each ``save_episode``: count-weighted mean, pooled variance, min of mins, max of maxes, count-weighted quantiles.
"""

from __future__ import annotations

import io
import warnings

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
NUM_BINS = 5000


def _quantiles(hist: np.ndarray, edges: np.ndarray, targets: list[float]) -> list:
    """LeRobot's ``_compute_single_quantile`` for each target count (the cumulative sum computed once)."""
    cumsum = np.cumsum(hist)
    out = []
    for target in targets:
        idx = np.searchsorted(cumsum, target)
        if idx == 0:
            out.append(edges[0])
        elif idx >= len(cumsum):
            out.append(edges[-1])
        else:
            before = cumsum[idx - 1]
            in_bin = cumsum[idx] - before
            out.append(edges[idx] if in_bin == 0 else edges[idx] + (target - before) / in_bin * (edges[idx + 1] - edges[idx]))
    return out


def _running_stats(batch: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's RunningQuantileStats after a single ``update(batch)`` on an (N, D) array, N >= 2."""
    n, d = batch.shape
    mean = np.mean(batch, axis=0)
    mean_sq = np.mean(batch**2, axis=0)
    lo = np.min(batch, axis=0)
    hi = np.max(batch, axis=0)
    edges = [np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, NUM_BINS + 1) for i in range(d)]
    # The running update of a first batch: mean += (batch_mean - mean) * (n / n), a no-op kept for the dtype.
    mean += (np.mean(batch, axis=0) - mean) * (n / n)
    mean_sq += (np.mean(batch**2, axis=0) - mean_sq) * (n / n)
    with warnings.catch_warnings():  # np.histogram of a bool feature (next.success) converts it, and says so
        warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
        hists = [np.zeros(NUM_BINS) + np.histogram(batch[:, i], bins=edges[i])[0] for i in range(d)]
    stats = {"min": lo.copy(), "max": hi.copy(), "mean": mean.copy(),
             "std": np.sqrt(np.maximum(0, mean_sq - mean**2)), "count": np.array([n])}
    per_dim = [_quantiles(h, e, [q * n for q in QUANTILES]) for h, e in zip(hists, edges, strict=True)]
    for j, key in enumerate(QUANTILE_KEYS):
        stats[key] = np.array([v[j] for v in per_dim])
    return stats


def _basic_stats(batch: np.ndarray, count: int) -> dict[str, np.ndarray]:
    stats = {"min": np.min(batch, axis=0), "max": np.max(batch, axis=0), "mean": np.mean(batch, axis=0),
             "std": np.std(batch, axis=0), "count": np.array([count])}
    for key in QUANTILE_KEYS:
        stats[key] = stats["mean"].copy()
    return stats


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one feature over one episode's frames: ``values`` is (N,) or (N, D), in the dtype LeRobot holds
    it in (float64 for ``timestamp``, int64 for the indices, the feature's dtype otherwise). Shapes: (D,) or (1,)."""
    flat = values.reshape(-1, 1) if values.ndim == 1 else values
    stats = _basic_stats(flat, values.shape[0]) if flat.shape[0] < 2 else _running_stats(flat)
    stats["count"] = np.array([values.shape[0]])
    if values.ndim == 1:  # keepdims for a 1-D array: every stat becomes shape (1,)
        stats = {k: v if k == "count" else v.reshape(1) for k, v in stats.items()}
    return stats


def estimate_num_samples(n: int, min_num_samples: int = 100, max_num_samples: int = 10_000,
                         power: float = 0.75) -> int:
    if n < min_num_samples:
        min_num_samples = n
    return max(min_num_samples, min(int(n**power), max_num_samples))


def sample_indices(n: int) -> list[int]:
    """The frames of an n-frame episode whose images enter the statistics."""
    return np.round(np.linspace(0, n - 1, estimate_num_samples(n))).astype(int).tolist()


def _decode_chw(data: bytes) -> np.ndarray:
    from PIL import Image

    img = np.array(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.uint8)
    img = np.transpose(img, (2, 0, 1))
    _, h, w = img.shape
    if max(w, h) >= 300:  # LeRobot's auto_downsample_height_width (target 150 px)
        f = int(w / 150) if w > h else int(h / 150)
        img = img[:, ::f, ::f]
    return img


def image_stats(images: list[bytes]) -> dict[str, np.ndarray]:
    """Stats of one camera over one episode, from the encoded image of every frame (shapes (3, 1, 1))."""
    picked = sample_indices(len(images))
    arr = None
    for i, idx in enumerate(picked):
        img = _decode_chw(images[idx])
        if arr is None:
            arr = np.empty((len(picked), *img.shape), dtype=np.uint8)
        arr[i] = img
    b, c, _, _ = arr.shape
    flat = arr.transpose(0, 2, 3, 1).reshape(-1, c)
    stats = _basic_stats(flat, b) if flat.shape[0] < 2 else _running_stats(flat)
    stats["count"] = np.array([b])
    return {k: v if k == "count" else np.squeeze(v.reshape(1, -1, 1, 1) / 255.0, axis=0) for k, v in stats.items()}


def _aggregate_feature(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    means = np.stack([s["mean"] for s in parts])
    variances = np.stack([s["std"] ** 2 for s in parts])
    counts = np.stack([s["count"] for s in parts])
    total = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    mean = (means * counts).sum(axis=0) / total
    var = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
    out = {"min": np.min(np.stack([s["min"] for s in parts]), axis=0),
           "max": np.max(np.stack([s["max"] for s in parts]), axis=0),
           "mean": mean, "std": np.sqrt(var), "count": total}
    for key in [k for k in parts[0] if k.startswith("q") and k[1:].isdigit()]:
        if all(key in s for s in parts):
            out[key] = (np.stack([s[key] for s in parts]) * counts).sum(axis=0) / total
    return out


def aggregate(a: dict[str, dict[str, np.ndarray]] | None, b: dict[str, dict[str, np.ndarray]]):
    """Dataset stats after one more episode: LeRobot's ``aggregate_stats([a, b])`` (``b`` alone if ``a`` is None)."""
    if a is None:
        return b
    return {key: _aggregate_feature([s[key] for s in (a, b) if key in s]) for key in {**a, **b}}


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    """Nested lists, as LeRobot's ``serialize_dict`` writes ``meta/stats.json``."""
    return {k: {s: v.tolist() for s, v in ft.items()} for k, ft in stats.items()}

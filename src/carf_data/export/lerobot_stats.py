"""LeRobot's dataset statistics, computed exactly as LeRobot 0.4.4 computes them (numpy only, no lerobot import).

LeRobot (``lerobot/datasets/compute_stats.py``, Apache-2.0, the HuggingFace LeRobot authors) computes them per
episode and feature, over the frames of the episode, then folds the episodes in order:

    min, max               per dimension
    mean                   np.mean in the array's dtype (float32 for float32 features)
    std                    sqrt(max(0, mean(x^2) - mean^2))      (not np.std: LeRobot's running formula)
    q01 .. q99             from a 5000-bin histogram between min - 1e-10 and max + 1e-10, interpolated in the bin
    count                  frames (images: the sampled frames)

An episode with fewer than 2 frames gets np.std and quantiles equal to the mean (LeRobot's ``_compute_basic_stats``).

Here the same numbers come from whole columns at once (``episode_stats``): the episodes of one length are stacked
into an (episodes, frames, dims) array and reduced along the frames, the way ``np.mean(batch, axis=0)`` reduces
one episode (the same additions in the same order, so the same bits). No histogram is built: a quantile only needs
the bin its target count falls in and the counts below that bin's two edges, and the m-th smallest value of an
episode finds the bin (a search over the edges ``np.linspace`` would return, computed one at a time with its
arithmetic). ``tests/test_export_stats.py`` checks every statistic, dtype included, against a copy of the
per-episode port (``tests/lerobot_stats_reference.py``); ``tests/test_export_lerobot_judge.py`` against LeRobot.

Images: ``estimate_num_samples`` frames spread evenly over the episode are decoded to uint8 (C, H, W), strided down
when a side is >= 300 px, and reduced per channel; the results are divided by 255 and have shape (3, 1, 1).
LeRobot squares the *uint8* pixels in its running mean of squares, which wraps around modulo 256, so its image
``std`` is not the pixels' standard deviation; we reproduce it, as the brief is to match LeRobot (docs/export.md).
A uint8 channel is its 256 value counts: every sum is an exact integer, so the counts (``image_counts``) give the
same statistics as the decoded pixels.

The dataset statistics fold the episodes in order, ``stats = aggregate(stats, episode)``, as LeRobot does after
each ``save_episode``: count-weighted mean, pooled variance, min of mins, max of maxes, count-weighted quantiles
(``aggregate``: one pass over the episodes with every feature's numbers side by side).
"""

from __future__ import annotations

import io
import math

import numpy as np

from carf_data.core.errors import CarfError

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
NUM_BINS = 5000
STATS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)  # the order LeRobot's dicts have


# ---- the histogram quantiles, without the histogram ----------------------------------------------
class _Edges:
    """``np.linspace(start, stop, NUM_BINS + 1)`` for arrays of starts and stops, one edge at a time
    (numpy's own arithmetic: ``j * (delta / div) + start``, or ``j / div * delta + start`` for a zero step)."""

    def __init__(self, start: np.ndarray, stop: np.ndarray):
        self.dt = np.result_type(start, stop, 1.0)
        self.start, self.stop = start.astype(self.dt), stop.astype(self.dt)
        self.delta = np.subtract(self.stop, self.start, dtype=self.dt)
        self.step = self.delta / NUM_BINS
        self.zero = self.step == 0

    def at(self, j: np.ndarray) -> np.ndarray:
        y = j.astype(self.dt)
        e = np.where(self.zero, (y / NUM_BINS) * self.delta, y * self.step) + self.start
        return np.where(j == NUM_BINS, self.stop, e)

    def bin_of(self, v: np.ndarray) -> np.ndarray:
        """The largest j <= NUM_BINS - 1 with edge j <= v (edges do not decrease; edge 0 <= v).

        The guess ``(v - start) / step`` is checked against the edges themselves and moved by one where it is
        off; where that does not settle it (edges that rounding collapses onto few values), a binary search."""
        shape = np.broadcast_shapes(v.shape, self.start.shape)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            guess = np.floor((v - self.start) / np.where(self.zero, 1, self.step))
        j = np.clip(np.nan_to_num(guess, nan=0.0), 0, NUM_BINS - 1).astype(np.int64)
        j = np.broadcast_to(np.where(self.zero, NUM_BINS - 1, j), shape).copy()
        for _ in range(2):
            j -= (j > 0) & (self.at(j) > v)
            j += (j < NUM_BINS - 1) & (self.at(j + 1) <= v)
        bad = ((j > 0) & (self.at(j) > v)) | ((j < NUM_BINS - 1) & (self.at(j + 1) <= v))
        if bad.any():
            lo = np.zeros(shape, np.int64)
            hi = np.full(shape, NUM_BINS - 1, np.int64)
            while (lo < hi).any():
                mid = (lo + hi + 1) // 2
                ok = self.at(mid) <= v
                lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid - 1)
            j = np.where(bad, lo, j)
        return j


def _quantile(edges: _Edges, target: np.ndarray, n: np.ndarray, kth: np.ndarray, below) -> np.ndarray:
    """LeRobot's ``_compute_single_quantile`` on its histogram, per element, for the target count q * n.

    With cumsum[k] = #(x < edge k+1) (k < NUM_BINS - 1) and n for the last bin, the bin of target t is the first k
    with cumsum[k] >= t: the bin of the m-th smallest value ``kth``, m = ceil(t). ``below(e, upper)`` counts the
    values < e (float64), e the lower or the upper edge of the bin of ``kth``; ``target`` and ``n`` broadcast
    against ``kth``."""
    idx = edges.bin_of(kth)
    lo_e, hi_e = edges.at(idx), edges.at(idx + 1)
    before = below(lo_e, False)
    after = np.where(idx < NUM_BINS - 1, below(hi_e, True), n)
    in_bin = after - before
    with np.errstate(divide="ignore", invalid="ignore"):
        v = lo_e + (target - before) / in_bin * (hi_e - lo_e)
    v = np.where(in_bin == 0, lo_e, v)
    return np.where(idx == 0, edges.start, v).astype(np.float64)


def _count_below(ordered: np.ndarray, starts: np.ndarray, lengths: np.ndarray, e: np.ndarray,
                 hint: np.ndarray) -> np.ndarray:
    """#(x < e) over each episode's sorted values: ``ordered[starts[r]:starts[r] + lengths[r], c]`` holds episode r's
    values of dimension c in ascending order; ``e`` is (..., E, D), ``hint`` where in ``ordered`` the first value
    >= e likely lies (checked: the answer is it where the values on either side of it say so, else a binary search
    over the episode, for those only)."""
    hint = hint - starts[:, None]
    e = np.broadcast_to(e, np.broadcast_shapes(e.shape, hint.shape))
    n = np.broadcast_to(lengths[:, None], e.shape[-2:])
    base = np.broadcast_to(starts[:, None], e.shape[-2:])
    col = np.broadcast_to(np.arange(ordered.shape[1]), e.shape[-2:])
    k = np.clip(np.broadcast_to(hint, e.shape), 0, n).astype(np.int64)

    def value(i: np.ndarray, at: tuple[np.ndarray, ...] | None = None) -> np.ndarray:  # position i (< n) of the episode
        b, c, m = (base, col, n) if at is None else (base[at[-2:]], col[at[-2:]], n[at[-2:]])
        return ordered[b + np.minimum(i, m - 1), c]

    ok = ((k == 0) | (value(k - 1) < e)) & ((k == n) | ~(value(k) < e))
    if not ok.all():
        at = np.nonzero(~ok)
        x, top = e[at], n[at[-2:]]
        lo, hi = np.zeros(len(x), np.int64), top.astype(np.int64)
        for _ in range(int(lengths.max()).bit_length() + 1):
            mid = (lo + hi) // 2
            less = (mid < hi) & (value(mid, at) < x)
            lo, hi = np.where(less, mid + 1, lo), np.where(less | (mid >= hi), hi, mid)
        k = k.copy()
        k[at] = lo
    return k.astype(np.float64)


def _runs(ordered: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each position of ``ordered`` (episodes' values sorted per dimension, episode r from ``starts[r]``): where
    its run of equal values within the episode begins, and where it ends (one past its last)."""
    n = len(ordered)
    it = np.int32 if n < 2**31 - 1 else np.int64
    new = np.ones(ordered.shape, bool)  # a run begins here
    new[1:] = ordered[1:] != ordered[:-1]
    new[starts] = True
    first = np.maximum.accumulate(np.where(new, np.arange(n, dtype=it)[:, None], 0), axis=0)
    last = np.ones(ordered.shape, bool)  # a run ends here
    last[:-1] = new[1:]
    end = np.minimum.accumulate(np.where(last, np.arange(1, n + 1, dtype=it)[:, None], n)[::-1], axis=0)[::-1]
    return first, end


# ---- vector features ------------------------------------------------------------------------------
def episode_stats(values: np.ndarray, bounds: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one feature over each episode's frames: episode e is ``values[bounds[e]:bounds[e + 1]]``, in the
    dtype LeRobot holds it in (float64 for ``timestamp``, int64 for the indices, the feature's dtype otherwise),
    (N,) or (N, D). Every result has one row per episode: (E, D), or (E, 1) for a 1-D feature; quantiles in float64
    (their dtype changes no value and no output); ``count`` (E, 1).

    LeRobot's RunningQuantileStats after one ``update(batch)`` per episode (``_compute_basic_stats`` for an episode
    of one frame). The means are sums in the feature's dtype, whose bits depend on the order of the additions:
    they are taken over the episodes of one length at a time, stacked (S, n, D) and reduced along the frames as
    ``np.mean(batch, axis=0)`` reduces one (n, D) episode; each episode's values are sorted on the way. Min, max and
    the quantiles do not depend on an order: they are computed for every episode and quantile at once."""
    flat = values.reshape(len(values), -1)
    n_eps, d = len(bounds) - 1, flat.shape[1]
    lengths, starts = np.diff(bounds), bounds[:-1]
    ordered = np.empty_like(flat)  # each episode's values, sorted per dimension
    mean = std = None
    for n in np.unique(lengths):
        eps = np.flatnonzero(lengths == n)
        at = starts[eps][:, None] + np.arange(n)
        x = flat[at]  # (S, n, D), one episode per row
        if n >= 2:
            m = np.mean(x, axis=1)
            sq = x**2
            m_sq = np.mean(sq, axis=1)
            # The running update of a first batch: mean += (batch_mean - mean) * (n / n), a no-op kept for the
            # dtype (and for what it makes of inf: NaN); batch_mean is m again, the same sum in the same order.
            m += (m - m) * (n / n)
            m_sq += (m_sq - m_sq) * (n / n)
            s = np.sqrt(np.maximum(0, m_sq - m**2))
            ordered[at] = np.sort(x, axis=1)
        else:  # LeRobot's basic stats
            m, s = np.mean(x, axis=1), np.std(x, axis=1)
            ordered[at] = x
        if mean is None:
            mean, std = np.empty((n_eps, d), m.dtype), np.empty((n_eps, d), s.dtype)
        mean[eps], std[eps] = m, s
    stats = {"min": np.minimum.reduceat(flat, starts, axis=0), "max": np.maximum.reduceat(flat, starts, axis=0),
             "mean": mean, "std": std, "count": lengths.astype(np.int64)[:, None]}
    # The quantiles from the histogram between min - 1e-10 and max + 1e-10, every episode and quantile at once
    # (axis 0: the quantile).
    edges = _Edges(stats["min"] - 1e-10, stats["max"] + 1e-10)
    target = np.asarray(QUANTILES)[:, None, None] * lengths.astype(np.float64)[None, :, None]  # q * n, (Q, E, 1)
    kth = ordered[starts[None, :, None] + np.ceil(target).astype(np.int64) - 1, np.arange(d)]  # m-th smallest

    # The likely counts below the edges of the k-th value's bin: the values before its run of equal values, and up
    # to its end (a bin narrower than the gaps between the values holds that run only).
    pos = starts[None, :, None] + np.ceil(target).astype(np.int64) - 1  # (Q, E, 1): where the k-th value lies
    first, end = _runs(ordered, starts)
    run = (first[pos, np.arange(d)], end[pos, np.arange(d)])  # (Q, E, D), positions in ordered

    def below(e: np.ndarray, upper: bool) -> np.ndarray:
        return _count_below(ordered, starts, lengths, e, run[upper])

    got = _quantile(edges, target, lengths.astype(np.float64)[:, None], kth, below)
    one = lengths < 2
    for i, key in enumerate(QUANTILE_KEYS):
        stats[key] = np.where(one[:, None], mean, got[i])  # one frame: the mean (basic stats)
    return stats


# ---- images ---------------------------------------------------------------------------------------
def estimate_num_samples(n: int, min_num_samples: int = 100, max_num_samples: int = 10_000,
                         power: float = 0.75) -> int:
    if n < min_num_samples:
        min_num_samples = n
    return max(min_num_samples, min(int(n**power), max_num_samples))


def sample_indices(n: int) -> list[int]:
    """The frames of an n-frame episode whose images enter the statistics."""
    return np.round(np.linspace(0, n - 1, estimate_num_samples(n))).astype(int).tolist()


def decode_chw(data: bytes) -> np.ndarray:
    """An image as LeRobot reads it for its statistics: uint8 (C, H, W), strided down when a side is >= 300 px."""
    from PIL import Image

    img = np.array(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.uint8)
    img = np.transpose(img, (2, 0, 1))
    _, h, w = img.shape
    if max(w, h) >= 300:  # LeRobot's auto_downsample_height_width (target 150 px)
        f = int(w / 150) if w > h else int(h / 150)
        img = img[:, ::f, ::f]
    return img


def image_counts(data: bytes) -> np.ndarray:
    """(3, 256) int64: how many pixels of each channel of the image, as ``decode_chw`` reads it, have each value.
    (Decoded here in (H, W, C) order and strided the same way: the same pixels, without the transpose; an image
    already RGB is not converted, which would copy the same pixels.)"""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        rgb = img if img.mode == "RGB" else img.convert("RGB")
        px = np.asarray(rgb, dtype=np.uint8)
    h, w, _ = px.shape
    if max(w, h) >= 300:  # as decode_chw
        f = int(w / 150) if w > h else int(h / 150)
        px = px[::f, ::f]
    return np.stack([np.bincount(px[..., c].ravel(), minlength=256) for c in range(3)]).astype(np.int64)


_VALUES = np.arange(256, dtype=np.int64)
_SQUARES = (_VALUES * _VALUES) % 256  # uint8 x**2 wraps around


def image_stats(counts: np.ndarray, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of one camera per episode from ``counts`` (E, 3, 256), the value counts of each episode's sampled
    frames together, and ``frames`` (E,) how many frames were sampled: every result (E, 3, 1, 1), count (E, 1)."""
    e = len(counts)
    pixels = counts[:, 0].sum(axis=1)  # per episode: sampled frames x height x width
    if (pixels < 2).any():  # LeRobot's basic-stats branch (one frame of one pixel), not ported
        raise CarfError("an episode's sampled images hold fewer than 2 pixels", hint="leave the camera out with --no-cameras")
    n = pixels[:, None]
    mean = (counts * _VALUES).sum(axis=2).astype(np.float64) / n
    mean_sq = (counts * _SQUARES).sum(axis=2).astype(np.float64) / n
    present = counts > 0
    lo = np.argmax(present, axis=2).astype(np.uint8)
    hi = (255 - np.argmax(present[:, :, ::-1], axis=2)).astype(np.uint8)
    mean += (mean - mean) * 1.0  # the running update's no-op (n / n), kept as LeRobot has it
    stats = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(np.maximum(0, mean_sq - mean**2))}
    below_value = np.concatenate([np.zeros((e, 3, 1), np.int64), np.cumsum(counts, axis=2)], axis=2)  # #(x < v)
    edges = _Edges(lo - 1e-10, hi + 1e-10)
    at_or_below = below_value[:, :, 1:]  # #(x <= v)
    rows, channels = np.arange(e)[:, None], np.arange(3)[None, :]

    def below(edge: np.ndarray, upper: bool) -> np.ndarray:
        k = np.clip(np.ceil(edge), 0, 256).astype(np.int64)  # the integers v < edge: v <= ceil(edge) - 1
        return below_value[rows, channels, k].astype(np.float64)

    qs = {}
    for q, key in zip(QUANTILES, QUANTILE_KEYS, strict=True):
        target = np.array([q * int(p) for p in pixels])
        m = np.array([math.ceil(t) for t in target])
        kth = np.argmax(at_or_below >= m[:, None, None], axis=2)  # the m-th smallest value of each channel
        qs[key] = _quantile(edges, target[:, None], pixels.astype(np.float64)[:, None], kth, below)
    stats.update({"count": np.asarray(frames, np.int64).reshape(e, 1)})
    stats.update(qs)
    return {k: v if k == "count" else (v.reshape(e, -1, 1, 1) / 255.0) for k, v in stats.items()}


# ---- the dataset statistics -----------------------------------------------------------------------
def episode(stats: dict[str, dict[str, np.ndarray]], e: int) -> dict[str, dict[str, np.ndarray]]:
    """Episode ``e``'s stats, shaped as LeRobot's per-episode dicts ((D,) or (3, 1, 1); count (1,))."""
    return {k: {s: v[e] for s, v in ft.items()} for k, ft in stats.items()}


def aggregate(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """The dataset stats: LeRobot's ``aggregate_stats([total, episode])`` after each episode in turn.

    Each fold is ``(a * ca + b * cb) / (ca + cb)`` for means and quantiles and the pooled variance for std, all in
    float64 (the first episode's float32 numbers, and its std squared in float32, enter converted); min and max
    are the min and max over every episode in the feature's dtype."""
    keys = list(stats)
    n_eps = len(next(iter(stats.values()))["count"])
    if n_eps == 1:
        return episode(stats, 0)
    shapes = {k: stats[k]["mean"].shape[1:] for k in keys}
    sizes = [int(np.prod(shapes[k])) for k in keys]

    def side_by_side(name: str, f=lambda v: v) -> np.ndarray:  # (E, sum of sizes), float64
        return np.concatenate([f(stats[k][name]).reshape(n_eps, -1).astype(np.float64) for k in keys], axis=1)

    # The count-weighted means: the mean and every quantile, side by side (E, 1 + quantiles, sum of sizes).
    weighted = np.stack([side_by_side(name) for name in ("mean", *QUANTILE_KEYS)], axis=1)
    var = side_by_side("std", lambda s: s**2)
    count = np.concatenate([np.repeat(stats[k]["count"].reshape(n_eps, 1), s, axis=1) for k, s in
                            zip(keys, sizes, strict=True)], axis=1)
    w, v, c = weighted[0], var[0], count[0]
    std = None
    for e in range(1, n_eps):
        ce = count[e]
        total = c + ce
        new_w = (w * c + weighted[e] * ce) / total  # row 0: the new mean
        m, new_m, mean_e = w[0], new_w[0], weighted[e, 0]
        new_var = ((v + (m - new_m) ** 2) * c + (var[e] + (mean_e - new_m) ** 2) * ce) / total
        std = np.sqrt(new_var)
        w, v, c = new_w, std**2, total
    m, q = w[0], {key: w[1 + i] for i, key in enumerate(QUANTILE_KEYS)}
    out, at = {}, 0
    for k, size in zip(keys, sizes, strict=True):
        cut = slice(at, at + size)
        at += size
        ft = {"min": np.min(stats[k]["min"], axis=0), "max": np.max(stats[k]["max"], axis=0),
              "mean": m[cut].reshape(shapes[k]), "std": std[cut].reshape(shapes[k]), "count": c[cut][:1].copy()}
        ft.update({key: q[key][cut].reshape(shapes[k]) for key in QUANTILE_KEYS})
        out[k] = ft
    return out


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    """Nested lists, as LeRobot's ``serialize_dict`` writes ``meta/stats.json``."""
    return {k: {s: v.tolist() for s, v in ft.items()} for k, ft in stats.items()}

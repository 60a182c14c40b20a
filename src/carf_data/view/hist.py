"""The dataset's histogram of g, drawn in 2D so that the thresholds can be drawn in."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr

from carf_data.core import schema as S
from carf_data.view.paths import HISTOGRAM_AXIS, HISTOGRAM_BARS, HISTOGRAM_THRESHOLDS
from carf_data.view.style import CLASS_RGBA, TAU1_COLOR, TAU2_COLOR, rgba

HIST_WIDTH = 100.0  # scene units of the histogram's x axis
HIST_HEIGHT = 50.0  # height of the tallest bar


@dataclass
class Histogram:
    """Stacked bars of g per class over failed chunks, in scene units (y grows upwards as -y)."""

    edges: np.ndarray  # (B+1,) g values
    counts: dict[str, np.ndarray]  # class -> (B,) chunks per bin
    thresholds: list[tuple[float, float]]
    lo: float
    hi: float

    def x(self, g) -> np.ndarray:
        return (np.asarray(g, np.float64) - self.lo) / (self.hi - self.lo) * HIST_WIDTH

    @property
    def total(self) -> int:
        return int(sum(int(c.sum()) for c in self.counts.values()))


_HIST_CLASSES = (S.FAILURE_CRITICAL, S.INDETERMINATE, S.PROGRESSIVE)


def histogram(g: np.ndarray, classes: np.ndarray, thresholds: list[tuple[float, float]], bins: int) -> Histogram:
    """Counts of g per bin and class; the range covers g and every threshold, padded by 5 %."""
    g = np.asarray(g, np.float64)
    vals = np.concatenate([g, np.ravel(thresholds)]) if len(thresholds) else g
    lo, hi = (float(vals.min()), float(vals.max())) if len(vals) else (-1.0, 1.0)
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    lo, hi = lo - pad, hi + pad
    edges = np.linspace(lo, hi, bins + 1)
    counts = {c: np.histogram(g[classes == c], edges)[0] for c in _HIST_CLASSES}
    return Histogram(edges=edges, counts=counts, thresholds=sorted(set(thresholds)), lo=lo, hi=hi)


def histogram_drawing(h: Histogram) -> list[tuple[str, rr.AsComponents]]:
    """The histogram as static 2D archetypes: stacked class-coloured bars, the tau lines, an axis
    with ticks. Built once per view, logged into every recording."""
    parts: list[tuple[str, rr.AsComponents]] = []
    total = sum(h.counts.values())
    scale = HIST_HEIGHT / max(1, int(total.max()) if len(total) else 1)
    x0, x1 = h.x(h.edges[:-1]), h.x(h.edges[1:])
    xc, half = (x0 + x1) / 2, (x1 - x0) * 0.45
    # Bars as thick vertical line strips (Boxes2D draws outlines only), stacked per class.
    bars, colors, radii = [], [], []
    bottom = np.zeros(len(x0))
    for c in _HIST_CLASSES:
        hgt = h.counts[c] * scale
        for i in np.flatnonzero(hgt > 0):  # one strip per non-empty bin, at most `bins` per class
            bars.append([[xc[i], -bottom[i]], [xc[i], -(bottom[i] + hgt[i])]])
            colors.append(CLASS_RGBA[c])
            radii.append(half[i])
        bottom += hgt
    if bars:
        parts.append((HISTOGRAM_BARS, rr.LineStrips2D(bars, colors=np.asarray(colors, np.uint32),
                                                     radii=np.asarray(radii, np.float32))))
    strips, labels, cols, tops = [], [], [], []
    for k, (t1, t2) in enumerate(h.thresholds):
        for tau, name, color, side in ((t1, "τ1", TAU1_COLOR, 1), (t2, "τ2", TAU2_COLOR, -1)):
            x = float(h.x(tau))
            strips.append([[x, 2.0], [x, -HIST_HEIGHT * 1.1]])
            labels.append(f"{name} = {tau:+.3f}")
            cols.append(rgba(color))
            # Label above the line, pushed outwards so that tau1's and tau2's never overlap.
            tops.append([x + side * 7.0, -HIST_HEIGHT * 1.17 - 4.0 * k])
    if strips:
        parts.append((HISTOGRAM_THRESHOLDS, rr.LineStrips2D(strips, colors=cols, labels=labels, radii=-2.0,
                                                           show_labels=False)))
        parts.append((f"{HISTOGRAM_THRESHOLDS}/labels", rr.Points2D(tops, colors=cols, labels=labels, radii=-0.1,
                                                                   show_labels=True)))
    ticks = np.array(sorted({h.lo + (h.hi - h.lo) * 0.02, 0.0 if h.lo < 0 < h.hi else h.lo, h.hi - (h.hi - h.lo) * 0.02}))
    parts.append((HISTOGRAM_AXIS, rr.LineStrips2D([[[0.0, 0.0], [HIST_WIDTH, 0.0]]], colors=rgba((200, 200, 200)),
                                                 radii=-1.0)))
    parts.append((f"{HISTOGRAM_AXIS}/ticks", rr.Points2D(np.stack([h.x(ticks), np.full(len(ticks), 4.0)], 1),
                                                   labels=[f"g = {t:+.2f}" for t in ticks], radii=-2.0,
                                                   colors=rgba((200, 200, 200)), show_labels=True)))
    parts.append((f"{HISTOGRAM_AXIS}/title", rr.Points2D([[HIST_WIDTH / 2, -HIST_HEIGHT * 1.32]], radii=-0.1, show_labels=True,
                                                   labels=f"g of {h.total} failed chunks · tallest bin "
                                                          f"{int(total.max()) if len(total) else 0}",
                                                   colors=rgba((200, 200, 200)))))
    return parts

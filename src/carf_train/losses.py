"""The flow-matching losses of every method (paper, section III-C), on a step's two sub-batches.

Each step has B successful-episode chunks (the same B chunks for every method at a seed) and, for a
method that uses failed episodes, F failed-episode chunks drawn on top (train.py, chunks.BatchStream).
Per chunk i, the flow-matching error is the mean squared velocity error over the chunk's
H x action_dim entries (the paper's ||v* - v_theta||^2, divided by the constant H * action_dim so the
loss scale does not depend on the chunk size)::

    e_i = mean_j (v*_ij - v_theta_ij)^2

L_suc is always the mean over the B success chunks (the paper writes the loss as separate
expectations); a failed class's loss is the mean of e_i over the sub-batch's chunks of that class
(``masked_mean``); a class with no chunk in the sub-batch gives 0 and no NaN (the denominator is
clamped to 1 and the numerator is an empty sum), and a term that needs it is switched off::

    L_suc       = mean_{i in the B success chunks} e_i
    L_suc|fail  = mean_{i in progressive}        e_i
    L_fail|fail = mean_{i in failure_critical}   e_i
    R           = ReLU(stopgrad(L_suc|fail) - L_fail|fail)      (0 unless both classes are present)

    carf:          L = L_suc + lambda1 L_suc|fail + lambda2 R
    attract_only:  L = L_suc + lambda1 L_suc|fail
    repel_only:    L = L_suc + lambda2 R
    success_only:  L = L_suc                 (no failed sub-batch)
    all_data/cgfm: L = p_s L_suc + (1 - p_s) mean_{i in the F failed chunks} e_i

with p_s = N_s / (N_s + N_f) the successful chunks' share of the method's N_s + N_f chunks: the
all-data loss (every chunk of every episode alike, indeterminate ones included) as an unbiased
estimate of its mean over the data, whatever F is. With lambda1 = lambda2 = 0, carf's loss and its
gradient are success_only's bit for bit (tests/test_flow.py).

Away from the ReLU's kink, dR/dtheta = -dL_fail|fail/dtheta while L_fail|fail < stopgrad(L_suc|fail)
and 0 once above: the repulsion pushes failure-critical errors up only to the level of the
progressive ones, so the objective stays bounded below.

ra_bc, reward-aligned behaviour cloning (LeRobot's RA-BC from the SARM work, on carf's scorer): every
chunk i of the B + F, successful or failed, has its progress delta Delta_i = g_i (the importance of
`scores`) and a sampling weight pi_i = p_s (B + F) / B for a success chunk, (1 - p_s)(B + F) / F for a
failed one (so that the batch stands for uniform draws over all chunks, as LeRobot's sampler draws);
with mu and sigma the pi-weighted running mean and (sample) standard deviation of Delta over every
chunk drawn so far, this step's included::

    w~_i = clip((Delta_i - (max(mu, 0) - 2 sigma)) / (4 sigma + eps), 0, 1),   w_i = 1 where Delta_i > kappa
    w_i <- w_i pi_i (B + F) / sum_j w_j pi_j            (the weights sum to the batch size)
    L = mean_i w_i e_i

kappa = 0.01, eps = 1e-6 (config.RABC_KAPPA, RABC_EPS; LeRobot's defaults). With every pi_i = 1 the
running statistics are LeRobot's Welford mean and sample variance.

carf's extensions (not in the paper; docs/method.md section 3)::

    repulsion_margin m (any method with R): R = ReLU(m stopgrad(L_suc|fail) - L_fail|fail); m = 1 is the paper's

    carf_chunk:  L = L_suc + lambda1 L_suc|fail + lambda2 R_chunk,
                 R_chunk = mean_{i in failure_critical} ReLU(stopgrad(L_suc|fail) - e_i)
    carf_soft:   every chunk i of a failed episode has weights a_i = sigmoid((g_i - tau1) / s) and
                 r_i = sigmoid((tau2 - g_i) / s), s = soft_width (tau1 - tau2), and
                 L_suc|fail = sum a_i e_i / sum a_i,  L_fail|fail = sum r_i e_i / sum r_i,
                 L = L_suc + lambda1 L_suc|fail + lambda2 ReLU(stopgrad(L_suc|fail) - L_fail|fail)

The batch margin binds only when the *mean* failure-critical error falls below the progressive
one; the per-chunk margin repels each failure-critical chunk that is fitted better than the
progressive mean, even while the mean is above it. The soft weights replace the two hard
thresholds: no chunk is dropped, and a chunk's role fades in with its distance past a threshold.
"""

from __future__ import annotations

import torch

from carf_train.chunks import FAIL_FAIL, SUC_FAIL
from carf_train.config import (
    ALL_DATA,
    ATTRACT_ONLY,
    CARF,
    CARF_CHUNK,
    CARF_SOFT,
    CGFM,
    RA_BC,
    RABC_EPS,
    RABC_KAPPA,
    REPEL_ONLY,
    REPULSION_MARGIN,
    SUCCESS_ONLY,
)

TERMS = ("L_suc", "L_suc|fail", "L_fail|fail", "repulsion")


def per_chunk_error(v_pred: torch.Tensor, v_target: torch.Tensor) -> torch.Tensor:
    """e_i = mean over all but the batch dimension of (v* - v_theta)^2, shape (B,)."""
    return (v_target - v_pred).pow(2).flatten(1).mean(1)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum_i m_i v_i / max(1, sum_i m_i): the mean over the masked entries, 0 (with a gradient path) if none."""
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp(min=1.0)


def repulsion(l_suc_fail: torch.Tensor, l_fail_fail: torch.Tensor, margin: float = REPULSION_MARGIN) -> torch.Tensor:
    """R = ReLU(m stopgrad(L_suc|fail) - L_fail|fail), m = ``margin`` (1: the paper's)."""
    return torch.relu(margin * l_suc_fail.detach() - l_fail_fail)


def weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_i w_i v_i / sum_i w_i (0 if every weight is 0)."""
    return (values * weights).sum() / weights.sum().clamp(min=1e-12)


def chunk_repulsion(err: torch.Tensor, cls: torch.Tensor, l_suc_fail: torch.Tensor,
                    margin: float = REPULSION_MARGIN) -> torch.Tensor:
    """R_chunk = mean over failure-critical chunks i of ReLU(m stopgrad(L_suc|fail) - e_i)."""
    return masked_mean(torch.relu(margin * l_suc_fail.detach() - err), cls == FAIL_FAIL)


def soft_terms(err: torch.Tensor, w_att: torch.Tensor, w_rep: torch.Tensor, margin: float = REPULSION_MARGIN
               ) -> tuple[dict[str, torch.Tensor], dict[str, bool]]:
    """carf_soft's failure terms over a failed sub-batch's errors, weighted by w_att / w_rep."""
    l_sf, l_ff = weighted_mean(err, w_att), weighted_mean(err, w_rep)
    has_a, has_r = bool(w_att.sum() > 0), bool(w_rep.sum() > 0)
    both = has_a and has_r
    terms = {"L_suc|fail": l_sf, "L_fail|fail": l_ff, "repulsion": repulsion(l_sf, l_ff, margin) * float(both)}
    return terms, {"L_suc|fail": has_a, "L_fail|fail": has_r, "repulsion": both}


def class_terms(err: torch.Tensor, cls: torch.Tensor, margin: float = REPULSION_MARGIN
                ) -> tuple[dict[str, torch.Tensor], dict[str, bool]]:
    """The failure terms of a failed sub-batch and which of them are defined (their classes are present)."""
    has = {c: bool((cls == c).any()) for c in (SUC_FAIL, FAIL_FAIL)}
    l_sf = masked_mean(err, cls == SUC_FAIL)
    l_ff = masked_mean(err, cls == FAIL_FAIL)
    both = has[SUC_FAIL] and has[FAIL_FAIL]
    r = repulsion(l_sf, l_ff, margin) * float(both)  # no reference or nothing to repel: contributes nothing
    terms = {"L_suc|fail": l_sf, "L_fail|fail": l_ff, "repulsion": r}
    present = {"L_suc|fail": has[SUC_FAIL], "L_fail|fail": has[FAIL_FAIL], "repulsion": both}
    return terms, present


def rabc_weights(delta: torch.Tensor, mean: float, std: float, kappa: float = RABC_KAPPA,
                 eps: float = RABC_EPS) -> torch.Tensor:
    """RA-BC's weight of each chunk from its progress delta (before renormalisation):
    clip((Delta - (max(mu, 0) - 2 sigma)) / (4 sigma + eps), 0, 1), and 1 where Delta > kappa."""
    soft = ((delta - (max(mean, 0.0) - 2 * std)) / (4 * std + eps)).clamp(0.0, 1.0)
    return torch.where(delta > kappa, torch.ones_like(soft), soft)


class RunningDelta:
    """ra_bc's running statistics of the progress delta over training: pi-weighted sums of 1, Delta and
    Delta^2 (float64), the mean and the sample standard deviation (Welford's when every pi is 1)."""

    def __init__(self, kappa: float = RABC_KAPPA, eps: float = RABC_EPS):
        self.kappa, self.eps = kappa, eps
        self.n = self.s1 = self.s2 = 0.0

    def update(self, delta: torch.Tensor, pi: torch.Tensor) -> None:
        d, p = delta.double(), pi.double()
        self.n += float(p.sum())
        self.s1 += float((p * d).sum())
        self.s2 += float((p * d * d).sum())

    @property
    def mean(self) -> float:
        return self.s1 / self.n if self.n > 0 else 0.0

    @property
    def std(self) -> float:
        if self.n <= 1:
            return 0.0
        return max((self.s2 - self.s1 * self.s1 / self.n) / (self.n - 1), 0.0) ** 0.5

    def weights(self, delta: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
        """Update the statistics with this batch, then its weights w_i pi_i renormalised to sum to its size."""
        self.update(delta, pi)
        w = rabc_weights(delta, self.mean, self.std, self.kappa, self.eps) * pi
        return w * (len(w) / w.sum().clamp(min=self.eps))


def method_loss(method: str, err_s: torch.Tensor, lambda1: float, lambda2: float,
                err_f: torch.Tensor | None = None, cls_f: torch.Tensor | None = None,
                w_att: torch.Tensor | None = None, w_rep: torch.Tensor | None = None, share_s: float = 1.0,
                rabc: torch.Tensor | None = None, margin: float = REPULSION_MARGIN
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, bool]]:
    """The training loss of ``method`` from the success chunks' errors ``err_s`` (B,) and the failed
    sub-batch's errors ``err_f`` (F,) with their classes ``cls_f`` (None: no failed sub-batch); carf_soft:
    their weights ``w_att``, ``w_rep``; all_data / cgfm / ra_bc: ``share_s`` = p_s; ra_bc: the weights
    ``rabc`` (B + F,) of ``RunningDelta.weights``, success chunks first; ``margin``: the repulsion's m (1: the
    paper's R).

    Returns (loss, terms, present): the terms are always computed, for the metrics, whether or not
    the method's loss uses them."""
    l_suc = err_s.mean()
    zero = l_suc * 0.0
    if err_f is None:
        fail_terms = {"L_suc|fail": zero, "L_fail|fail": zero, "repulsion": zero}
        fail_present = dict.fromkeys(fail_terms, False)
    elif method == CARF_SOFT:
        if w_att is None or w_rep is None:
            raise ValueError("carf_soft needs the chunks' soft weights")
        fail_terms, fail_present = soft_terms(err_f, w_att, w_rep, margin)
    else:
        if cls_f is None:
            raise ValueError("a failed sub-batch needs its classes")
        fail_terms, fail_present = class_terms(err_f, cls_f, margin)
    terms = {"L_suc": l_suc, **fail_terms}
    present = {"L_suc": True, **fail_present}
    if method == CARF_CHUNK and err_f is not None and cls_f is not None:
        terms["repulsion"] = chunk_repulsion(err_f, cls_f, terms["L_suc|fail"], margin) * float(present["repulsion"])
    if method in (CARF, CARF_CHUNK, CARF_SOFT):
        loss = l_suc + lambda1 * terms["L_suc|fail"] + lambda2 * terms["repulsion"]
    elif method == ATTRACT_ONLY:
        loss = l_suc + lambda1 * terms["L_suc|fail"]
    elif method == REPEL_ONLY:
        loss = l_suc + lambda2 * terms["repulsion"]
    elif method == SUCCESS_ONLY:
        loss = l_suc
    elif method in (ALL_DATA, CGFM):
        loss = l_suc if err_f is None else share_s * l_suc + (1.0 - share_s) * err_f.mean()
    elif method == RA_BC:
        if rabc is None:
            raise ValueError("ra_bc needs the chunks' weights")
        err = err_s if err_f is None else torch.cat([err_s, err_f])
        loss = (rabc * err).mean()
    else:
        raise ValueError(f"unknown method {method!r}")
    return loss, terms, present

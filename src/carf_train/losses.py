"""The flow-matching losses of every method (paper, section III-C).

Per chunk i, the flow-matching error is the mean squared velocity error over the chunk's
H x action_dim entries (the paper's ||v* - v_theta||^2, divided by the constant H * action_dim so the
loss scale does not depend on the chunk size)::

    e_i = mean_j (v*_ij - v_theta_ij)^2

A class's loss is the mean of e_i over the batch's chunks of that class (``masked_mean``); a class
with no chunk in the batch gives 0 and no NaN (the denominator is clamped to 1 and the numerator is
an empty sum), and a term that needs it is switched off::

    L_suc       = mean_{i in success}            e_i
    L_suc|fail  = mean_{i in progressive}        e_i
    L_fail|fail = mean_{i in failure_critical}   e_i
    R           = ReLU(stopgrad(L_suc|fail) - L_fail|fail)      (0 unless both classes are present)

    carf:          L = L_suc + lambda1 L_suc|fail + lambda2 R
    attract_only:  L = L_suc + lambda1 L_suc|fail
    repel_only:    L = L_suc + lambda2 R
    success_only:  L = L_suc                 (the data holds success chunks only)
    all_data/cgfm: L = mean_i e_i            (every chunk, failures treated as successes)

Away from the ReLU's kink, dR/dtheta = -dL_fail|fail/dtheta while L_fail|fail < stopgrad(L_suc|fail)
and 0 once above: the repulsion pushes failure-critical errors up only to the level of the
progressive ones, so the objective stays bounded below.

carf's extensions (not in the paper; docs/method.md section 3)::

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

from carf_train.chunks import FAIL_FAIL, SUC, SUC_FAIL
from carf_train.config import (
    ALL_DATA,
    ATTRACT_ONLY,
    CARF,
    CARF_CHUNK,
    CARF_SOFT,
    CGFM,
    REPEL_ONLY,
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


def repulsion(l_suc_fail: torch.Tensor, l_fail_fail: torch.Tensor) -> torch.Tensor:
    """R = ReLU(stopgrad(L_suc|fail) - L_fail|fail)."""
    return torch.relu(l_suc_fail.detach() - l_fail_fail)


def weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_i w_i v_i / sum_i w_i (0 if every weight is 0)."""
    return (values * weights).sum() / weights.sum().clamp(min=1e-12)


def chunk_repulsion(err: torch.Tensor, cls: torch.Tensor, l_suc_fail: torch.Tensor) -> torch.Tensor:
    """R_chunk = mean over failure-critical chunks i of ReLU(stopgrad(L_suc|fail) - e_i)."""
    return masked_mean(torch.relu(l_suc_fail.detach() - err), cls == FAIL_FAIL)


def soft_terms(err: torch.Tensor, cls: torch.Tensor, w_att: torch.Tensor, w_rep: torch.Tensor
               ) -> tuple[dict[str, torch.Tensor], dict[str, bool]]:
    """carf_soft's terms: the failed-episode chunks (cls != success) weighted by w_att / w_rep."""
    fail = (cls != SUC).to(err.dtype)
    wa, wr = w_att * fail, w_rep * fail
    l_sf, l_ff = weighted_mean(err, wa), weighted_mean(err, wr)
    both = bool(wa.sum() > 0) and bool(wr.sum() > 0)
    terms = {"L_suc": masked_mean(err, cls == SUC), "L_suc|fail": l_sf, "L_fail|fail": l_ff,
             "repulsion": repulsion(l_sf, l_ff) * float(both)}
    present = {"L_suc": bool((cls == SUC).any()), "L_suc|fail": bool(wa.sum() > 0),
               "L_fail|fail": bool(wr.sum() > 0), "repulsion": both}
    return terms, present


def class_terms(err: torch.Tensor, cls: torch.Tensor) -> tuple[dict[str, torch.Tensor], dict[str, bool]]:
    """The four terms of the batch and which of them are defined (their classes are present)."""
    has = {c: bool((cls == c).any()) for c in (SUC, SUC_FAIL, FAIL_FAIL)}
    l_suc = masked_mean(err, cls == SUC)
    l_sf = masked_mean(err, cls == SUC_FAIL)
    l_ff = masked_mean(err, cls == FAIL_FAIL)
    both = has[SUC_FAIL] and has[FAIL_FAIL]
    r = repulsion(l_sf, l_ff) * float(both)  # no reference or nothing to repel: contributes nothing
    terms = {"L_suc": l_suc, "L_suc|fail": l_sf, "L_fail|fail": l_ff, "repulsion": r}
    present = {"L_suc": has[SUC], "L_suc|fail": has[SUC_FAIL], "L_fail|fail": has[FAIL_FAIL], "repulsion": both}
    return terms, present


def method_loss(method: str, err: torch.Tensor, cls: torch.Tensor, lambda1: float, lambda2: float,
                w_att: torch.Tensor | None = None, w_rep: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, bool]]:
    """The training loss of ``method`` from per-chunk errors ``err`` (B,) and classes ``cls`` (B,)
    (carf_soft: and the chunks' attraction / repulsion weights ``w_att``, ``w_rep`` (B,)).

    Returns (loss, terms, present): the terms are always computed, for the metrics, whether or not
    the method's loss uses them."""
    if method == CARF_SOFT:
        if w_att is None or w_rep is None:
            raise ValueError("carf_soft needs the chunks' soft weights")
        terms, present = soft_terms(err, cls, w_att, w_rep)
        loss = terms["L_suc"] + lambda1 * terms["L_suc|fail"] + lambda2 * terms["repulsion"]
        return loss, terms, present
    terms, present = class_terms(err, cls)
    if method == CARF_CHUNK:
        terms["repulsion"] = chunk_repulsion(err, cls, terms["L_suc|fail"]) * float(present["repulsion"])
        loss = terms["L_suc"] + lambda1 * terms["L_suc|fail"] + lambda2 * terms["repulsion"]
    elif method == CARF:
        loss = terms["L_suc"] + lambda1 * terms["L_suc|fail"] + lambda2 * terms["repulsion"]
    elif method == ATTRACT_ONLY:
        loss = terms["L_suc"] + lambda1 * terms["L_suc|fail"]
    elif method == REPEL_ONLY:
        loss = terms["L_suc"] + lambda2 * terms["repulsion"]
    elif method == SUCCESS_ONLY:
        loss = terms["L_suc"]
    elif method in (ALL_DATA, CGFM):
        loss = err.mean()
    else:
        raise ValueError(f"unknown method {method!r}")
    return loss, terms, present

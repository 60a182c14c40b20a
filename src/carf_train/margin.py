"""What the repulsion's margin sees at the end of training (issue 28, item 1).

The repulsion term is R = ReLU(sg(L_suc|fail) − L_fail|fail): it acts only while the policy fits the
failure-critical chunks *better* than the progressive ones. After training, this module measures each
class's flow-matching error under the weights ``carf eval`` runs (the EMA copy)::

    e(chunk) = E_{x0, t} || v_theta(x_t, t, o) − (x1 − x0) ||^2 / (H · action_dim)

with the same fixed draws of (x0, t) for every chunk (``DRAWS`` of them, from ``SEED``), over at most
``MAX_CHUNKS`` chunks per class drawn evenly. ``fail_over_progressive`` = mean e(failure-critical) /
mean e(progressive): the margin is open (R > 0) only where it is below 1. The per-chunk errors are kept
(``errors``) so that a report can draw their distributions per class. Over training, the same ratio per
epoch comes from the epoch means the run already logs (``margin_over_training``, from ``metrics.csv``).
"""

from __future__ import annotations

from typing import Any

import torch

from carf_train.chunks import CLASS_INDEX, ChunkData

DRAWS = 4  # (x0, t) draws averaged per chunk
SEED = 4242
MAX_CHUNKS = 2048  # per class


@torch.no_grad()
def chunk_errors(model: Any, data: ChunkData, draws: int = DRAWS, seed: int = SEED,
                 max_chunks: int = MAX_CHUNKS) -> dict[str, Any] | None:
    """Per class of the data's chunks: n, mean and median error and the errors themselves (rounded), and the
    failure-critical / progressive ratio; None when the data holds no failed-episode chunk (success_only)."""
    if not any(int((data.cls == CLASS_INDEX[c]).sum()) for c in ("progressive", "failure_critical")):
        return None
    was_training = model.training
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, Any] = {"draws": draws}
    for name, k in CLASS_INDEX.items():
        idx = torch.nonzero(data.cls == k).flatten()
        if len(idx) == 0:
            continue
        if len(idx) > max_chunks:  # evenly over the class, the same chunks in every run of the dataset
            idx = idx[torch.linspace(0, len(idx) - 1, max_chunks).long()]
        b = data.batch(idx)
        err = torch.zeros(len(idx))
        for _ in range(draws):
            b["x0"] = torch.randn(b["actions"].shape, generator=gen, dtype=b["actions"].dtype)
            b["t"] = torch.rand(len(idx), generator=gen, dtype=b["actions"].dtype)
            err += model._errors(b)[0] / draws
        out[name] = {"n": len(idx), "mean": float(err.mean()), "median": float(err.median()),
                     "errors": [round(float(e), 5) for e in err]}
    model.train(was_training)
    p, f = out.get("progressive"), out.get("failure_critical")
    out["fail_over_progressive"] = f["mean"] / p["mean"] if p and f and p["mean"] > 0 else None
    return out


def margin_over_training(metrics: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Per epoch, L_fail|fail / L_suc|fail and the repulsion R (epoch means, as ``metrics.csv`` logs them);
    None for a method without both failed classes."""
    ratio = [m["L_fail|fail"] / m["L_suc|fail"] if m.get("L_fail|fail") is not None and m.get("L_suc|fail")
             else None for m in metrics]
    if all(r is None for r in ratio):
        return None
    return {"fail_over_progressive": ratio, "repulsion": [m.get("repulsion") for m in metrics]}

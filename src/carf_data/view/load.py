"""Reading a view from a dataset: the tables filtered to its episodes, and the thresholds in effect."""

from __future__ import annotations

import polars as pl

from carf_data.annotate import annotations
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.view.config import DEFAULTS
from carf_data.view.data import PERSON_CLASS, ViewData


def stored_thresholds(ds: Dataset) -> dict[str, tuple[float, float]]:
    """The effective (tau1, tau2) per task that `carf score` recorded ({} if none), as pairs."""
    from carf_data.score.stage import stored_thresholds as recorded  # the score stage reads its own record

    return {t: (float(v["tau1"]), float(v["tau2"])) for t, v in (recorded(ds) or {}).items()}


def resolve_thresholds(ds: Dataset, tau1: float | None, tau2: float | None) -> dict[str, tuple[float, float]]:
    """Stored thresholds with ``tau1``/``tau2`` overriding them (for every task)."""
    stored = stored_thresholds(ds)
    if tau1 is None and tau2 is None:
        if not stored:
            raise CarfError("the score stage recorded no thresholds (tau1, tau2)", path=str(ds.path),
                            hint="pass --tau1 and --tau2, or re-run `carf score DS`")
        return stored
    if not stored and (tau1 is None or tau2 is None):
        raise CarfError("only one threshold given and none recorded", path=str(ds.path),
                        hint="pass both --tau1 and --tau2")
    base = stored or {"": (tau1, tau2)}
    out = {k: (float(v[0] if tau1 is None else tau1), float(v[1] if tau2 is None else tau2)) for k, v in base.items()}
    from carf_data.score.thresholds import check_pair

    for a, b in out.values():
        check_pair(a, b)  # the score stage's own rule: finite, tau2 < tau1
    return out


def load_view(ds: Dataset, *, include_success: bool = False, name: str | None = None, tau1: float | None = None,
              tau2: float | None = None, episodes: list[str] | None = None) -> ViewData:
    """Read and filter the tables a view shows; re-classify from stored g when thresholds are given."""
    if not ds.has(S.SCORES):
        raise CarfError("has no scores yet", path=str(ds.path), hint="run `carf score DS` first")
    eps = ds.read(S.EPISODES)
    if episodes:
        known = set(eps[S.EPISODE_ID].to_list())
        missing = [e for e in episodes if e not in known]
        if missing:
            some = ", ".join(sorted(known)[:3])
            raise CarfError(f"no episode {missing[0]!r}", path=str(ds.path), hint=f"episode ids look like {some}")
        eps = eps.filter(pl.col(S.EPISODE_ID).is_in(episodes))
    else:
        keep = pl.col(S.SUCCESS).eq(False)
        if include_success:
            keep = keep | pl.col(S.SUCCESS).eq(True)
        eps = eps.filter(keep)
    if eps.is_empty():
        raise CarfError("no failed episodes to show", path=str(ds.path),
                        hint="pass --include-success to show successful ones")
    eps = eps.sort(pl.col(S.SUCCESS).cast(pl.Int8), S.EPISODE_ID)  # failed first
    ids = eps[S.EPISODE_ID].to_list()
    sel = pl.col(S.EPISODE_ID).is_in(ids)

    thresholds = resolve_thresholds(ds, tau1, tau2)
    reclassified = tau1 is not None or tau2 is not None
    if reclassified:
        from carf_data.score.stage import reclassify  # the score stage's own rule (eq. 8), no model

        scores, segments = reclassify(ds, tau1, tau2)
        scores, segments = scores.filter(sel), segments.filter(sel)
    else:
        scores = ds.scan(S.SCORES).filter(sel).collect()
        if ds.has(S.SEGMENTS):
            segments = ds.scan(S.SEGMENTS).filter(sel).collect()
        else:
            from carf_data.score.segments import segments_frame

            segments = segments_frame(scores)
    if name is None:
        # Named after its thresholds, so two choices give two views side by side.
        pairs = set(thresholds.values())
        name = "tau1={:g}_tau2={:g}".format(*pairs.pop()) if len(pairs) == 1 else DEFAULTS.default_name
    # The person's lane reads the annotations, never the thresholds: --tau1/--tau2 leave it as it is.
    ann = annotations.read(ds).filter(sel)
    if len(ann):
        scores = annotations.resolve(scores, ann).rename({S.CLASS: PERSON_CLASS}).drop(S.ANNOTATION_ID)
    steps = ds.scan(S.STEPS).filter(sel).select(S.EPISODE_ID, S.STEP, S.TIMESTAMP_NS, S.GRIPPER, S.EE_POS).collect()
    subtasks = ds.scan(S.SUBTASKS).filter(sel).collect() if ds.has(S.SUBTASKS) else None
    labels = ds.scan(S.LABELS).filter(sel).collect() if ds.has(S.LABELS) else None
    frames = {cam: ds.scan(S.frames_table(cam)).filter(sel) for cam in ds.cameras()}
    # Cameras with no frame in the shown episodes get no panel.
    frames = {c: lf for c, lf in frames.items() if lf.select(pl.len()).collect().item()}
    from carf_data.score.stage import (
        blind_spot_at,  # from the stored g of the held-out-kind scorers, no model
    )

    blind = blind_spot_at(ds, {t: {"tau1": a, "tau2": b} for t, (a, b) in thresholds.items()})
    return ViewData(name=name, episodes=eps, thresholds=thresholds, scores=scores, segments=segments, steps=steps,
                    subtasks=subtasks, labels=labels, frames=frames,
                    reclassified=reclassified, annotations=ann if len(ann) else None, blind_spot=blind)

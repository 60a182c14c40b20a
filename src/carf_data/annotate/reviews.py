"""Which failed episodes a person has looked at: the `reviews` table, and the status of every failed episode.

A person reviewing failed episodes (``carf review``) either corrects the scorer (annotations, see
``annotations.py``) or accepts an episode as the scorer left it. Accepting writes one row of
``reviews`` (episode, author, time; at most one per episode: accepting again keeps the first row);
``reopen`` removes it. Each failed episode then has one status:

    corrected   it has at least one annotation (accepted or not: the person's classes are in it)
    accepted    a person accepted the scorer's classes as they are (a `reviews` row, no annotation)
    open        no one has looked at it

Accepting changes no class, so it marks no stage stale (`curated` is the same with or without it).
Writes hold the writers' lock of ``annotations.writing`` and go through the store (one part,
published with the manifest); only failed episodes can be accepted, anything else is one
``CarfError`` and nothing is written.
"""

from __future__ import annotations

import datetime as _dt

import polars as pl

from carf_data.annotate.annotations import default_author, writing
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset

CORRECTED, ACCEPTED, OPEN = "corrected", "accepted", "open"
STATUSES = (CORRECTED, ACCEPTED, OPEN)
STATUS = "status"  # column of ``status``


def read(ds: Dataset) -> pl.DataFrame:
    """The accepted episodes (empty, with the table's schema, when there are none)."""
    if not ds.has(S.REVIEWS):
        return pl.from_arrow(S.SCHEMAS[S.REVIEWS].empty_table())
    return ds.read(S.REVIEWS).sort(S.TIME, S.EPISODE_ID)


def _failed(ds: Dataset, episode: str) -> None:
    eps = ds.read(S.EPISODES, [S.EPISODE_ID, S.SUCCESS])
    row = eps.filter(pl.col(S.EPISODE_ID) == episode)
    some = ", ".join(sorted(eps.filter(pl.col(S.SUCCESS) == False)[S.EPISODE_ID].to_list())[:3])  # noqa: E712
    if row.is_empty():
        raise CarfError(f"no episode {episode!r}", path=str(ds.path), hint=f"failed episodes look like {some or '(none)'}")
    if row[S.SUCCESS][0] is not False:
        raise CarfError("is not a failed episode: a review accepts the scorer's classes of a failed episode",
                        path=str(ds.path), episode=episode, hint=f"failed episodes look like {some or '(none)'}")


def _publish(ds: Dataset, table: pl.DataFrame) -> None:
    parts = [ds.write_part(S.REVIEWS, table)] if len(table) else []
    ds.set_parts(S.REVIEWS, parts)
    ds.save_manifest()
    ds.sweep(S.REVIEWS, keep=parts)


def accept(ds: Dataset, episode: str, author: str | None = None) -> pl.DataFrame:
    """Record that a person accepted ``episode`` as the scorer left it; returns its row (the earlier
    one if it was accepted already)."""
    with writing(ds):
        _failed(ds, episode)
        current = read(ds)
        have = current.filter(pl.col(S.EPISODE_ID) == episode)
        if len(have):
            return have
        row = pl.DataFrame({S.EPISODE_ID: [episode], S.AUTHOR: [author or default_author()],
                            S.TIME: [_dt.datetime.now(_dt.timezone.utc)]},
                           schema={S.EPISODE_ID: pl.String, S.AUTHOR: pl.String, S.TIME: pl.Datetime("us", "UTC")})
        _publish(ds, pl.concat([current, row]))
        return row


def reopen(ds: Dataset, episode: str) -> pl.DataFrame:
    """Take back the acceptance of ``episode`` (nothing if it was not accepted); returns the removed rows."""
    with writing(ds):
        _failed(ds, episode)
        current = read(ds)
        gone = current.filter(pl.col(S.EPISODE_ID) == episode)
        if len(gone):
            _publish(ds, current.filter(pl.col(S.EPISODE_ID) != episode))
        return gone


def status(ds: Dataset, annotations: pl.DataFrame | None = None) -> pl.DataFrame:
    """episode_id, status (corrected / accepted / open) of every failed episode, sorted by episode."""
    from carf_data.annotate.annotations import read as read_annotations

    ann = read_annotations(ds) if annotations is None else annotations
    corrected = set(ann[S.EPISODE_ID].to_list())
    accepted = set(read(ds)[S.EPISODE_ID].to_list())
    failed = (ds.read(S.EPISODES, [S.EPISODE_ID, S.SUCCESS]).filter(pl.col(S.SUCCESS) == False)  # noqa: E712
              .sort(S.EPISODE_ID)[S.EPISODE_ID].to_list())
    st = [CORRECTED if e in corrected else ACCEPTED if e in accepted else OPEN for e in failed]
    return pl.DataFrame({S.EPISODE_ID: failed, STATUS: st}, schema={S.EPISODE_ID: pl.String, STATUS: pl.String})


def counts(ds: Dataset) -> dict[str, int]:
    """How many failed episodes are reviewed (corrected + accepted), corrected, accepted, open."""
    return counts_of(status(ds))


def counts_of(table: pl.DataFrame) -> dict[str, int]:
    """``counts`` of a ``status`` table."""
    st = table[STATUS]
    out = {s: int((st == s).sum()) for s in STATUSES}
    return {"failed": len(st), "reviewed": out[CORRECTED] + out[ACCEPTED], **out}


def summary_line(c: dict[str, int]) -> str:
    """``12 of 40 failed episodes reviewed (9 corrected, 3 accepted as is)``."""
    return (f"{c['reviewed']} of {c['failed']} failed episodes reviewed ({c[CORRECTED]} corrected, "
            f"{c[ACCEPTED]} accepted as is)")

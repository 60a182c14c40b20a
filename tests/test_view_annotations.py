"""The viewer's annotations (issue 15, item 3): the person's lane under the scorer's, the notes as
events, the dataset recording's person-vs-scorer table, and --tau1/--tau2 leaving the person's lane
as it is. Real views written and read back with Rerun's own reader."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import rerun as rr
from view_factory import make_scored_dataset

from carf_data import view as V
from carf_data.annotate import annotations
from carf_data.core import schema as S


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    out: dict[str, dict[str, list]] = defaultdict(lambda: {"static": [], "temporal": []})
    for chunk in rr.chunk.RrdReader(path).stream().collect().stream().to_chunks():
        out[chunk.entity_path.lstrip("/")]["static" if chunk.is_static else "temporal"].append(chunk.to_record_batch())
    return out


def column(batches: list, name: str) -> tuple[list, list]:
    steps, values = [], []
    for rb in batches:
        steps += rb.column(V.STEP_TIMELINE).to_pylist()
        values += rb.column(name).to_pylist()
    order = np.argsort(steps, kind="stable")
    return [steps[i] for i in order], [values[i] for i in order]


def _texts(rec, entity: str) -> list[str]:
    return [t for rb in rec[entity]["static"] for t in rb.column("TextDocument:text").to_pylist()[0]]


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    ds = make_scored_dataset(tmp_path_factory.mktemp("viewann") / "ds")
    failed = ds.read(S.EPISODES).filter(~pl.col(S.SUCCESS))[S.EPISODE_ID].sort().to_list()
    eid = failed[0]
    # The scorer says progressive 0..13, indeterminate 14..31, failure-critical 32..49, progressive 50..59.
    annotations.add(ds, eid, 30, 45, S.FAILURE_CRITICAL, note="slips here", author="ann")
    annotations.add(ds, eid, 40, 55, S.PROGRESSIVE, author="bob")  # overlaps: the latest wins on 40..44
    return ds, eid, failed


def _episode(folder: Path, failed: list[str], eid: str) -> dict:
    return read_rrd(folder / V.episode_file(failed.index(eid), eid))


def test_person_lane_under_the_scorer_lane_and_notes_as_events(annotated, tmp_path):
    ds, eid, failed = annotated
    res = V.show(ds, rrd=tmp_path / "v")
    rec = _episode(res.path, failed, eid)
    sc = ds.read(S.SCORES).filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
    steps, colors = column(rec[V.LANE_SCORER]["temporal"], "SeriesPoints:colors")
    assert steps == sc[S.START_STEP].to_list()
    assert [c[0] for c in colors] == [V.rgba(V.CLASS_COLORS[c]) for c in sc[S.SEGMENT_CLASS]]
    _, ys = column(rec[V.LANE_SCORER]["temporal"], "Scalars:scalars")
    assert {y[0] for y in ys} == {1.0}
    steps, colors = column(rec[V.LANE_PERSON]["temporal"], "SeriesPoints:colors")
    want = [S.FAILURE_CRITICAL] * 10 + [S.PROGRESSIVE] * 15  # 30..39, then 40..54 (the latest)
    assert steps == list(range(30, 55))
    assert [c[0] for c in colors] == [V.rgba(V.CLASS_COLORS[c]) for c in want]
    _, ys = column(rec[V.LANE_PERSON]["temporal"], "Scalars:scalars")
    assert {y[0] for y in ys} == {0.0}
    ev_steps, texts = column(rec[V.EVENTS]["temporal"], "TextLog:text")
    _, levels = column(rec[V.EVENTS]["temporal"], "TextLog:level")
    notes = [(s, t[0]) for s, t, lv in zip(ev_steps, texts, levels, strict=True) if lv[0] == "annotation"]
    assert notes == [(30, "person: failure_critical · steps 30–44 (15) · #1 by ann: slips here"),
                     (40, "person: progressive · steps 40–54 (15) · #2 by bob")]
    # Another failed episode has no annotation: the scorer's lane only.
    other = _episode(res.path, failed, failed[1])
    assert V.LANE_SCORER in other and V.LANE_PERSON not in other
    # The layout has the lane view (the blueprint travels in the first episode's file).
    reader = rr.chunk.RrdReader(res.path / V.episode_file(0, failed[0]))
    blueprint = [str(c.to_record_batch()) for c in reader.store(store=reader.blueprints()[0]).stream().to_chunks()]
    assert any("class: scorer (top) · person (bottom)" in b for b in blueprint)


def test_dataset_recording_lists_where_person_and_scorer_disagree(annotated, tmp_path):
    ds, eid, _ = annotated
    res = V.show(ds, rrd=tmp_path / "v")
    doc = "\n".join(_texts(read_rrd(res.path / V.DATASET_FILE), V.DATASET_DISAGREEMENTS))
    sc = ds.read(S.SCORES).filter(pl.col(S.EPISODE_ID) == eid, pl.col(S.START_STEP).is_between(30, 54))
    person = np.array([S.FAILURE_CRITICAL] * 10 + [S.PROGRESSIVE] * 15)
    scorer = sc.sort(S.START_STEP)[S.SEGMENT_CLASS].to_numpy()
    assert int((person != scorer).sum()) == 12  # 30..31 (indeterminate) and 40..49 (failure-critical)
    assert f"| {eid} | 25 | 12 | 30–31: failure_critical / indeterminate; 40–49: progressive / failure_critical |" in doc
    assert "25 chunks annotated in 1 episodes" in doc and "12 of them (48%)" in doc


def test_new_thresholds_leave_the_person_lane_as_it_is(annotated, tmp_path):
    ds, eid, failed = annotated
    a = _episode(V.show(ds, rrd=tmp_path / "a").path, failed, eid)
    b = _episode(V.show(ds, rrd=tmp_path / "b", tau1=0.2, tau2=-0.01).path, failed, eid)
    for name in ("SeriesPoints:colors", "Scalars:scalars"):
        assert column(a[V.LANE_PERSON]["temporal"], name) == column(b[V.LANE_PERSON]["temporal"], name)
    assert column(a[V.LANE_SCORER]["temporal"], "SeriesPoints:colors") != column(
        b[V.LANE_SCORER]["temporal"], "SeriesPoints:colors")


def test_without_annotations_there_is_no_lane(tmp_path):
    ds = make_scored_dataset(tmp_path / "ds", n_success=1, n_failed=1, num_steps=30, camera=None)
    res = V.show(ds, rrd=tmp_path / "v")
    for f in res.path.glob("*.rrd"):
        rec = read_rrd(f)
        assert V.LANE_SCORER not in rec and V.LANE_PERSON not in rec and V.DATASET_DISAGREEMENTS not in rec

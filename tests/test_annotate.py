"""`carf annotate` and the `annotations` table (issue 15, items 1 and 2): add, list, remove, import,
the latest-wins rule, one-line errors with nothing written, and `carf score` applying them to
`curated` (while `scores` stays the scorer's) with the stale-marking between the stages."""

from __future__ import annotations

import json
import shutil

import polars as pl
import pytest
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.annotate import annotations
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.score import segments
from carf_train.chunks import load_tables

runner = CliRunner()


def carf(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """A labelled dataset (4 successes, 3 failures of 100 steps) scored once through the CLI."""
    path = tmp_path_factory.mktemp("annotate") / "ds"
    make_labelled(path, n_success=4, n_failed=3, num_steps=100, changes=(50,))
    res = carf("score", path, "--epochs", 2, "--hidden", 32)
    assert res.exit_code == 0, res.output
    return path


@pytest.fixture
def ds(scored, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(scored, dst)
    return Dataset.open(dst)


def _failed(ds: Dataset) -> list[str]:
    return ds.read(S.EPISODES).filter(~pl.col(S.SUCCESS))[S.EPISODE_ID].sort().to_list()


def _snapshot(ds: Dataset) -> tuple[bytes, list]:
    return ds.manifest_path.read_bytes(), sorted(p.name for p in ds.path.rglob("*"))


def test_add_list_remove_through_the_cli(ds):
    eid = _failed(ds)[0]
    res = carf("annotate", ds.path, eid, "34:54", "failure_critical", "--note", "slips here", "--author", "ann")
    assert res.exit_code == 0, res.output
    assert "carf score" in res.output  # says how to apply it
    res = carf("annotate", ds.path, eid, "50:", "progressive", "--author", "bob")
    assert res.exit_code == 0, res.output
    table = Dataset.open(ds.path).read(S.ANNOTATIONS)
    assert table.columns == S.SCHEMAS[S.ANNOTATIONS].names
    rows = table.sort(S.ANNOTATION_ID).to_dicts()
    assert [(r[S.ANNOTATION_ID], r[S.START_STEP], r[S.END_STEP], r[S.CLASS], r[S.AUTHOR], r[S.NOTE]) for r in rows] == [
        (1, 34, 54, S.FAILURE_CRITICAL, "ann", "slips here"), (2, 50, 100, S.PROGRESSIVE, "bob", None)]
    assert rows[0][S.TIME] is not None and rows[0][S.TIME] <= rows[1][S.TIME]
    listed = carf("annotate", ds.path, "--list")
    assert listed.exit_code == 0 and "slips here" in listed.output and "34:54" in listed.output
    res = carf("annotate", ds.path, "--remove", 1)
    assert res.exit_code == 0, res.output
    left = Dataset.open(ds.path).read(S.ANNOTATIONS)
    assert left[S.ANNOTATION_ID].to_list() == [2]
    # Ids are never reused: the next one is 3, though 1 is free again.
    carf("annotate", ds.path, eid, "0:5", "indeterminate")
    assert Dataset.open(ds.path).read(S.ANNOTATIONS)[S.ANNOTATION_ID].to_list() == [2, 3]


@pytest.mark.parametrize("args, needle", [
    (["no_such_episode", "3:9", "progressive"], "no episode 'no_such_episode'"),
    (["{failed}", "90:120", "progressive"], "not a range inside the episode (steps 0:100)"),
    (["{failed}", "9:3", "progressive"], "not a range inside the episode"),
    (["{failed}", "3:9", "great"], "unknown class 'great'"),
    (["{success}", "3:9", "progressive"], "is a successful episode"),
    (["{failed}", "three:9", "progressive"], "is not START:END"),
])
def test_invalid_input_is_one_line_and_writes_nothing(ds, args, needle):
    eps = ds.read(S.EPISODES)
    names = {"failed": _failed(ds)[0], "success": eps.filter(pl.col(S.SUCCESS))[S.EPISODE_ID][0]}
    before = _snapshot(ds)
    res = carf("annotate", ds.path, *[a.format(**names) for a in args])
    assert res.exit_code == 2, res.output
    assert needle in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert _snapshot(ds) == before


def test_import_csv_and_parquet_all_rows_or_none(ds, tmp_path):
    a, b = _failed(ds)[:2]
    csv = tmp_path / "mine.csv"
    csv.write_text(f"episode,start,end,class,note\n{a},10,20,failure-critical,first\n{b},0,5,Progressive,\n")
    res = carf("annotate", ds.path, "--import", csv, "--author", "cam")
    assert res.exit_code == 0, res.output
    got = Dataset.open(ds.path).read(S.ANNOTATIONS).sort(S.ANNOTATION_ID)
    assert got.select(S.EPISODE_ID, S.START_STEP, S.END_STEP, S.CLASS, S.AUTHOR).rows() == [
        (a, 10, 20, S.FAILURE_CRITICAL, "cam"), (b, 0, 5, S.PROGRESSIVE, "cam")]
    pq_file = tmp_path / "more.parquet"
    pl.DataFrame({S.EPISODE_ID: [a], S.START_STEP: [30], S.END_STEP: [40], S.CLASS: [S.INDETERMINATE],
                  S.AUTHOR: ["dee"]}).write_parquet(pq_file)
    assert carf("annotate", ds.path, "--import", pq_file).exit_code == 0
    assert Dataset.open(ds.path).read(S.ANNOTATIONS)[S.AUTHOR].to_list()[-1] == "dee"
    # A bad row anywhere: nothing of the file is added, and the line names the file, the row, the episode.
    bad = tmp_path / "bad.csv"
    bad.write_text(f"episode_id,start_step,end_step,class\n{a},1,2,progressive\n{b},1,500,progressive\n")
    before = _snapshot(Dataset.open(ds.path))
    res = carf("annotate", ds.path, "--import", bad)
    assert res.exit_code == 2 and str(bad) in res.output and "row 2" in res.output and b in res.output
    assert _snapshot(Dataset.open(ds.path)) == before
    res = carf("annotate", ds.path, "--import", tmp_path / "missing.csv")
    assert res.exit_code == 2 and "no such file" in res.output
    nocol = tmp_path / "nocol.csv"
    nocol.write_text(f"episode,start,class\n{a},1,progressive\n")
    res = carf("annotate", ds.path, "--import", nocol)
    assert res.exit_code == 2 and "no column 'end_step'" in res.output


def test_remove_an_unknown_id_is_one_line(ds):
    res = carf("annotate", ds.path, "--remove", 7)
    assert res.exit_code == 2 and "no annotation #7" in res.output


def test_latest_wins_where_annotations_overlap():
    chunks = pl.DataFrame({S.EPISODE_ID: ["e"] * 10, S.START_STEP: list(range(10))})
    ann = pl.DataFrame({S.ANNOTATION_ID: [1, 2, 3], S.EPISODE_ID: ["e", "e", "x"], S.START_STEP: [0, 4, 0],
                        S.END_STEP: [8, 6, 10], S.CLASS: [S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE]})
    got = annotations.resolve(chunks, ann)
    assert got[S.CLASS].to_list() == [S.PROGRESSIVE] * 4 + [S.FAILURE_CRITICAL] * 2 + [S.PROGRESSIVE] * 2 + [None] * 2
    assert got[S.ANNOTATION_ID].to_list() == [1] * 4 + [2] * 2 + [1] * 2 + [None] * 2
    # Added in the other order, the wider one is the latest and covers the narrow one.
    swapped = ann.with_columns(pl.Series(S.ANNOTATION_ID, [2, 1, 3]))
    assert annotations.resolve(chunks, swapped)[S.CLASS].to_list()[4:6] == [S.PROGRESSIVE] * 2


def test_score_applies_them_to_curated_and_keeps_them(ds):
    eid = _failed(ds)[0]
    scores = ds.read(S.SCORES)
    ep = scores.filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
    # Pick ranges whose scorer classes the annotation changes: one to failure_critical, one dropped.
    annotations.add(ds, eid, 0, 20, S.FAILURE_CRITICAL, note="bad start", author="t")
    annotations.add(ds, eid, 60, 70, S.INDETERMINATE, author="t")
    ds = Dataset.open(ds.path)
    assert ds.stage("score")["status"] == "stale"  # the annotation made the curated chunks stale
    with pytest.raises(CarfError, match="stale"):  # what `carf train` reads refuses them
        load_tables(ds.path)
    res = carf("score", ds.path, "--epochs", 2, "--hidden", 32)  # the options it last ran with
    assert res.exit_code == 0, res.output
    assert "re-classified" in res.output and "annotation" in res.output  # the scorer was not run
    ds = Dataset.open(ds.path)
    assert ds.stage("score")["status"] == "current"
    # scores stay the scorer's own decision ...
    assert ds.read(S.SCORES).sort(S.EPISODE_ID, S.START_STEP).equals(scores.sort(S.EPISODE_ID, S.START_STEP))
    cur = ds.read(S.CURATED)
    assert cur.columns == S.SCHEMAS[S.CURATED].names
    mine = cur.filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
    first = mine.filter(pl.col(S.START_STEP) < 20)
    assert first[S.START_STEP].to_list() == list(range(20))
    assert (first[S.CLASS] == S.FAILURE_CRITICAL).all() and (first[S.LABEL_SOURCE] == S.FROM_ANNOTATION).all()
    assert first[S.IMPORTANCE].to_list() == ep.filter(pl.col(S.START_STEP) < 20)[S.IMPORTANCE].to_list()
    assert not mine[S.START_STEP].is_between(60, 69).any()  # annotated indeterminate: left out
    # ... and every other chunk is what the scorer (or its episode) decided.
    rest = cur.filter((pl.col(S.EPISODE_ID) != eid) | ~pl.col(S.START_STEP).is_between(0, 69))
    plain = segments.curated_frame(scores)
    assert rest.sort(S.EPISODE_ID, S.START_STEP).equals(
        plain.join(rest.select(S.EPISODE_ID, S.START_STEP), on=[S.EPISODE_ID, S.START_STEP]).sort(
            S.EPISODE_ID, S.START_STEP))
    assert set(rest[S.LABEL_SOURCE]) == {S.FROM_EPISODE, S.FROM_SCORER}
    m = json.loads(ds.manifest_path.read_text())["metrics"]["score"]["annotations"]
    assert m["annotations"] == 2 and m["chunks"] == 30 and m["unmatched"] == []  # 20 + 10 annotated chunks
    # A re-score (even a retrain) keeps the annotations and applies them again.
    table = ds.read(S.ANNOTATIONS)
    assert carf("score", ds.path, "--retrain", "--epochs", 1, "--hidden", 32).exit_code == 0
    ds = Dataset.open(ds.path)
    assert ds.read(S.ANNOTATIONS).equals(table)
    again = ds.read(S.CURATED).filter(pl.col(S.EPISODE_ID) == eid, pl.col(S.START_STEP) < 20)
    assert (again[S.LABEL_SOURCE] == S.FROM_ANNOTATION).all() and len(again) == 20
    # Removing them brings the scorer's classes back.
    annotations.remove(ds, [1, 2])
    assert carf("score", ds.path, "--epochs", 1, "--hidden", 32).exit_code == 0
    back = Dataset.open(ds.path).read(S.CURATED)
    assert (back[S.LABEL_SOURCE] != S.FROM_ANNOTATION).all()


def test_annotating_marks_score_audit_view_stale_and_nothing_else(ds):
    ds.record_stage("audit", {}, "x", outputs_changed=False)
    ds.record_stage("view", {}, "y", outputs_changed=False)
    before = {t: ds.parts(t) for t in ds.tables()}
    annotations.add(ds, _failed(ds)[0], 5, 9, S.PROGRESSIVE, author="t")
    ds = Dataset.open(ds.path)
    st = {k: v["status"] for k, v in ds.manifest["stages"].items()}
    assert st["score"] == st["audit"] == st["view"] == "stale"
    assert st["label"] == st["ingest"] == st["annotate"] == "current"
    after = {t: ds.parts(t) for t in ds.tables()}
    assert {t for t in after if after[t] != before.get(t)} == {S.ANNOTATIONS}  # no other table rewritten


def test_the_api_raises_carf_errors(ds):
    with pytest.raises(CarfError, match="unknown class"):
        annotations.add(ds, _failed(ds)[0], 0, 3, "nice")
    assert not Dataset.open(ds.path).has(S.ANNOTATIONS)


def test_carf_soft_takes_the_persons_class_as_hard_weights(ds):
    from carf_train.chunks import soft_rows

    eid = _failed(ds)[0]
    plain = soft_rows(ds.path, ds.read(S.CURATED), 0.25)
    annotations.add(ds, eid, 0, 10, S.FAILURE_CRITICAL, author="t")
    annotations.add(ds, eid, 10, 20, S.PROGRESSIVE, author="t")
    annotations.add(ds, eid, 20, 25, S.INDETERMINATE, author="t")
    got = soft_rows(ds.path, ds.read(S.CURATED), 0.25)
    mine = got.filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
    first = mine.filter(pl.col(S.START_STEP) < 25)
    assert first[S.START_STEP].to_list() == list(range(20))  # the indeterminate 20..24 are left out
    assert first["w_att"].to_list() == [0.0] * 10 + [1.0] * 10
    assert first["w_rep"].to_list() == [1.0] * 10 + [0.0] * 10
    # Every chunk no annotation covers keeps its soft weights from g.
    rest = got.filter((pl.col(S.EPISODE_ID) != eid) | (pl.col(S.START_STEP) >= 25))
    assert rest.equals(plain.filter((pl.col(S.EPISODE_ID) != eid) | (pl.col(S.START_STEP) >= 25)))

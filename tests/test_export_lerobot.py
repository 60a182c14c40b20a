"""`carf export DS --format lerobot --out DIR` in carf's own environment: what is selected and how it is weighted,
the round trip through `carf ingest`, and the user's mistakes (one line, exit 2, DIR as it was). LeRobot itself
loads and checks the export in tests/test_export_lerobot_judge.py (.ci/lerobot)."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from export_factory import make_scored
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.export import lerobot as L
from carf_data.export.selection import CLASS_CODE, frame_weights
from carf_data.ingest.mapping import load_mapping
from carf_data.ingest.stage import ingest
from carf_train.config import LAMBDA1

runner = CliRunner()

ROUND_TRIP_MAPPING = """
[source]
format = "lerobot"

[fields]
state = "observation.state"
action = "action"
gripper = "observation.gripper"
ee_pos = "observation.ee_pos"

[cameras]
front = "observation.images.front"
"""


def carf(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """4 successes, 3 failures of 60 steps (K = 2), scored, thresholds at the 30 % / 60 % quantiles of g."""
    return make_scored(tmp_path_factory.mktemp("export") / "ds", n_success=4, n_failed=3, num_steps=60, changes=(30,))


def _data(out) -> pl.DataFrame:
    return pl.read_parquet(sorted(str(p) for p in (out / "data").glob("chunk-*/file-*.parquet")))


def _classes(ds) -> pl.DataFrame:
    return ds.read(S.SCORES).select(S.EPISODE_ID, pl.col(S.START_STEP).alias(S.STEP), S.SEGMENT_CLASS, S.IMPORTANCE)


def test_default_export_holds_successes_whole_and_progressive_segments(scored, tmp_path):
    out = tmp_path / "lr"
    res = carf("export", scored.path, "--format", "lerobot", "--out", out)
    assert res.exit_code == 0, res.output
    cls = _classes(scored)
    want = cls.filter(pl.col(S.SEGMENT_CLASS).is_in([S.SUCCESS_CLASS, S.PROGRESSIVE]))
    info = json.loads((out / L.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == len(want) and info["fps"] == 20
    assert info["features"][L.IMAGES + "front"]["dtype"] == "image"
    prov = pl.read_parquet(out / L.CARF_EPISODES_PATH)
    ok = prov.filter(pl.col(S.SUCCESS))
    assert len(ok) == 4 and (ok[S.START_STEP] == 0).all() and (ok[S.END_STEP] == 60).all()
    # Every failed episode's progressive steps, as maximal runs: one exported episode per segment.
    segs = scored.read(S.SEGMENTS).filter(pl.col(S.SEGMENT_CLASS) == S.PROGRESSIVE).sort(S.EPISODE_ID, S.START_STEP)
    got = prov.filter(~pl.col(S.SUCCESS)).select(S.EPISODE_ID, S.START_STEP, S.END_STEP).sort(S.EPISODE_ID, S.START_STEP)
    assert got.equals(segs.select(S.EPISODE_ID, S.START_STEP, S.END_STEP))
    assert info["total_episodes"] == len(prov) == 4 + len(segs)
    data = _data(out)
    # Per frame: index runs over the export, frame_index restarts per episode, carf.step is the source step.
    assert data["index"].to_list() == list(range(len(data)))
    lengths = data.group_by("episode_index", maintain_order=True).len()["len"].to_numpy()
    assert np.array_equal(lengths, (prov[S.END_STEP] - prov[S.START_STEP]).to_numpy())
    joined = data.join(prov, on="episode_index").with_columns((pl.col(S.START_STEP) + pl.col("frame_index")).alias("s"))
    assert (joined["s"] == joined[L.STEP]).all()
    back = joined.select(S.EPISODE_ID, pl.col(L.STEP).cast(pl.Int32).alias(S.STEP), L.CLASS, L.IMPORTANCE).join(
        cls, on=[S.EPISODE_ID, S.STEP], how="left")
    assert back[L.CLASS].to_list() == [CLASS_CODE[c] for c in back[S.SEGMENT_CLASS]]
    assert np.array_equal(back[L.IMPORTANCE].to_numpy(), back[S.IMPORTANCE].to_numpy())
    # next.success marks the last frame of a successful episode only.
    assert int(data[L.SUCCESS].sum()) == 4
    assert "exported" in res.output and "load it with LeRobotDataset" in res.output


def test_weights_are_the_attraction_part_of_the_paper_loss():
    classes = np.array([S.SUCCESS_CLASS] * 90 + [S.PROGRESSIVE] * 10 + [S.FAILURE_CRITICAL] * 5)
    w = frame_weights(classes, {S.SUCCESS_CLASS: 1.0, S.PROGRESSIVE: LAMBDA1})
    # Each class together weighs lambda_c (a class-mean loss), the weighted frames average 1, the rest weigh 0.
    assert w[classes == S.PROGRESSIVE].sum() / w[classes == S.SUCCESS_CLASS].sum() == pytest.approx(LAMBDA1)
    assert w[:100].mean() == pytest.approx(1.0) and (w[100:] == 0).all()
    assert np.unique(w[:90]).size == 1 and np.unique(w[90:100]).size == 1
    # No success frame kept: the progressive frames alone weigh 1 each.
    assert np.allclose(frame_weights(classes[90:], {S.PROGRESSIVE: LAMBDA1}), [1.0] * 10 + [0.0] * 5)


def test_keeping_every_class_exports_failed_episodes_whole(scored, tmp_path):
    out = tmp_path / "all"
    r = L.export_lerobot(scored, out, L.ExportConfig(keep=S.CLASSES, progressive_weight=0.2))
    assert r.episodes == 7 and r.frames == 7 * 60
    data = _data(out)
    w = data.group_by(L.CLASS).agg(pl.col(L.WEIGHT).sum()).sort(L.CLASS)
    by = dict(zip(w[L.CLASS].to_list(), w[L.WEIGHT].to_list(), strict=True))
    assert by[CLASS_CODE[S.PROGRESSIVE]] / by[CLASS_CODE[S.SUCCESS_CLASS]] == pytest.approx(0.2, rel=1e-5)
    assert by[CLASS_CODE[S.FAILURE_CRITICAL]] == 0 and by[CLASS_CODE[S.INDETERMINATE]] == 0
    meta = json.loads((out / L.CARF_META_PATH).read_text())
    assert meta["keep"] == list(S.CLASSES) and meta["class_codes"] == CLASS_CODE


def test_min_length_leaves_out_short_segments_and_says_so(scored, tmp_path):
    r1 = L.export_lerobot(scored, tmp_path / "a", L.ExportConfig())
    r16 = L.export_lerobot(scored, tmp_path / "b", L.ExportConfig(min_length=16))
    assert any("shorter than H = 16" in n for n in r1.notices) and r16.episodes < r1.episodes
    prov = pl.read_parquet(tmp_path / "b" / L.CARF_EPISODES_PATH)
    assert ((prov[S.END_STEP] - prov[S.START_STEP]) >= 16).all()


def test_round_trip_through_carf_ingest(scored, tmp_path):
    out = tmp_path / "lr"
    L.export_lerobot(scored, out, L.ExportConfig())
    (tmp_path / "rt.toml").write_text(ROUND_TRIP_MAPPING)
    rep = ingest([out], tmp_path / "back", load_mapping(tmp_path / "rt.toml"))
    assert rep.bad == [] and rep.unlabeled == []
    assert not [w for w in rep.warnings if "cannot be checked" in w]  # carf writes page CRCs, and reads them
    back = Dataset.open(tmp_path / "back")
    prov = pl.read_parquet(out / L.CARF_EPISODES_PATH).with_columns(
        (f"{out.name}/episode_" + pl.col("episode_index").cast(pl.String).str.zfill(6)).alias("back_id"))
    eps = back.read(S.EPISODES).join(prov, left_on=S.EPISODE_ID, right_on="back_id")
    assert len(eps) == len(prov) and (eps[S.SUCCESS] == eps["success_right"]).all() and (eps[S.TASK] == "toy").all()
    # Every exported step comes back with the same state, action, gripper, ee_pos and camera image.
    st = back.read(S.STEPS).join(prov, left_on=S.EPISODE_ID, right_on="back_id").select(
        pl.col(S.EPISODE_ID).alias("back_id"), pl.col("episode_id_right").alias(S.EPISODE_ID),
        (pl.col(S.STEP) + pl.col(S.START_STEP)).alias(S.STEP), S.STATE, S.ACTION, S.GRIPPER, S.EE_POS)
    orig = scored.read(S.STEPS)
    both = st.join(orig, on=[S.EPISODE_ID, S.STEP], how="left", suffix="_orig")
    assert len(both) == prov.select((pl.col(S.END_STEP) - pl.col(S.START_STEP)).sum()).item()
    assert both[S.STATE + "_orig"].null_count() == 0
    for col in (S.STATE, S.ACTION, S.EE_POS):
        assert np.array_equal(np.stack(both[col].to_numpy()), np.stack(both[col + "_orig"].to_numpy()))
    assert np.array_equal(both[S.GRIPPER].to_numpy(), both[S.GRIPPER + "_orig"].to_numpy())
    frames = back.read(S.frames_table("front"))
    assert len(frames) == len(both)
    src = scored.read(S.frames_table("front")).sort(S.EPISODE_ID, S.STEP)
    some = frames.join(st.select("back_id", S.EPISODE_ID, pl.col(S.STEP).alias("orig_step"),
                                 pl.int_range(pl.len()).over("back_id").alias(S.STEP).cast(pl.Int32)),
                       left_on=[S.EPISODE_ID, S.STEP], right_on=["back_id", S.STEP]).head(40)
    for row in some.iter_rows(named=True):
        cand = src.filter((pl.col(S.EPISODE_ID) == row[S.EPISODE_ID + "_right"]) & (pl.col(S.STEP) <= row["orig_step"]))
        assert row[S.IMAGE] == cand[S.IMAGE][-1]  # the as-of image, bytes unchanged


def test_user_mistakes_are_one_line_and_leave_out_as_it_was(scored, tmp_path):
    out = tmp_path / "lr"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    for args, says in (
        ([], "already exists and is not empty"),
        (["--overwrite"], "carf did not write it"),
        (["--keep", "success,bogus"], "unknown class"),
        (["--camera", "wrist"], "has no camera 'wrist'"),
        (["--format", "rlds"], "unknown --format"),
        (["--min-length", "0"], "--min-length 0 must be in [1, "),
    ):
        res = carf("export", scored.path, "--out", out, *args)
        assert res.exit_code == 2, (args, res.output)
        assert says in res.output and "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_an_unscored_dataset_or_one_without_tasks_is_refused(tmp_path):
    from dataset_factory import make_dataset

    ds = make_dataset(tmp_path / "raw")
    with pytest.raises(CarfError, match="is not scored"):
        L.export_lerobot(ds, tmp_path / "o", L.ExportConfig())
    scored = make_scored(tmp_path / "notask", n_success=3, n_failed=1, num_steps=40, changes=(20,), task=None)
    with pytest.raises(CarfError, match="has no task"):
        L.export_lerobot(scored, tmp_path / "o", L.ExportConfig())
    r = L.export_lerobot(scored, tmp_path / "o", L.ExportConfig(task="pick the cube", cameras=()))
    assert r.tasks == ["pick the cube"] and r.cameras == []
    assert pq.read_table(tmp_path / "o" / L.TASKS_PATH).column("__index_level_0__").to_pylist() == ["pick the cube"]


def test_a_failure_mid_export_keeps_the_earlier_export(scored, tmp_path):
    out = tmp_path / "lr"
    L.export_lerobot(scored, out, L.ExportConfig())
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    broken = tmp_path / "broken"
    shutil.copytree(scored.path, broken)
    ds = Dataset.open(broken)
    # Corrupt the last successful episode's images: the export fails after writing earlier episodes.
    fr = ds.read(S.frames_table("front"))
    last = sorted(fr[S.EPISODE_ID].unique())[-1]
    fr = fr.with_columns(pl.when(pl.col(S.EPISODE_ID) == last).then(pl.lit(b"not an image"))
                         .otherwise(pl.col(S.IMAGE)).alias(S.IMAGE))
    ds.write(S.frames_table("front"), fr)
    with pytest.raises(CarfError, match="cannot be read"):
        L.export_lerobot(Dataset.open(broken), out, L.ExportConfig(overwrite=True))
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name or ".old-" in p.name]
    # --overwrite with a good dataset replaces it.
    r = L.export_lerobot(scored, out, L.ExportConfig(overwrite=True, keep=S.CLASSES))
    assert json.loads((out / L.INFO_PATH).read_text())["total_frames"] == r.frames == 7 * 60


def test_a_killed_export_is_cleaned_up_by_the_next(scored, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "lr"
    # A process that is gone: its pid is free once it has been waited for.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".lr.tmp-{pid}-deadbeef"
    (stale / "data").mkdir(parents=True)
    live = tmp_path / f".lr.tmp-{os.getpid()}-cafebabe"  # a run still going (this process): left alone
    live.mkdir()
    # Killed between the two renames of an --overwrite: the earlier export sits aside and DIR is missing.
    L.export_lerobot(scored, tmp_path / "earlier", L.ExportConfig(cameras=()))
    (tmp_path / "earlier").rename(tmp_path / f".lr.old-{pid}-0badf00d")
    L.export_lerobot(scored, tmp_path / "probe", L.ExportConfig(cameras=()))  # another DIR: nothing of lr touched
    assert stale.exists() and (tmp_path / f".lr.old-{pid}-0badf00d").exists()
    with pytest.raises(CarfError, match="already exists"):  # the earlier export is back in place, so refused
        L.export_lerobot(scored, out, L.ExportConfig())
    assert (out / L.INFO_PATH).is_file() and not stale.exists() and live.exists()


def test_a_persons_corrections_reach_the_export_with_their_label_source(tmp_path):
    """Issue 26: the export takes the person's class where an annotation covers a step (as `curated` does),
    and says per frame where the class came from (`carf.label_source`)."""
    import warnings

    from carf_data.annotate import annotations
    from carf_data.score.stage import apply_thresholds, stored_config

    ds = make_scored(tmp_path / "ds", n_success=2, n_failed=2, num_steps=60, changes=(30,))
    cls = _classes(ds)
    failed = cls.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    # a run of the scorer's failure-critical steps, corrected to progressive by a person
    fc = failed.filter(pl.col(S.SEGMENT_CLASS) == S.FAILURE_CRITICAL).row(0, named=True)
    eid, a = fc[S.EPISODE_ID], fc[S.STEP]
    annotations.add(ds, eid, a, a + 3, S.PROGRESSIVE, author="t")
    with pytest.raises(CarfError, match="stale"):  # the marks apply after `carf score`, as for `carf train`
        L.export_lerobot(Dataset.open(ds.path), tmp_path / "stale", L.ExportConfig(keep=S.CLASSES))
    cfg = stored_config(Dataset.open(ds.path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        apply_thresholds(Dataset.open(ds.path), cfg.tau1, cfg.tau2)
    out = tmp_path / "lr"
    L.export_lerobot(Dataset.open(ds.path), out, L.ExportConfig(keep=S.CLASSES))
    prov = pl.read_parquet(out / L.CARF_EPISODES_PATH)
    data = _data(out).join(prov, on="episode_index").select(
        S.EPISODE_ID, pl.col(L.STEP).cast(pl.Int32).alias(S.STEP), L.CLASS, L.LABEL_SOURCE)
    meta = json.loads((out / L.CARF_META_PATH).read_text())
    codes = meta["label_source_codes"]
    assert codes == {s: i for i, s in enumerate(S.LABEL_SOURCES)}
    got = data.join(cls, on=[S.EPISODE_ID, S.STEP], how="left")
    person = (pl.col(S.EPISODE_ID) == eid) & pl.col(S.STEP).is_between(a, a + 2)
    fixed = got.filter(person)
    assert fixed[L.CLASS].to_list() == [CLASS_CODE[S.PROGRESSIVE]] * 3
    assert fixed[L.LABEL_SOURCE].to_list() == [codes[S.FROM_ANNOTATION]] * 3
    rest = got.filter(~person)
    assert rest[L.CLASS].to_list() == [CLASS_CODE[c] for c in rest[S.SEGMENT_CLASS]]  # the scorer's elsewhere
    want = [codes[S.FROM_EPISODE] if c == S.SUCCESS_CLASS else codes[S.FROM_SCORER] for c in rest[S.SEGMENT_CLASS]]
    assert rest[L.LABEL_SOURCE].to_list() == want

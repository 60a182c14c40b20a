"""`carf label DS` end to end on datasets written through the store, and the stage's contracts."""

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from dataset_factory import make_dataset
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.label.config import OBJECT_KINDS, PAPER_KINDS
from carf_data.label.stage import LabelConfig, NoGripperChangeWarning, label_dataset
from carf_data.label.synthetic_kinds import FLIP_NAME

runner = CliRunner()


def carf(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_label_writes_all_tables_and_a_summary(tmp_path):
    path = tmp_path / "ds"
    make_dataset(path, n_success=3, n_failed=2, num_steps=100, changes=(30, 70))
    res = carf("label", path, "--variants", 2, "--width", 6)
    assert res.exit_code == 0, res.output
    assert "labelled (successful)" in res.stdout and "synthetic variants" in res.stdout and "K" in res.stdout
    ds = Dataset.open(path)
    episodes = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    # Successes close at 30 and open at 70 (K = 3); failures only close (K = 2).
    assert dict(zip(episodes[S.EPISODE_ID], episodes[S.NUM_SUBTASKS], strict=True)) == {
        **{f"success/ep_{i:03d}": 3 for i in range(3)}, **{f"failure/ep_{i:03d}": 2 for i in (3, 4)}}
    subtasks = ds.read(S.SUBTASKS)
    ep0 = subtasks.filter(pl.col(S.EPISODE_ID) == "success/ep_000").sort(S.SUBTASK)
    assert ep0.select(S.START_STEP, S.END_STEP).rows() == [(0, 30), (30, 70), (70, 100)]
    assert subtasks.filter(pl.col(S.EPISODE_ID) == "failure/ep_003").height == 2  # failed episodes too

    labels = ds.read(S.LABELS)
    assert set(labels[S.EPISODE_ID]) == {f"success/ep_{i:03d}" for i in range(3)}
    assert labels.height == 300
    last = labels.filter(pl.col(S.STEP) == 99)[S.PROGRESS]
    assert (last == 1.0).all()
    assert labels.filter(pl.col(S.STEP) == 29)[S.PROGRESS].to_list() == pytest.approx([1 / 3] * 3, abs=1e-6)

    syn = ds.read(S.SYNTHETIC)
    assert syn.schema == pl.from_arrow(S.SCHEMAS[S.SYNTHETIC].empty_table()).schema
    assert set(syn[S.VARIANT_ID]) == {f"success/ep_{i:03d}#syn{v}" for i in range(3) for v in range(2)}
    # The command (action dim 3, 0 open / 1 closed) and the gripper are flipped on perturbed steps only.
    joined = syn.join(ds.read(S.STEPS), on=[S.EPISODE_ID, S.STEP], suffix="_src").join(
        labels, on=[S.EPISODE_ID, S.STEP], suffix="_label")
    cmd = np.array(joined[S.ACTION].to_list())[:, 3]
    cmd_src = np.array(joined[S.ACTION + "_src"].to_list())[:, 3]
    pert = joined[S.PERTURBED].to_numpy()
    np.testing.assert_array_equal(cmd, np.where(pert, 1 - cmd_src, cmd_src))
    np.testing.assert_array_equal(joined[S.GRIPPER].to_numpy(),
                                  np.where(pert, 1 - joined[S.GRIPPER + "_src"].to_numpy(), joined[S.GRIPPER + "_src"]))
    first = joined.filter(pl.col(S.PERTURBED)).group_by(S.VARIANT_ID).agg(pl.col(S.STEP).min().alias("first"))
    j = joined.join(first, on=S.VARIANT_ID)
    before = j.filter(pl.col(S.STEP) < pl.col("first"))
    assert (before[S.PROGRESS] == before[S.PROGRESS + "_label"]).all()
    assert (j.filter(pl.col(S.STEP) >= pl.col("first"))[S.PROGRESS] == 0).all()


def test_labelling_twice_changes_nothing_and_a_new_config_marks_score_stale(tmp_path):
    path = tmp_path / "ds"
    ds = make_dataset(path, n_success=2, n_failed=1, num_steps=60, changes=(30,))
    assert carf("label", path).exit_code == 0
    ds.reload()
    ds.record_stage("score", {}, "fp-score")
    manifest = ds.manifest_path.read_bytes()
    files = sorted(p.relative_to(path) for p in path.rglob("*.parquet"))
    res = carf("label", path, "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["skipped"] is True
    assert json.loads(res.stdout)["k_histogram"] == {"1": 1, "2": 2}  # the failure never closes
    assert ds.manifest_path.read_bytes() == manifest  # not even a timestamp or a part name changed
    assert sorted(p.relative_to(path) for p in path.rglob("*.parquet")) == files

    # An ingest that rewrites an episodes part under the same name (num_subtasks null) is noticed.
    part = ds.parts(S.EPISODES)[0]
    ds.write_part(S.EPISODES, ds.read(S.EPISODES).with_columns(pl.lit(None).alias(S.NUM_SUBTASKS)), part=part)
    res = carf("label", path)
    assert res.exit_code == 0 and "current" not in res.stdout
    assert ds.parts(S.EPISODES) == [part] and ds.read(S.EPISODES)[S.NUM_SUBTASKS].null_count() == 0
    manifest = ds.manifest_path.read_bytes()

    res = carf("label", path, "--beta", 2.0)
    assert res.exit_code == 0, res.output
    ds.reload()
    assert ds.stage("score")["status"] == "stale"
    assert ds.stage("label")["config"]["beta"] == 2.0
    assert ds.manifest_path.read_bytes() != manifest
    # Old parts were swept: one part per table.
    assert all(len(list((path / t).glob("*.parquet"))) == 1 for t in (S.SUBTASKS, S.LABELS, S.SYNTHETIC, S.EPISODES))


def test_no_gripper_change_gives_one_subtask_and_a_warning(tmp_path):
    path = tmp_path / "ds"
    make_dataset(path, n_success=2, n_failed=0, num_steps=50, changes=())
    res = carf("label", path)
    assert res.exit_code == 0, res.output
    assert "no gripper change" in res.stderr and "K = 1" in res.stderr and "(2 successful)" in res.stderr
    ds = Dataset.open(path)
    assert ds.read(S.EPISODES)[S.NUM_SUBTASKS].to_list() == [1, 1]
    p = ds.read(S.LABELS).sort(S.EPISODE_ID, S.STEP)[S.PROGRESS].to_numpy()
    assert p[0] == 0 and p[49] == 1.0 and p[19] == 0 and p[20] > 0  # one ramp over the last t0 = 30 steps
    with pytest.warns(NoGripperChangeWarning, match="success/ep_000"):
        label_dataset(ds, LabelConfig(seed=1))


def test_missing_gripper_is_one_line_naming_episode_and_mapping_field(tmp_path):
    path = tmp_path / "ds"
    ds = make_dataset(path, n_success=2, n_failed=1, num_steps=40)
    steps = ds.read(S.STEPS)
    gone = pl.when(pl.col(S.EPISODE_ID) == "failure/ep_002").then(None).otherwise(pl.col(S.GRIPPER))
    ds.write(S.STEPS, steps.with_columns(gone.alias(S.GRIPPER)))
    res = carf("label", path)
    assert res.exit_code == 2
    line = res.stderr.strip()
    assert "\n" not in line and "Traceback" not in res.output
    assert "failure/ep_002" in line and 'gripper = "<topic>.<field>"' in line and "[fields]" in line
    # A gripper missing at some steps only is a different mistake (a stale topic), named by step.
    gap = pl.when((pl.col(S.EPISODE_ID) == "success/ep_001") & (pl.col(S.STEP) >= 7)).then(float("nan")).otherwise(
        pl.col(S.GRIPPER))
    ds.write(S.STEPS, steps.with_columns(gap.alias(S.GRIPPER)))
    res = carf("label", path)
    assert res.exit_code == 2 and "success/ep_001" in res.stderr and "first at step 7" in res.stderr


def test_bad_flags_and_missing_convention_are_user_errors(tmp_path):
    path = tmp_path / "ds"
    ds = make_dataset(path, n_success=1, n_failed=0, num_steps=40)
    res = carf("label", path, "--open-threshold", 0.7)
    assert res.exit_code == 2 and "--open-threshold" in res.stderr
    ingest = ds.stage("ingest")
    ds.record_stage("ingest", {**ingest["config"], "gripper": {}}, ingest["fingerprint"])
    res = carf("label", path)
    assert res.exit_code == 2 and "action_index" in res.stderr and "--variants 0" in res.stderr
    assert carf("label", path, "--variants", 0).exit_code == 0
    assert Dataset.open(path).read(S.SYNTHETIC).height == 0


def test_stage_summary_counts(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=60, changes=(20, 40))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every episode changes: no K = 1 warning
        s = label_dataset(ds, LabelConfig(variants=3, width=5, seed=3))
    assert (s.episodes, s.labelled, s.failed, s.steps, s.label_rows) == (3, 2, 1, 180, 120)
    assert s.k_histogram == {2: 1, 3: 2} and s.variants == 6 and s.synthetic_rows == 360
    assert s.perturbed_steps == int(ds.read(S.SYNTHETIC)[S.PERTURBED].sum()) > 0
    again = label_dataset(ds, LabelConfig(variants=3, width=5, seed=3))
    assert again.skipped and again.k_histogram == s.k_histogram


SAMPLES = Path(__file__).resolve().parents[1] / "samples"


def test_label_after_real_ingest_of_sample_mcaps(tmp_path):
    """Real MCAP recordings of the pick-lift task through `carf ingest`, then `carf label`: successes
    grasp once (K = 2), a slip closes and reopens (K = 3), a missed grasp never closes (K = 1)."""
    src = tmp_path / "rec"
    for rel in ("success/pick_lift_0000.mcap", "success/pick_lift_0001.mcap", "failure/pick_lift_0001_slip.mcap",
                "failure/pick_lift_0000_no_grasp.mcap"):
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SAMPLES / rel, src / rel)
    res = carf("ingest", src, "--mapping", SAMPLES / "mapping.toml", "--out", tmp_path / "ds")
    assert res.exit_code == 0, res.output
    res = carf("label", tmp_path / "ds")
    assert res.exit_code == 0, res.output
    ds = Dataset.open(tmp_path / "ds")
    k = dict(ds.read(S.EPISODES).select(S.EPISODE_ID, S.NUM_SUBTASKS).rows())
    # Labelling keeps ingest's one-part-per-source layout: a second ingest finds every source unchanged.
    res = carf("ingest", src, "--mapping", SAMPLES / "mapping.toml", "--out", tmp_path / "ds", "--json")
    assert res.exit_code == 0 and '"unchanged": 4' in res.stdout, res.stdout
    assert "current" in carf("label", tmp_path / "ds").stdout
    assert sorted(k.values()) == [1, 2, 2, 3]
    assert k["failure/pick_lift_0001_slip"] == 3 and k["failure/pick_lift_0000_no_grasp"] == 1
    labels = ds.read(S.LABELS)
    last = labels.group_by(S.EPISODE_ID).agg(pl.col(S.PROGRESS).sort_by(S.STEP).last())
    assert last.height == 2 and (last[S.PROGRESS] == 1.0).all()
    # The sample's mapping names its block ([fields] objects): the default kinds are carf's, not the paper's.
    assert ds.stage("label")["config"]["kinds"] == list(OBJECT_KINDS) and ds.stage("label")["config"]["objects"]
    # The sample rig commands the gripper with -1 (open) / +1 (close) in the last action dimension.
    syn = ds.read(S.SYNTHETIC).join(ds.read(S.STEPS), on=[S.EPISODE_ID, S.STEP], suffix="_src")
    syn = syn.filter(pl.col(S.VARIANT_ID).str.contains("#" + FLIP_NAME))  # the flips (object_offset: the state)
    cmd = np.array([a[-1] for a in syn[S.ACTION].to_list()])
    src_cmd = np.array([a[-1] for a in syn[S.ACTION + "_src"].to_list()])
    np.testing.assert_allclose(cmd, np.where(syn[S.PERTURBED].to_numpy(), -src_cmd, src_cmd), atol=1e-6)


def test_episode_without_success_label_gets_subtasks_only(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=60, changes=(30,))
    eps = ds.read(S.EPISODES)
    unknown = pl.when(pl.col(S.EPISODE_ID) == "success/ep_001").then(None).otherwise(pl.col(S.SUCCESS))
    ds.write(S.EPISODES, eps.with_columns(unknown.alias(S.SUCCESS)))
    with pytest.warns(NoGripperChangeWarning, match="0 successful"):  # the failure never closes
        s = label_dataset(ds, LabelConfig(variants=1))
    assert (s.labelled, s.failed, s.unknown) == (1, 1, 1)
    assert set(ds.read(S.LABELS)[S.EPISODE_ID]) == {"success/ep_000"}
    assert set(ds.read(S.SYNTHETIC)[S.EPISODE_ID]) == {"success/ep_000"}
    assert "success/ep_001" in set(ds.read(S.SUBTASKS)[S.EPISODE_ID])


def test_default_kinds_follow_the_objects_and_the_paper_setup_is_one_flag_away(tmp_path):
    """Without objects the default is the paper's flips; with objects (the mapping's or --objects) carf's
    OBJECT_KINDS; --kinds flip gives the paper's setup back. What the stage records is the resolved list."""
    assert LabelConfig().resolved().kinds == PAPER_KINDS
    assert LabelConfig(objects=(3,)).resolved().kinds == OBJECT_KINDS
    assert LabelConfig(kinds=PAPER_KINDS, objects=(3,)).resolved().kinds == PAPER_KINDS
    path = tmp_path / "ds"
    make_dataset(path, n_success=3, n_failed=1, num_steps=80, changes=(40,))
    for flags, want in (((), PAPER_KINDS), (("--objects", 3), OBJECT_KINDS), (("--objects", 3, "--kinds", "flip"),
                                                                              PAPER_KINDS)):
        res = carf("label", path, "--variants", 1, "--force", *flags)
        assert res.exit_code == 0, res.output
        assert Dataset.open(path).stage("label")["config"]["kinds"] == list(want), flags
        assert ",".join(want) in res.stdout  # the summary says which kinds it made
        ids = Dataset.open(path).read(S.SYNTHETIC)[S.VARIANT_ID].unique().to_list()
        assert {v.rsplit("#", 1)[1].rstrip("0123456789") for v in ids} == {
            FLIP_NAME if k == "flip" else k for k in want}


def test_object_shift_is_recorded_and_refused_when_malformed(tmp_path):
    """--object-shift MIN,MAX reaches the stage (recorded, and a new value relabels); a malformed or
    non-positive range is one line naming the flag, and nothing is relabelled."""
    path = tmp_path / "ds"
    make_dataset(path, n_success=3, n_failed=1, num_steps=80, changes=(40,))
    assert carf("label", path, "--variants", 1, "--objects", 3).exit_code == 0
    before = Dataset.open(path).stage("label")
    assert before["config"]["object_shift"] == list(LabelConfig.object_shift)
    res = carf("label", path, "--variants", 1, "--objects", 3, "--object-shift", "0.25,0.5")
    assert res.exit_code == 0, res.output
    after = Dataset.open(path).stage("label")
    assert after["config"]["object_shift"] == [0.25, 0.5] and after["fingerprint"] != before["fingerprint"]
    for bad in ("0.5", "0,1", "2,1", "a,b", "nan,1", "1,inf"):
        res = carf("label", path, "--variants", 1, "--objects", 3, "--object-shift", bad)
        assert res.exit_code == 2 and "--object-shift" in res.stderr and "Traceback" not in res.output, bad
    assert Dataset.open(path).stage("label")["fingerprint"] == after["fingerprint"]


def test_the_shift_enters_the_fingerprint_only_where_it_changes_the_labels(tmp_path):
    """object_shift is part of the label fingerprint with object_offset at any value but the one it had before
    it was a knob (those labels stay current); with flips only it changes nothing and is left out."""
    from dataclasses import asdict

    from carf_data.core.store import fingerprint
    from carf_data.label import synthetic_kinds as SK
    from carf_data.label.stage import _fingerprint

    ds = make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=60, changes=(30,))

    def fp(**kw):
        return _fingerprint(ds, LabelConfig(objects=(3,), **kw).resolved(), {})

    assert fp(kinds=("flip",)) == fp(kinds=("flip",), object_shift=(0.5, 1.0))
    assert len({fp(), fp(object_shift=SK.LEGACY_OBJECT_SHIFT), fp(object_shift=(0.5, 1.0))}) == 3
    # at the old value, the fingerprint is the one computed before the knob existed (no object_shift key)
    cfg = asdict(LabelConfig(objects=(3,)).resolved())
    del cfg["object_shift"]
    assert fp(object_shift=SK.LEGACY_OBJECT_SHIFT) == fingerprint(
        {"config": cfg, "gripper": {}, "inputs": {t: ds.parts(t) for t in (S.EPISODES, S.STEPS)}})

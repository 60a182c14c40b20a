"""`carf score DS` end to end on datasets labelled by the real `carf label`, and the stage's contracts."""

from __future__ import annotations

import json
import shutil

import numpy as np
import polars as pl
import pytest
import torch
from dataset_factory import make_dataset
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.score import chunks, failure_position, scorer, segments
from carf_data.score import stage as score
from carf_data.score.stage import ScoreConfig, reclassify, score_dataset

torch.set_num_threads(1)
runner = CliRunner()
FAST = scorer.ScorerConfig(epochs=3, hidden=64)


def carf(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """A labelled dataset (6 successes, 3 failures, K = 2) scored once through the CLI."""
    path = tmp_path_factory.mktemp("scored") / "ds"
    make_labelled(path, n_success=6, n_failed=3, num_steps=100, changes=(50,))
    res = carf("score", path, "--epochs", 3, "--hidden", 64)
    assert res.exit_code == 0, res.output
    return path, res


@pytest.fixture
def copy(scored, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(scored[0], dst)
    return Dataset.open(dst)


def test_score_writes_scores_segments_curated_per_schema(scored):
    path, res = scored
    ds = Dataset.open(path)
    eps, sc = ds.read(S.EPISODES), ds.read(S.SCORES)
    # One row per chunk start of every episode, successful ones included.
    assert len(sc) == int(eps[S.NUM_STEPS].sum()) and sc.columns == S.SCHEMAS[S.SCORES].names
    pred = np.stack(sc[S.PROGRESS_PRED].to_numpy())
    assert pred.shape[1] == 16
    assert np.array_equal(sc[S.IMPORTANCE].to_numpy(), chunks.importance(pred))
    ok = set(eps.filter(pl.col(S.SUCCESS))[S.EPISODE_ID])
    cls = sc.with_columns(pl.col(S.EPISODE_ID).is_in(sorted(ok)).alias("ok"))
    assert (cls.filter("ok")[S.SEGMENT_CLASS] == S.SUCCESS_CLASS).all()
    assert S.SUCCESS_CLASS not in cls.filter(~pl.col("ok"))[S.SEGMENT_CLASS].to_list()
    # Segments tile every episode; curated = success + progressive + failure-critical chunks.
    seg = ds.read(S.SEGMENTS).sort(S.EPISODE_ID, S.START_STEP)
    for (eid,), part in seg.group_by(S.EPISODE_ID):
        n = int(eps.filter(pl.col(S.EPISODE_ID) == eid)[S.NUM_STEPS][0])
        assert part[S.START_STEP][0] == 0 and part[S.END_STEP][-1] == n
        assert part[S.START_STEP][1:].to_list() == part[S.END_STEP][:-1].to_list()
    cur = ds.read(S.CURATED)
    assert S.INDETERMINATE not in cur[S.CLASS].to_list()
    assert len(cur) == int(sc[S.SEGMENT_CLASS].is_in(list(S.CURATED_CLASSES)).sum())
    # The stage record and the metrics.
    st = ds.stage("score")
    assert st["status"] == "current" and st["config"]["horizon"] == 16
    assert st["config"]["tau1"] == pytest.approx(0.125) and st["config"]["tau2"] == pytest.approx(-0.125)  # K = 2
    m = ds.manifest["metrics"]["score"]
    assert m["val_mse"] is not None and 0 <= m["false_alarm"] <= 1 and 0 <= m["recall"] <= 1
    assert m["real_failures_with_step"] == 3 and m["real_recall"] is not None
    assert sum(m["class_fractions"].values()) == pytest.approx(1.0)
    assert (path / "scorer" / "model.safetensors").is_file() and (path / "scorer" / "config.json").is_file()
    for word in ("progressive", "failure_critical", "indeterminate", "validation MSE", "scores",
                 "post-failure progressive rate"):
        assert word in res.output
    # The failure-position shares in the stage record, as failure_position.summary computes them.
    pos = st[failure_position.KEY]
    assert pos == failure_position.summary(sc, eps, 16) and pos["episodes"] == 3
    assert failure_position.HEADLINE in pos and set(pos["modes"]) >= {failure_position.ALL_MODES}


def test_threshold_only_rescoring_does_not_call_the_model(copy, monkeypatch):
    before = copy.read(S.SCORES)

    def boom(*a, **k):
        raise AssertionError("the scorer was called")

    for name in ("predict", "load", "train_scorer"):
        monkeypatch.setattr(scorer, name, boom)
    r = score_dataset(copy, ScoreConfig(scorer=FAST, tau1=0.05, tau2=-0.2))  # no wall-clock assert: shared CPUs
    assert r.path == "reclassified" and not r.trained
    after = Dataset.open(copy.path).read(S.SCORES)
    assert after[S.PROGRESS_PRED].to_list() == before[S.PROGRESS_PRED].to_list()
    failed = ~after[S.EPISODE_ID].str.starts_with("success").to_numpy()
    want = segments.classify(after[S.IMPORTANCE].to_numpy()[failed], 0.05, -0.2)
    assert after[S.SEGMENT_CLASS].to_numpy()[failed].tolist() == want.tolist()
    st = Dataset.open(copy.path).stage("score")
    assert st["config"]["tau1"] == 0.05
    # The failure-position shares follow the new classes.
    assert st[failure_position.KEY] == r.failure_position == failure_position.summary(
        after, copy.read(S.EPISODES), 16)


def test_same_inputs_twice_writes_nothing_and_reclassify_is_pure(copy):
    parts = {t: copy.parts(t) for t in (S.SCORES, S.SEGMENTS, S.CURATED)}
    cfg = ScoreConfig(scorer=FAST)
    r = score_dataset(copy, cfg)
    assert r.path == "unchanged"
    stored = copy.stage("score")[failure_position.KEY]
    assert stored is not None and r.failure_position == stored
    assert {t: copy.parts(t) for t in parts} == parts
    sc, seg = reclassify(copy, tau1=0.3)
    assert {t: copy.parts(t) for t in parts} == parts  # no writes
    assert (sc.filter(pl.col(S.SEGMENT_CLASS) == S.PROGRESSIVE)[S.IMPORTANCE] >= 0.3).all()
    assert seg.columns == S.SCHEMAS[S.SEGMENTS].names
    with pytest.raises(CarfError, match="tau2"):
        reclassify(copy, tau1=-0.5)


def test_scorer_is_reused_while_inputs_are_unchanged_and_retrain_forces_training(copy):
    before = copy.read(S.SCORES)
    copy.drop(S.SCORES)
    r = score_dataset(copy, ScoreConfig(scorer=FAST))
    assert r.path == "scored" and not r.trained
    assert copy.read(S.SCORES)[S.IMPORTANCE].to_list() == before[S.IMPORTANCE].to_list()
    assert score_dataset(copy, ScoreConfig(scorer=FAST), retrain=True).trained
    assert score_dataset(copy, ScoreConfig(scorer=scorer.ScorerConfig(epochs=2, hidden=64))).trained  # new config


def _one_line_error(res, *words):
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert "\n" not in line and "Traceback" not in res.output
    for w in words:
        assert w in line, line


def test_unlabelled_dataset_is_a_one_line_error(tmp_path):
    make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=40)
    _one_line_error(carf("score", tmp_path / "ds"), "not labelled", "carf label")


def test_no_successful_episodes_cannot_train(tmp_path):
    make_labelled(tmp_path / "ds", n_success=0, n_failed=3, num_steps=40)
    _one_line_error(carf("score", tmp_path / "ds"), "no successful episodes", "cannot be trained")


def test_no_failed_episodes_trains_and_says_so(tmp_path):
    make_labelled(tmp_path / "ds", n_success=3, n_failed=0, num_steps=40)
    res = carf("score", tmp_path / "ds", "--epochs", 1)
    assert res.exit_code == 0, res.output
    assert "no failed episodes" in res.output
    assert set(Dataset.open(tmp_path / "ds").read(S.SCORES)[S.SEGMENT_CLASS]) == {S.SUCCESS_CLASS}


def test_observation_sizes_that_differ_are_a_one_line_error(tmp_path):
    ds = make_labelled(tmp_path / "ds", n_success=3, n_failed=1, num_steps=40)
    steps = ds.read(S.STEPS)
    wide = pl.when(pl.col(S.EPISODE_ID) == "failure/ep_003").then(
        pl.col(S.STATE).list.concat(pl.lit([0.0], dtype=pl.List(pl.Float32)))).otherwise(pl.col(S.STATE))
    ds.write(S.STEPS, steps.with_columns(wide.alias(S.STATE)))
    _one_line_error(carf("score", tmp_path / "ds"), "failure/ep_003", "7 values", "6")


def test_bad_threshold_flags_are_user_errors(scored, tmp_path):
    shutil.copytree(scored[0], tmp_path / "ds")
    _one_line_error(carf("score", tmp_path / "ds", "--tau1", "0.1", "--tau2", "0.2"), "tau2", "below tau1")
    _one_line_error(carf("score", tmp_path / "ds", "--val-share", "1.5"), "--val-share")


def test_rrd_flag_writes_the_view_after_scoring(scored, tmp_path):
    pytest.importorskip("carf_data.view")  # the viewer is another stage's module
    shutil.copytree(scored[0], tmp_path / "ds")
    rrd = tmp_path / "view.rrd"
    res = carf("score", tmp_path / "ds", "--epochs", 3, "--hidden", 64, "--tau1", 0.2, "--rrd", rrd)
    assert res.exit_code == 0, res.output
    assert "re-classified" in res.output and str(rrd) in res.output.replace("\n", "")
    # The viewer writes a recording (a file, or a folder of one .rrd per episode).
    files = [rrd] if rrd.is_file() else sorted(rrd.glob("*.rrd"))
    assert files and all(f.stat().st_size > 0 for f in files)


def test_score_module_defaults_are_the_cli_defaults():
    from carf_data.score.thresholds import default_thresholds

    assert ScoreConfig().scorer == scorer.ScorerConfig()
    assert scorer.ScorerConfig().lr == 3e-4 and scorer.ScorerConfig().batch_size == 64
    assert scorer.ScorerConfig().epochs == 10 and scorer.ScorerConfig().horizon == 16
    assert default_thresholds(2) == (0.125, -0.125)
    assert score.STAGE == "score"


def test_held_out_split_is_per_task_seeded_and_never_takes_all():
    eps = pl.DataFrame({S.EPISODE_ID: [f"e{i}" for i in range(12)], S.TASK: ["a"] * 10 + ["b"] * 2,
                        S.SUCCESS: [True] * 9 + [False] + [True, True]})
    held = score._split(eps, 0.2, seed=0)
    assert len(held & {f"e{i}" for i in range(9)}) == 2 and len(held & {"e10", "e11"}) == 1
    assert "e9" not in held and held == score._split(eps, 0.2, seed=0)
    assert score._split(eps, 0.0, seed=0) == set()


@pytest.mark.slow
def test_bundled_sample_end_to_end(tmp_path):
    """ingest + label + score + audit --apply on samples/ (40 successes, 16 failures; ~30 s)."""
    from pathlib import Path

    samples = Path(__file__).resolve().parents[1] / "samples"
    if not (samples / "mapping.toml").is_file():
        pytest.skip("samples/ not recorded")
    ds = tmp_path / "ds"
    assert carf("ingest", samples, "--mapping", samples / "mapping.toml", "--out", ds).exit_code == 0
    assert carf("label", ds).exit_code == 0
    res = carf("score", ds)
    assert res.exit_code == 0, res.output
    m = Dataset.open(ds).manifest["metrics"]["score"]
    # The scorer fits held-out successful episodes far better than a constant (measured: 0.0023 vs 0.155).
    assert m["val_mse_success"] < 0.1 * m["constant_mse_success"]
    assert m["false_alarm"] <= 0.05 and m["real_failures_with_step"] == 16
    assert carf("audit", ds, "--apply").exit_code == 0
    d = Dataset.open(ds)
    rec = d.manifest["metrics"]["audit"]["recommended"]["pick_lift"]
    m = d.manifest["metrics"]["score"]
    assert rec["budget_met"] and m["false_alarm"] <= 0.05
    assert m["recall"] >= d.manifest["metrics"]["audit"]["default"]["pick_lift"]["recall"]
    assert m["real_recall"] >= 0.5  # measured 0.94


def test_object_state_default_follows_the_labelled_kinds(tmp_path):
    """`carf score` without --object-state/--no-object-state: the object-aware state where the synthetic kinds
    move an object (carf label's default with objects), off for the paper's flips; an explicit flag wins.
    The stage records the resolved value."""
    from carf_data.label.config import OBJECT_KINDS, PAPER_KINDS

    path = tmp_path / "ds"
    make_dataset(path, n_success=4, n_failed=2, num_steps=80, changes=(40,))
    fast = ("--epochs", 1, "--hidden", 16, "--no-blind-spot", "--retrain")
    for label_flags, score_flags, want in ((("--objects", 3), (), True), (("--objects", 3), ("--no-object-state",), False),
                                           (("--objects", 3, "--kinds", ",".join(PAPER_KINDS)), (), False),
                                           ((), (), False)):
        res = carf("label", path, "--variants", 1, "--force", *label_flags)
        assert res.exit_code == 0, res.output
        res = carf("score", path, *fast, *score_flags)
        assert res.exit_code == 0, res.output
        ds = Dataset.open(path)
        kinds = ds.stage("label")["config"]["kinds"]
        assert ds.stage("score")["config"]["object_state"] is want, (label_flags, score_flags, kinds)
        assert (kinds == list(OBJECT_KINDS)) == (bool(label_flags) and "--kinds" not in label_flags)
        cfg = json.loads((path / "scorer" / "config.json").read_text())
        assert cfg["obs_dim"] == 6 + 1 + (3 if want else 0)

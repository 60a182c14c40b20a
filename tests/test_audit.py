"""`carf audit DS`: the sweep's numbers, the recommendation rule, report.md and its PNG plots."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import torch
from PIL import Image
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.audit import stage as audit
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.score import detection, failure_position
from carf_data.score.scorer import ScorerConfig
from carf_data.score.stage import ScoreConfig, score_dataset

torch.set_num_threads(1)
runner = CliRunner()


def _heldout() -> pl.DataFrame:
    """Two held-out synthetic variants (onsets 10 and 30) and one successful episode, 40 chunks each."""
    g_syn0 = np.zeros(40)
    g_syn0[12] = -0.3  # a clear drop 2 steps after onset 10
    g_syn1 = np.zeros(40)
    g_syn1[31] = -0.08  # a faint drop after onset 30
    g_ok = np.zeros(40)
    g_ok[5] = -0.06  # one false alarm at tau2 >= -0.06
    g_ok[20:25] = 0.2
    gain = np.zeros(40)
    gain[20:25] = 0.3
    rows = []
    for kind, name, g, onset, lg in (("synthetic", "v0", g_syn0, 10, np.zeros(40)),
                                     ("synthetic", "v1", g_syn1, 30, np.zeros(40)),
                                     ("success", "e0", g_ok, None, gain)):
        rows.append(pl.DataFrame({
            detection.KIND: [kind] * 40, detection.SEQUENCE: [name] * 40, S.TASK: ["t"] * 40,
            S.START_STEP: pl.Series(np.arange(40), dtype=pl.Int32), S.IMPORTANCE: pl.Series(g, dtype=pl.Float32),
            detection.LABEL_GAIN: pl.Series(lg, dtype=pl.Float32),
            detection.ONSET: pl.Series([onset] * 40, dtype=pl.Int64),
            detection.ONSET_LABEL: pl.Series([0.5] * 40, dtype=pl.Float32)}))
    return pl.concat(rows)


def test_sweep_counts_fractions_recall_and_false_alarms_exactly():
    failed_g = np.array([-0.5, -0.1, 0.0, 0.05, 0.3])
    t = audit.sweep(failed_g, _heldout(), [0.1, 0.25], [-0.2, -0.07, -0.05], horizon=16)
    row = t.filter((pl.col("tau1") == 0.1) & (pl.col("tau2") == -0.07)).row(0, named=True)
    assert row["progressive"] == pytest.approx(1 / 5) and row["failure_critical"] == pytest.approx(2 / 5)
    assert row["indeterminate"] == pytest.approx(2 / 5)
    assert row["recall"] == 1.0 and row["false_alarm"] == 0.0  # -0.08 <= -0.07; -0.06 is not
    loose = t.filter(pl.col("tau2") == -0.05).row(0, named=True)
    assert loose["false_alarm"] == pytest.approx(1 / 40)
    assert t.filter(pl.col("tau2") == -0.2)["recall"][0] == 0.5  # only the clear drop
    assert len(t) == 6


def test_recommendation_is_best_recall_within_the_false_alarm_budget():
    t = audit.sweep(np.zeros(3), _heldout(), [0.1, 0.25], [-0.2, -0.07, -0.05], horizon=16)
    rec = audit.recommend(t, budget=0.0)
    assert rec == {"tau1": 0.1, "tau2": -0.07, "budget_met": True}  # -0.05 has recall 1 but a false alarm
    assert audit.recommend(t, budget=0.05)["tau2"] == -0.07  # tie on recall: the lower false alarm wins


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    path = tmp_path_factory.mktemp("audit") / "ds"
    make_labelled(path, n_success=6, n_failed=3, num_steps=100, changes=(50,))
    score_dataset(Dataset.open(path), ScoreConfig(scorer=ScorerConfig(epochs=3, hidden=64)))
    return path


def test_audit_writes_report_and_plots_and_prints_the_table(scored, tmp_path):
    res = runner.invoke(app, ["audit", str(scored), "--out", str(tmp_path / "rep")])
    assert res.exit_code == 0, res.output
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "recommended" in report and "in use" in report and "## Sweep" in report
    pngs = sorted((tmp_path / "rep").glob("*.png"))
    assert {p.name for p in pngs} == {"importance_K2.png", "detection.png"}
    for p in pngs:
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 300
        assert f"]({p.name})" in report
    assert "recommended" in res.output and "false alarm" in res.output
    ds = Dataset.open(scored)
    m = ds.manifest["metrics"]["audit"]
    rec = m["recommended"]["toy"]
    assert rec["tau2"] < rec["tau1"] and rec["K"] == 2
    if rec["budget_met"]:
        assert rec["false_alarm"] <= m["false_alarm_budget"]
    # every pair of the grid (plus the pair in use) with tau2 < tau1 is in the sweep
    n1 = len(set(np.round(np.array(audit.GRID) / 2, 6)) | {0.125})
    assert f"| {0.125:.3f} | {-0.125:.3f} |" in report
    assert report.count("\n| 0.") >= n1
    # Failure-position shares at the pair in use are the score stage's; the recommended pair's are reported too.
    pos = m[failure_position.KEY]
    assert pos["in use"] == ds.stage("score")[failure_position.KEY]
    assert pos["recommended"][failure_position.HEADLINE] is not None
    assert "## Classes before / spanning / after" in report and "| recommended | no_grasp | after |" in report
    assert "post-failure progressive rate" in res.output


def test_audit_before_score_is_a_one_line_error(tmp_path):
    make_labelled(tmp_path / "ds", n_success=2, n_failed=1, num_steps=40)
    res = runner.invoke(app, ["audit", str(tmp_path / "ds")])
    assert res.exit_code == 2 and "carf score" in res.stderr and "\n" not in res.stderr.strip()


def test_apply_reclassifies_with_the_recommended_pair_without_the_model(scored, tmp_path, monkeypatch):
    import shutil

    from carf_data.score import scorer

    shutil.copytree(scored, tmp_path / "ds")

    def boom(*a, **k):
        raise AssertionError("the scorer was called")

    for name in ("predict", "load", "train_scorer"):
        monkeypatch.setattr(scorer, name, boom)
    res = runner.invoke(app, ["audit", str(tmp_path / "ds"), "--apply"])
    assert res.exit_code == 0, res.output
    ds = Dataset.open(tmp_path / "ds")
    rec = ds.manifest["metrics"]["audit"]["recommended"]["toy"]
    cfg = ds.stage("score")["config"]
    assert (cfg["tau1"], cfg["tau2"]) == (rec["tau1"], rec["tau2"])
    assert cfg["scorer"]["epochs"] == 3  # the scorer settings it was trained with are kept
    fc = ds.read(S.SCORES).filter(pl.col(S.SEGMENT_CLASS) == S.FAILURE_CRITICAL)
    assert (fc[S.IMPORTANCE] <= rec["tau2"] + 1e-7).all()

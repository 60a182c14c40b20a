"""The audit's agreement with the annotations (issue 15, item 4): kappa and per-class precision /
recall against hand-computed values, and `carf audit --target annotations` finding the pair a
person's labels were drawn from, with the count of annotated chunks and the too-few warning."""

from __future__ import annotations

import shutil

import numpy as np
import polars as pl
import pytest
import torch
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.annotate import annotations
from carf_data.audit import agreement
from carf_data.audit import stage as audit
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.score import segments
from carf_data.score.scorer import ScorerConfig
from carf_data.score.stage import ScoreConfig, score_dataset

torch.set_num_threads(1)
runner = CliRunner()
P, F, I = (segments.CODE[c] for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE))  # noqa: E741


def test_kappa_precision_recall_by_hand():
    # rows = person, columns = scorer: [[20, 5, 0], [10, 15, 0], [0, 0, 0]] over (P, F, I).
    person = np.array([P] * 25 + [F] * 25)
    scorer = np.array([P] * 20 + [F] * 5 + [P] * 10 + [F] * 15)
    c = agreement.confusion(person, scorer)
    assert c.tolist() == [[20, 5, 0], [10, 15, 0], [0, 0, 0]]
    m = agreement.measures(c)
    # p_o = 35/50 = 0.7; p_e = (25*30 + 25*20) / 50^2 = 0.5; kappa = (0.7 - 0.5) / 0.5 = 0.4
    assert m["agreement"] == pytest.approx(0.7) and m["kappa"] == pytest.approx(0.4)
    assert m["precision_progressive"] == pytest.approx(20 / 30) and m["recall_progressive"] == pytest.approx(20 / 25)
    assert m["precision_failure_critical"] == pytest.approx(15 / 20)
    assert m["recall_failure_critical"] == pytest.approx(15 / 25)
    assert m["precision_indeterminate"] is None and m["recall_indeterminate"] is None  # nobody said it
    assert agreement.measures(agreement.confusion(person, person))["kappa"] == pytest.approx(1.0)
    # Both sides one class: chance agreement is total, kappa undefined.
    assert agreement.measures(agreement.confusion(np.array([I, I]), np.array([I, I])))["kappa"] is None
    assert agreement.measures(np.zeros((3, 3), int))["kappa"] is None


def test_sweep_classifies_like_the_score_stage():
    g = np.array([-0.3, -0.1, 0.0, 0.1, 0.3])
    person = segments.classify_codes(g, 0.2, -0.2)
    t = agreement.sweep(g, person, [0.05, 0.2], [-0.2, -0.05])
    best = t.sort("kappa", descending=True).row(0, named=True)
    assert (best["tau1"], best["tau2"], best["kappa"]) == (0.2, -0.2, pytest.approx(1.0))
    assert len(t) == 4


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    path = tmp_path_factory.mktemp("agree") / "ds"
    make_labelled(path, n_success=6, n_failed=3, num_steps=100, changes=(50,))
    score_dataset(Dataset.open(path), ScoreConfig(scorer=ScorerConfig(epochs=3, hidden=64)))
    return path


def _annotate_as(ds: Dataset, tau1: float, tau2: float, author: str = "t") -> int:
    """Annotate every chunk of the failed episodes with its class at (tau1, tau2), one annotation per run."""
    sc = ds.read(S.SCORES).join(ds.read(S.EPISODES).filter(~pl.col(S.SUCCESS)).select(S.EPISODE_ID),
                                on=S.EPISODE_ID).sort(S.EPISODE_ID, S.START_STEP)
    codes = segments.classify_codes(sc[S.IMPORTANCE].to_numpy(), tau1, tau2)
    first, a, b, c, _ = segments.runs(sc[S.EPISODE_ID].to_numpy(), sc[S.START_STEP].to_numpy(), codes,
                                      sc[S.IMPORTANCE].to_numpy())
    csv = ds.path.parent / "mine.csv"
    pl.DataFrame({S.EPISODE_ID: sc[S.EPISODE_ID].to_numpy()[first], S.START_STEP: a, S.END_STEP: b,
                  S.CLASS: segments.class_names(c)}).write_csv(csv)
    annotations.import_rows(ds, csv, author=author)
    return len(sc)


def test_target_annotations_recommends_the_pair_the_person_agrees_with(scored, tmp_path):
    path = tmp_path / "ds"
    shutil.copytree(scored, path)
    ds = Dataset.open(path)
    current = next(iter(ds.stage("score")["config"]["thresholds"].values()))
    k = current["K"]
    g = ds.read(S.SCORES)[S.IMPORTANCE].to_numpy()
    # The person's pair: a grid pair that classifies the failed chunks differently from the one in use.
    tau1, tau2 = round(0.1 / k, 6), round(-0.05 / k, 6)
    assert not np.array_equal(segments.classify_codes(g, tau1, tau2),
                              segments.classify_codes(g, current["tau1"], current["tau2"]))
    n = _annotate_as(ds, tau1, tau2)
    res = runner.invoke(app, ["audit", str(path), "--target", "annotations", "--budget", "1"])
    assert res.exit_code == 0, res.output
    assert f"agreement with {n} annotated chunk(s) in 3 episode(s)" in res.output
    r = audit.audit_dataset(Dataset.open(path), audit.AuditConfig(target="annotations", false_alarm_budget=1.0))
    rec = next(iter(r.recommended.values()))
    assert rec["kappa"] == pytest.approx(1.0)
    # The recommended pair labels the annotated chunks exactly as the person did.
    failed = Dataset.open(path).read(S.SCORES).join(
        Dataset.open(path).read(S.EPISODES).filter(~pl.col(S.SUCCESS)).select(S.EPISODE_ID), on=S.EPISODE_ID)
    fg = failed[S.IMPORTANCE].to_numpy()
    assert np.array_equal(segments.classify_codes(fg, rec["tau1"], rec["tau2"]), segments.classify_codes(fg, tau1, tau2))
    assert r.annotated == {next(iter(r.recommended)): {"chunks": n, "episodes": 3}}
    report = r.report.read_text()
    assert f"Annotations: {n} annotated chunks" in report and "maximises kappa" in report
    # Detection stays the default target, and its kappa is reported beside it.
    d = audit.audit_dataset(Dataset.open(path), audit.AuditConfig(false_alarm_budget=1.0))
    assert "kappa" in next(iter(d.recommended.values()))


def test_too_few_annotated_chunks_warns(scored, tmp_path):
    path = tmp_path / "ds"
    shutil.copytree(scored, path)
    ds = Dataset.open(path)
    eid = ds.read(S.EPISODES).filter(~pl.col(S.SUCCESS))[S.EPISODE_ID][0]
    annotations.add(ds, eid, 10, 20, S.FAILURE_CRITICAL, author="t")
    res = runner.invoke(app, ["audit", str(path)])
    assert res.exit_code == 0, res.output
    assert "only 10 annotated chunk(s)" in res.output and "too few to trust" in res.output
    r = audit.audit_dataset(Dataset.open(path))
    assert "too few to trust" in r.report.read_text()


def test_target_annotations_without_annotations_falls_back_with_a_notice(scored, tmp_path):
    r = audit.audit_dataset(Dataset.open(scored), audit.AuditConfig(target="annotations"), out=tmp_path / "a")
    plain = audit.audit_dataset(Dataset.open(scored), out=tmp_path / "b")
    assert any("no annotated chunks" in n for n in r.notices)
    assert {t: (v["tau1"], v["tau2"]) for t, v in r.recommended.items()} == {
        t: (v["tau1"], v["tau2"]) for t, v in plain.recommended.items()}
    res = runner.invoke(app, ["audit", str(scored), "--target", "kappa", "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and "--target must be one of detection, annotations" in res.output

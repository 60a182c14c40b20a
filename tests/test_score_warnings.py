"""`carf score` says when its result is probably wrong: episodes shorter than the chunk, and a scorer that
does not beat a constant predictor (a warning on stderr and `metrics.score.warnings` in carf.json)."""

from __future__ import annotations

import polars as pl
import torch
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.defaults import CHUNK_HORIZON
from carf_data.core.store import Dataset
from carf_data.score.checks import score_warnings

torch.set_num_threads(1)


def carf(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _warnings(res) -> list[str]:
    return [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]


def test_episodes_shorter_than_the_chunk_are_warned_about(tmp_path):
    make_labelled(tmp_path / "ds", n_success=6, n_failed=2, num_steps=5, changes=(2,))
    res = carf("score", tmp_path / "ds", "--epochs", 1, "--hidden", 16)
    assert res.exit_code == 0, res.output
    said = [w for w in _warnings(res) if "shorter than the chunk" in w]
    assert len(said) == 1 and f"8 of 8 episode(s) are shorter than the chunk (H = {CHUNK_HORIZON} steps): 5 steps" \
        in said[0]
    recorded = Dataset.open(tmp_path / "ds").manifest["metrics"]["score"]["warnings"]
    assert any("shorter than the chunk" in w for w in recorded)


def test_a_scorer_worse_than_a_constant_is_warned_about_and_recorded(tmp_path):
    # A learning rate far too high: the scorer ends up worse than predicting the mean label.
    make_labelled(tmp_path / "ds", n_success=6, n_failed=2, num_steps=100, changes=(50,))
    res = carf("score", tmp_path / "ds", "--epochs", 2, "--hidden", 16, "--lr", 50.0)
    assert res.exit_code == 0, res.output
    m = Dataset.open(tmp_path / "ds").manifest["metrics"]["score"]
    assert m["val_mse"] >= m["constant_mse"]  # the situation
    said = [w for w in _warnings(res) if "does not beat a constant predictor" in w]
    assert len(said) == 1 and f"{m['val_mse']:.4g} vs {m['constant_mse']:.4g}" in said[0]
    assert any("does not beat a constant predictor" in w for w in m["warnings"])
    # Re-classifying with other thresholds keeps the warning (same scorer).
    res = carf("score", tmp_path / "ds", "--tau1", 0.2, "--tau2", -0.2, "--epochs", 2, "--hidden", 16, "--lr", 50.0)
    assert "re-classified" in res.stdout and any("does not beat" in w for w in _warnings(res))
    # A sane scorer on the same data: no such warning.
    res = carf("score", tmp_path / "ds", "--epochs", 3, "--hidden", 64, "--retrain")
    m = Dataset.open(tmp_path / "ds").manifest["metrics"]["score"]
    assert m["val_mse"] < m["constant_mse"] and not any("does not beat" in w for w in _warnings(res))


def test_score_warnings_on_the_boundaries():
    ep = pl.DataFrame({S.EPISODE_ID: ["a", "b", "c"], S.SUCCESS: [True, False, None],
                       S.NUM_STEPS: [CHUNK_HORIZON - 1, CHUNK_HORIZON, 3]})
    w = score_warnings(ep, CHUNK_HORIZON, {"val_mse": 0.1, "constant_mse": 0.1})
    assert len(w) == 2  # "c" is not scored (no label); an MSE equal to the constant's does not beat it
    assert w[0].startswith(f"1 of 2 episode(s) are shorter than the chunk (H = {CHUNK_HORIZON} steps): "
                           f"{CHUNK_HORIZON - 1} steps (first: a)")
    assert score_warnings(ep.filter(pl.col(S.EPISODE_ID) == "b"), CHUNK_HORIZON,
                          {"val_mse": 0.09, "constant_mse": 0.1, "val_mse_success": None}) == []
    assert "held-out successful episodes" in score_warnings(
        ep.filter(pl.col(S.EPISODE_ID) == "b"), CHUNK_HORIZON,
        {"val_mse": 0.09, "constant_mse": 0.1, "val_mse_success": 0.2, "constant_mse_success": 0.15})[0]


def test_no_successes_points_to_the_labels_setting_that_exists(tmp_path):
    make_labelled(tmp_path / "ds", n_success=0, n_failed=3, num_steps=40)
    res = carf("score", tmp_path / "ds")
    assert res.exit_code == 2 and "[labels] in the mapping" in res.stderr
    assert "`success` field" not in res.stderr  # no such setting


def test_all_success_data_is_told_what_score_and_audit_cannot_say(tmp_path):
    """Issue 24, item 3: no failed episodes and a handful of held-out synthetic failures. `carf score` and
    `carf audit` say so, with the numbers, instead of a bare "held-out recall 0"."""
    make_labelled(tmp_path / "ds", variants=2, n_success=6, n_failed=0, num_steps=60, changes=(30,))
    res = carf("score", tmp_path / "ds", "--epochs", 2, "--hidden", 16)
    assert res.exit_code == 0, res.output
    m = Dataset.open(tmp_path / "ds").manifest["metrics"]["score"]
    n = m["heldout_failures"]
    assert 0 < n < 20  # 1 held-out episode x 2 variants
    said = " ".join(_warnings(res)).replace("\n", " ")
    assert "no failed episodes (6 successful)" in said
    assert f"rests on {n} synthetic failure(s)" in said and "Wilson 95 %" in said
    assert any("no failed episodes" in w for w in m["warnings"])
    res = carf("audit", tmp_path / "ds")
    assert res.exit_code == 0, res.output
    report = (tmp_path / "ds" / "audit" / "report.md").read_text()
    for text in (res.stdout.replace("\n", " "), report):
        assert "no failed episodes (6 successful): the audit can say" in text
        assert f"rests on {n} synthetic failure(s)" in text
    # The same results for scripts (issue 24, item 7): --json on stdout.
    import json

    res = carf("score", tmp_path / "ds", "--epochs", 2, "--hidden", 16, "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["result"] == "unchanged" and out["metrics"]["heldout_failures"] == n
    res = carf("audit", tmp_path / "ds", "--json")
    out = json.loads(res.stdout)
    assert set(out["recommended"]) == {"toy"} and any("no failed episodes" in x for x in out["notices"])

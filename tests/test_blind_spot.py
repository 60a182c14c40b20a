"""The estimated blind spot (carf_data.score.blind_spot): each synthetic kind held out in turn, through the
real score stage on tiny datasets, and the summary's arithmetic."""

from __future__ import annotations

import json

import polars as pl
import pytest
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.label import synthetic_kinds as SK
from carf_data.score import blind_spot as bs
from carf_data.score import detection
from carf_data.score.config import ScorerConfig
from carf_data.score.stage import SCORER_DIR, ScoreConfig, read_blind_spot, score_dataset
from carf_data.view.dataset import _summary_markdown
from carf_data.view.load import load_view

FAST = ScorerConfig(epochs=1, hidden=32)
KINDS = (SK.FLIP, SK.ACTION_OFFSET, SK.OBJECT_OFFSET)


def _tiny(tmp_path, kinds=KINDS):
    return make_labelled(tmp_path / "ds", variants=2, kinds=kinds, objects=(3,) if SK.OBJECT_OFFSET in kinds else (),
                         n_success=6, n_failed=2, num_steps=60)


def test_variant_ids_name_their_kind():
    for kind in SK.KINDS:
        assert SK.kind_of(f"success/ep#1#{SK.variant_name(kind)}12") == kind
    assert SK.variant_name(SK.FLIP) == "syn"  # the ids of the paper's variants are unchanged


def test_summary_is_the_mean_over_kinds_of_the_share_called_progressive():
    frame = pl.DataFrame({bs.KIND: ["flip"] * 4 + ["replay"] * 2, detection.SEQUENCE: ["a", "a", "b", "b", "c", "c"],
                          S.TASK: ["t"] * 6, S.START_STEP: pl.Series([0, 1, 0, 1, 5, 6], dtype=pl.Int32),
                          S.IMPORTANCE: pl.Series([0.3, 0.0, 0.2, 0.1, 0.5, 0.6], dtype=pl.Float32)})
    out = bs.summary(frame, {"t": {"tau1": 0.2, "tau2": -0.2}}, ["flip", "replay", "time_shift"])
    assert out["kinds"]["flip"] == {"chunks": 4, "variants": 2, "progressive": 0.5}
    assert out["kinds"]["replay"]["progressive"] == 1.0
    assert out["kinds"]["time_shift"]["progressive"] is None  # nothing counted: left out of the mean
    assert out[bs.ESTIMATE] == pytest.approx(0.75)  # (0.5 + 1.0) / 2, each kind once however many chunks
    assert "above 0.2" in bs.warning(out)
    assert bs.warning(bs.summary(frame, {"t": {"tau1": 0.7, "tau2": -0.2}}, ["flip", "replay"])) is None
    assert "reads high" not in bs.warning(out) + bs.headline(out)  # three kinds: no two-kind caveat


def test_a_two_kind_estimate_says_it_reads_high():
    """carf's default where objects are named is two kinds, where the estimate overestimates most (docs/method.md
    §2.7): its warning and its headline say so; three kinds or more do not get the caveat."""
    frame = pl.DataFrame({bs.KIND: ["flip", "object_offset"], detection.SEQUENCE: ["a", "b"], S.TASK: ["t"] * 2,
                          S.START_STEP: pl.Series([0, 0], dtype=pl.Int32),
                          S.IMPORTANCE: pl.Series([0.3, 0.5], dtype=pl.Float32)})
    two = bs.summary(frame, {"t": {"tau1": 0.2, "tau2": -0.2}}, ["flip", "object_offset"])
    assert "above 0.2" in bs.warning(two) and "reads high" in bs.warning(two) and "reads high" in bs.headline(two)
    three = bs.summary(frame, {"t": {"tau1": 0.2, "tau2": -0.2}}, ["flip", "object_offset", "replay"])
    assert "reads high" not in bs.warning(three)


def test_one_kind_gives_no_estimate_and_says_why(tmp_path):
    ds = _tiny(tmp_path, kinds=(SK.FLIP,))
    r = score_dataset(ds, ScoreConfig(scorer=FAST))
    b = r.metrics[bs.KEY]
    assert b[bs.ESTIMATE] is None and "one synthetic kind (flip)" in b["reason"]
    assert not any("blind spot" in w for w in r.metrics["warnings"])


def test_each_kind_is_held_out_and_counted_after_its_onset(tmp_path):
    ds = _tiny(tmp_path)
    r = score_dataset(ds, ScoreConfig(scorer=FAST, blind_spot_epochs=1))
    b = r.metrics[bs.KEY]
    assert list(b["kinds"]) == list(KINDS) and b["epochs"] == 1 and b["seconds"] > 0
    rates = [v["progressive"] for v in b["kinds"].values()]
    assert all(0 <= x <= 1 for x in rates) and b[bs.ESTIMATE] == pytest.approx(sum(rates) / 3)
    stored = json.loads((ds.path / "carf.json").read_text())["metrics"]["score"][bs.KEY]
    assert stored[bs.ESTIMATE] == pytest.approx(b[bs.ESTIMATE])
    # Counted: the held-out successful episodes' variants only, from their first perturbed step on.
    frame, meta = read_blind_spot(Dataset.open(ds.path))
    held = set(json.loads((ds.path / SCORER_DIR / "config.json").read_text())["held_out_episodes"])
    assert held and {v.rsplit("#", 1)[0] for v in frame[detection.SEQUENCE]} <= held
    syn = ds.read(S.SYNTHETIC).filter(pl.col(S.PERTURBED)).group_by(S.VARIANT_ID).agg(pl.col(S.STEP).min().alias("on"))
    j = frame.join(syn, left_on=detection.SEQUENCE, right_on=S.VARIANT_ID)
    assert len(j) == len(frame) and (j[S.START_STEP] >= j["on"]).all()
    assert set(frame[bs.KIND]) == set(KINDS) and meta["kinds"] == list(KINDS)
    assert all(SK.kind_of(v) == k for v, k in zip(frame[detection.SEQUENCE], frame[bs.KIND], strict=True))


def test_a_threshold_change_recomputes_the_estimate_without_training(tmp_path):
    ds = _tiny(tmp_path)
    score_dataset(ds, ScoreConfig(scorer=FAST, blind_spot_epochs=1))
    before = (ds.path / SCORER_DIR / bs.FILE).read_bytes()
    first = json.loads((ds.path / "carf.json").read_text())["metrics"]["score"][bs.KEY]
    shown = load_view(Dataset.open(ds.path), tau1=0.05, tau2=-0.1)  # the viewer: at the thresholds it shows
    frame, _ = read_blind_spot(Dataset.open(ds.path))
    at = frame.group_by(bs.KIND).agg((pl.col(S.IMPORTANCE) >= 0.05).mean())[S.IMPORTANCE].mean()
    assert shown.blind_spot[bs.ESTIMATE] == pytest.approx(at)
    assert "## Estimated blind spot" in _summary_markdown(shown, pl.DataFrame({S.EPISODE_ID: []}))
    r = score_dataset(Dataset.open(ds.path), ScoreConfig(scorer=FAST, blind_spot_epochs=1, tau1=1.0, tau2=-0.1))
    assert r.path == "reclassified"
    frame, _ = read_blind_spot(Dataset.open(ds.path))
    per = frame.group_by(bs.KIND).agg((pl.col(S.IMPORTANCE) >= 1.0).mean())[S.IMPORTANCE]
    assert r.metrics[bs.KEY][bs.ESTIMATE] == pytest.approx(per.mean()) != first[bs.ESTIMATE]
    assert (ds.path / SCORER_DIR / bs.FILE).read_bytes() == before
    off = score_dataset(Dataset.open(ds.path), ScoreConfig(scorer=FAST, blind_spot=False, tau1=1.0, tau2=-0.1))
    assert off.path == "reclassified" and off.metrics[bs.KEY][bs.ESTIMATE] is None
    assert "--no-blind-spot" in off.metrics[bs.KEY]["reason"]
    assert load_view(Dataset.open(ds.path), tau1=1.0, tau2=-0.1).blind_spot is None  # off: the viewer shows none
    # Other epochs: the held-out scorers are trained again, the scorer in use is reused.
    again = score_dataset(Dataset.open(ds.path), ScoreConfig(scorer=FAST, blind_spot_epochs=2))
    assert again.path == "scored" and not again.trained and again.metrics[bs.KEY]["epochs"] == 2


def test_cli_prints_the_estimate_and_audit_reports_it(tmp_path):
    ds = _tiny(tmp_path, kinds=(SK.FLIP, SK.ACTION_OFFSET))
    runner = CliRunner()
    res = runner.invoke(app, ["score", str(ds.path), "--epochs", "1", "--hidden", "32", "--blind-spot-epochs", "1"])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())  # the line wraps at the terminal's width
    assert "estimated blind spot" in text and "held-out scorers of 1 epochs" in text
    res = runner.invoke(app, ["audit", str(ds.path)])
    assert res.exit_code == 0, res.output
    report = (ds.path / "audit" / "report.md").read_text()
    assert "## Estimated blind spot" in report and "| in use |" in report
    audit = json.loads((ds.path / "carf.json").read_text())["metrics"]["audit"][bs.KEY]
    assert set(audit) == {"in use", "recommended"} and set(audit["in use"]["kinds"]) == {SK.FLIP, SK.ACTION_OFFSET}
    res = runner.invoke(app, ["score", str(ds.path), "--blind-spot-epochs", "0"])
    assert res.exit_code == 2 and "--blind-spot-epochs" in res.output

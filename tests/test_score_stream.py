"""`carf score` streams (issue 14): the bank in mapped unnamed files, the scores written part by part.
The tables do not depend on the part size; a run that fails half-way leaves every file of the dataset as
it was; the step arrays a chunk sees are those of the in-memory layout."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from score_factory import make_labelled

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.score import bank as score_bank
from carf_data.score import parts as score_parts
from carf_data.score.config import ScorerConfig
from carf_data.score.stage import ScoreConfig, score_dataset

CFG = ScoreConfig(scorer=ScorerConfig(epochs=1, hidden=16))


def _ds(path):
    return make_labelled(path, variants=2, n_success=6, n_failed=4, num_steps=50, changes=(25,))


def _tables(path):
    ds = Dataset.open(path)
    return {t: ds.read(t).sort(S.EPISODE_ID, S.START_STEP) for t in (S.SCORES, S.SEGMENTS, S.CURATED)}


def _files(path):
    return sorted((p.relative_to(path).as_posix(), p.stat().st_size) for p in path.rglob("*") if p.is_file())


def test_scores_written_part_by_part_equal_one_part(tmp_path, monkeypatch):
    one = _ds(tmp_path / "one")
    score_dataset(one, CFG)
    monkeypatch.setattr(score_parts, "GROUP_ROWS", 120)
    many = _ds(tmp_path / "many")
    r = score_dataset(many, CFG)
    assert len(many.parts(S.SCORES)) >= 4 and len(one.parts(S.SCORES)) == 1
    a, b = _tables(tmp_path / "one"), _tables(tmp_path / "many")
    for t in a:
        assert a[t].equals(b[t]), t
    assert r.summary["chunks"].sum() == 10 * 50
    # no scratch file is left in the dataset folder (the bank's files have no name)
    names = {p.name for p in (tmp_path / "many").rglob("*")}
    assert not [n for n in names if "tmp" in n.lower()]


def test_a_run_that_fails_half_way_leaves_the_dataset_as_it_was(tmp_path, monkeypatch):
    path = tmp_path / "ds"
    ds = _ds(path)
    score_dataset(ds, CFG)
    before, manifest = _files(path), (path / "carf.json").read_bytes()
    monkeypatch.setattr(score_parts, "GROUP_ROWS", 120)
    real, calls = score_parts.write_group, []

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # a Ctrl-C while the third part is written
        return real(*a, **k)

    monkeypatch.setattr(score_parts, "write_group", flaky)
    with pytest.raises(KeyboardInterrupt):
        score_dataset(Dataset.open(path), ScoreConfig(scorer=CFG.scorer, tau1=0.3), retrain=True)
    assert (path / "carf.json").read_bytes() == manifest
    assert _files(path) == before


def test_the_bank_has_the_in_memory_layout(tmp_path):
    """Rows: episodes by id then variants by id, each in step order; a chunk's rows are clamped to its
    sequence's last row; a variant's observation is its source's state with its own gripper."""
    ds = _ds(tmp_path / "ds")
    bank, _ = score_bank.build(ds, ds.read(S.EPISODES), True, 16)
    steps = ds.read(S.STEPS).sort(S.EPISODE_ID, S.STEP)
    n = len(steps)
    np.testing.assert_array_equal(bank.obs[:n, :-1], np.stack(steps[S.STATE].to_numpy()))
    np.testing.assert_array_equal(bank.actions[:n], np.stack(steps[S.ACTION].to_numpy()))
    syn = ds.read(S.SYNTHETIC).sort(S.VARIANT_ID, S.STEP)
    assert len(bank) == n + len(syn)
    np.testing.assert_array_equal(bank.actions[n:], np.stack(syn[S.ACTION].to_numpy()))
    np.testing.assert_array_equal(bank.obs[n:, -1], syn[S.GRIPPER].to_numpy().astype(np.float32))
    src = syn.drop(S.STATE, strict=False).join(steps.select(S.EPISODE_ID, S.STEP, S.STATE), on=[S.EPISODE_ID, S.STEP], how="left",
                   maintain_order="left")
    np.testing.assert_array_equal(bank.obs[n:, :-1], np.stack(src[S.STATE].to_numpy()))
    seqs = bank.seqs
    assert seqs["name"].to_list() == sorted(steps[S.EPISODE_ID].unique()) + sorted(syn[S.VARIANT_ID].unique())
    idx = bank.index_of(np.array([0, 40, 49, 50]))
    np.testing.assert_array_equal(idx[:, 0], [0, 40, 49, 50])
    assert idx[2].tolist() == [49] * 16 and idx[1, -1] == 49 and idx[3, -1] == 65
    assert pl.Series(bank.start[:100]).to_list() == list(range(50)) * 2


@pytest.mark.parametrize("odd", ["success/ep_000", "failure/ep_008"])
def test_an_episode_of_another_state_size_is_named_even_when_it_comes_first(tmp_path, odd):
    """The bank takes the state size from the most common one, not from the first rows it reads: the first
    episode of the file, when it is the odd one out, is named, not the nine others."""
    from carf_data.core.errors import CarfError

    ds = _ds(tmp_path / "ds")
    steps = ds.read(S.STEPS)
    wider = pl.when(pl.col(S.EPISODE_ID) == odd).then(pl.col(S.STATE).list.concat(pl.lit([0.0], pl.List(pl.Float32))))
    ds.write(S.STEPS, steps.with_columns(wider.otherwise(pl.col(S.STATE)).alias(S.STATE)))
    assert Dataset.open(tmp_path / "ds").read(S.STEPS)[S.EPISODE_ID][0] == "success/ep_000"  # first in the file
    with pytest.raises(CarfError, match="has 7 values here but 6 in the other episodes") as e:
        score_dataset(Dataset.open(tmp_path / "ds"), CFG)
    assert e.value.episode == odd

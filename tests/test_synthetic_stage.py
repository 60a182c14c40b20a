"""The richer synthetic failures through the real stages: `carf label --kinds/--objects` writes them,
`carf score` trains on them (object_offset's perturbed state, the ambiguity rule) and
`--object-state` adds the object-aware features."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import torch
from dataset_factory import make_dataset
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.label import synthetic_kinds as SK
from carf_data.score import bank as score_bank
from carf_data.score import detection

torch.set_num_threads(1)
runner = CliRunner()


def carf(*args):
    return runner.invoke(app, [str(a) for a in args])


def _labelled(tmp_path, *flags):
    path = tmp_path / "ds"
    make_dataset(path, n_success=4, n_failed=2, num_steps=80, changes=(40,))
    res = carf("label", path, "--variants", 2, *flags)
    assert res.exit_code == 0, res.output
    return path


def test_label_writes_every_kind_with_its_ids_and_the_perturbed_state(tmp_path):
    path = _labelled(tmp_path, "--kinds", "flip,replay,object_offset", "--objects", 3)
    ds = Dataset.open(path)
    syn = ds.read(S.SYNTHETIC)
    assert syn.columns == S.SCHEMAS[S.SYNTHETIC].names
    kinds = syn[S.VARIANT_ID].str.extract(r"#([a-z_]+?)\d+$")
    assert set(kinds.unique()) == {"syn", SK.REPLAY, SK.OBJECT_OFFSET}
    assert syn[S.VARIANT_ID].n_unique() == 4 * 2 * 3  # successes x variants x kinds
    obj = kinds == SK.OBJECT_OFFSET
    # The state is stored exactly on the perturbed object_offset rows, and is null elsewhere.
    np.testing.assert_array_equal(syn[S.STATE].is_not_null().to_numpy(), (obj & syn[S.PERTURBED]).to_numpy())
    cfg = ds.stage("label")["config"]
    assert cfg["kinds"] == ["flip", "replay", "object_offset"] and cfg["objects"] == [3]
    # The perturbed state differs from the source's only in the object's x, y.
    moved = syn.filter(pl.col(S.STATE).is_not_null()).join(
        ds.read(S.STEPS).select(S.EPISODE_ID, S.STEP, pl.col(S.STATE).alias("src")), on=[S.EPISODE_ID, S.STEP])
    d = np.stack(moved[S.STATE].to_numpy()) - np.stack(moved["src"].to_numpy())
    assert (d[:, [0, 1, 2, 5]] == 0).all() and (np.hypot(d[:, 3], d[:, 4]) > 0).all()


def test_bad_kinds_and_objects_are_one_line_errors(tmp_path):
    path = tmp_path / "ds"
    make_dataset(path, n_success=2, n_failed=1, num_steps=60, changes=(30,))
    for flags, word in ((("--kinds", "flip,teleport"), "teleport"), (("--kinds", "object_offset"), "--objects"),
                        (("--kinds", "object_offset", "--objects", 5), "--objects 5"),
                        (("--objects", "x"), "--objects")):
        res = carf("label", path, *flags)
        assert res.exit_code == 2, res.output
        line = res.stderr.strip()
        assert "\n" not in line and "Traceback" not in res.output and word in line, line


def test_score_trains_on_the_perturbed_state_and_drops_only_ambiguous_chunks(tmp_path):
    path = _labelled(tmp_path, "--kinds", "flip,object_offset", "--objects", 3)
    ds = Dataset.open(path)
    bank, _ = score_bank.build(ds, ds.read(S.EPISODES), True, 16)
    seqs = bank.seqs
    obj = seqs.with_row_index("_s").filter(pl.col("name").str.contains("#object_offset"))
    assert len(obj)
    keep = score_bank.unambiguous(bank)
    steps = Dataset.open(path).read(S.STEPS)
    for r in obj.iter_rows(named=True):
        m = bank.seq == r["_s"]
        start, onset = bank.start[m], r[detection.ONSET]
        # The observation carries the moved object from the onset on (the source's before it).
        rows = np.flatnonzero(m)
        src = np.stack(steps.filter(pl.col(S.EPISODE_ID) == r[S.EPISODE_ID]).sort(S.STEP)[S.STATE].to_numpy())
        moved = (bank.obs[rows, :6] != src[start]).any(1)
        np.testing.assert_array_equal(moved, start >= onset)
        # Chunks that start before the onset but reach past it have the source's inputs: dropped.
        np.testing.assert_array_equal(keep[m], (start + 15 < onset) | (start >= onset))
    # Flip variants keep the old rule: every chunk before the onset, and every chunk holding a flip.
    flips = seqs.with_row_index("_s").filter(pl.col("name").str.contains("#syn"))
    for r in flips.iter_rows(named=True):
        m = bank.seq == r["_s"]
        want = (bank.start[m] < r[detection.ONSET]) | bank.perturbed[bank.index_of(np.flatnonzero(m))].any(1)
        np.testing.assert_array_equal(keep[m], want)


def test_object_state_adds_object_minus_ee_features(tmp_path):
    plain = _labelled(tmp_path)
    res = carf("score", plain, "--object-state", "--epochs", 1, "--hidden", 16)
    assert res.exit_code == 2 and "--objects" in res.stderr and "Traceback" not in res.output

    path = _labelled(tmp_path / "b", "--objects", 3)
    res = carf("score", path, "--object-state", "--epochs", 1, "--hidden", 16)
    assert res.exit_code == 0, res.output
    cfg = json.loads((path / "scorer" / "config.json").read_text())
    assert cfg["obs_dim"] == 6 + 1 + 3 and cfg["objects"] == [3]  # state, gripper, object - ee
    ds = Dataset.open(path)
    assert ds.stage("score")["config"]["object_state"] is True
    bank, _ = score_bank.build(ds, ds.read(S.EPISODES), True, 16, (3,))
    steps = ds.read(S.STEPS).sort(S.EPISODE_ID, S.STEP)
    state, ee = np.stack(steps[S.STATE].to_numpy()), np.stack(steps[S.EE_POS].to_numpy())
    np.testing.assert_allclose(bank.obs[:len(steps), 7:], state[:, 3:6] - ee, atol=1e-6)

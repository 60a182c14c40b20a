"""The progress scorer: it learns (a real learning test), and its checkpoint round-trips exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from carf_data.core.errors import CarfError
from carf_data.score import chunks, scorer

torch.set_num_threads(1)


def _problem(n_seq: int, length: int = 100, seed: int = 0) -> scorer.ChunkData:
    """Sequences whose progress is the paper's 2-subtask label (ramps over the last 30 steps of each
    half), observed through a noisy clock and a gripper bit; actions are noise plus the gripper command."""
    rng = np.random.default_rng(seed)
    t = np.arange(length)
    half = length // 2
    r = np.clip((t % half - (half - 30) + 1) / 30, 0, 1)
    phi = (np.exp(r) - 1) / (np.e - 1)
    p = np.where(t < half, 0.5 * phi, 0.5 + 0.5 * phi).astype(np.float32)
    grip = (t >= half).astype(np.float32)
    obs, act = [], []
    for _ in range(n_seq):
        obs.append(np.stack([t / length + rng.normal(0, 0.01, length), grip, rng.normal(0, 1, length)], 1))
        act.append(np.concatenate([rng.normal(0, 0.1, (length, 2)), grip[:, None]], 1))
    return scorer.ChunkData.over(np.concatenate(obs).astype(np.float32), np.concatenate(act).astype(np.float32),
                                 np.full(n_seq, length), 16, np.tile(p, n_seq))


def test_a_fixed_seed_scorer_learns_the_progress_labels():
    train, val = _problem(32, seed=0), _problem(3, seed=1)
    cfg = scorer.ScorerConfig(hidden=64, epochs=20, seed=0)
    model, m = scorer.train_scorer(train, val, cfg)
    # The bound: a constant predictor (the mean label) has MSE = the label variance (~0.1 here); a scorer
    # that learned the clock-to-progress map must be at least 10x better on unseen sequences.
    assert m["constant_mse"] == pytest.approx(np.var(val.progress[val.index()]), rel=0.05)
    assert m["val_mse"] < 0.1 * m["constant_mse"], m
    assert m["epoch_loss"][-1] < m["epoch_loss"][0]
    # Fixed seed: training again gives the same weights.
    model2, m2 = scorer.train_scorer(train, val, cfg)
    assert m2["val_mse"] == m["val_mse"]


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    data = _problem(2)
    model, _ = scorer.train_scorer(data, None, scorer.ScorerConfig(hidden=32, epochs=1))
    scorer.save(model, tmp_path, {"fingerprint": "abc"})
    loaded, cfg = scorer.load(tmp_path)
    assert cfg["fingerprint"] == "abc" and cfg["horizon"] == 16 and cfg["obs_dim"] == 3
    np.testing.assert_array_equal(scorer.predict(model, data), scorer.predict(loaded, data))
    # The normalisation statistics travel with the weights, in safetensors (no pickle anywhere).
    with safe_open(str(tmp_path / scorer.WEIGHTS_FILE), "pt") as f:
        keys = set(f.keys())
        np.testing.assert_allclose(f.get_tensor("obs_mean").numpy(), data.obs.mean(0), rtol=1e-5, atol=1e-6)
    assert {"obs_mean", "obs_std", "action_mean", "action_std"} <= keys
    json.loads((tmp_path / scorer.CONFIG_FILE).read_text())
    assert sorted(p.name for p in tmp_path.iterdir()) == [scorer.CONFIG_FILE, scorer.WEIGHTS_FILE]


def test_constant_dimensions_do_not_blow_up_normalisation():
    data = _problem(2)
    data.obs[:, 2] = 5.0  # a constant observation dimension: std 0 -> 1
    model, _ = scorer.train_scorer(data, None, scorer.ScorerConfig(hidden=16, epochs=1))
    assert model.obs_std[2] == 1.0
    assert np.isfinite(scorer.predict(model, data)).all()


def test_loading_an_empty_folder_is_a_user_error(tmp_path):
    with pytest.raises(CarfError, match="no trained scorer"):
        scorer.load(tmp_path)


def test_a_chunks_rows_are_chunk_index_without_the_n_by_h_array():
    lengths = np.array([1, 5, 17, 3])
    _, _, index = chunks.chunk_index(lengths, 4)
    data = scorer.ChunkData.over(np.zeros((26, 1), np.float32), np.zeros((26, 1), np.float32), lengths, 4)
    np.testing.assert_array_equal(data.index(), index)
    np.testing.assert_array_equal(data.index(np.array([3, 25])), index[[3, 25]])
    got = np.concatenate([idx for _, idx in data.blocks(size=7)])
    np.testing.assert_array_equal(got, index)


def test_training_and_scoring_read_memory_mapped_arrays_and_hand_their_pages_back(tmp_path):
    """The step arrays of `carf score` are mapped files: the same weights as in-memory arrays, and every
    pass over them calls release."""
    import mmap

    data = _problem(4)
    mapped = {}
    for name in ("obs", "actions", "progress"):
        x = getattr(data, name)
        f = open(tmp_path / name, "w+b")
        f.truncate(x.nbytes)
        m = mmap.mmap(f.fileno(), x.nbytes)
        arr = np.frombuffer(m, x.dtype).reshape(x.shape)
        arr[:] = x
        mapped[name] = arr
    calls = []
    on_disk = scorer.ChunkData(mapped["obs"], mapped["actions"], data.rows, data.last, 16, mapped["progress"],
                               release=lambda: calls.append(1))
    cfg = scorer.ScorerConfig(hidden=16, epochs=2)
    a, ma = scorer.train_scorer(data, None, cfg)
    b, mb = scorer.train_scorer(on_disk, None, cfg)
    for k, v in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[k], v, rtol=0, atol=0)
    assert ma["train_mse"] == mb["train_mse"] and len(calls) >= 2

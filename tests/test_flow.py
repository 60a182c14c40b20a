"""Flow matching, the sampler, receding horizon, chunk data, CGFM guidance, EMA, Wilson interval."""

import math

import numpy as np
import polars as pl
import pytest
import torch
from dataset_factory import make_dataset
from train_factory import add_curated, make_train_dataset

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_train.cgfm import GUIDANCE_T_MIN, guided_velocity
from carf_train.chunks import (
    CLASS_INDEX,
    BatchStream,
    NormStats,
    build_chunks,
    epoch_batches,
    load_chunks,
    load_tables,
    quota_counts,
)
from carf_train.ema import EMA
from carf_train.evaluate import episode_seeds, wilson_interval
from carf_train.losses import per_chunk_error
from carf_train.policy import RecedingHorizon, VelocityNet, euler_sample, flow_path

torch.set_num_threads(1)


# ---- the path and the sampler ---------------------------------------------------------------------
def test_flow_path_ends_and_target_velocity():
    x0, x1 = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    xt, v = flow_path(x0, x1, torch.tensor([0.0, 1.0, 0.25]))
    assert torch.allclose(xt[0], x0[0]) and torch.allclose(xt[1], x1[1])
    assert torch.allclose(xt[2], 0.75 * x0[2] + 0.25 * x1[2])
    assert torch.allclose(v, x1 - x0)


def test_euler_integrates_a_constant_field_exactly():
    c = torch.tensor([[0.5, -2.0]])
    x0 = torch.randn(5, 1, 2)
    x = euler_sample(lambda x, t, obs: c.expand_as(x), torch.zeros(5, 1), (1, 2), steps=7, x0=x0)
    assert torch.allclose(x, x0 + c, atol=1e-6)


def test_euler_reaches_the_target_of_the_straight_path_field():
    """v(x, t) = (x1 - x) / (1 - t) is the straight path's velocity towards x1; Euler's last step lands on x1."""
    x1 = torch.tensor([[[1.0, -3.0]]])
    x = euler_sample(lambda x, t, obs: (x1 - x) / (1 - t).view(-1, 1, 1), torch.zeros(1, 1), (1, 2), steps=10)
    assert torch.allclose(x, x1, atol=1e-5)


def test_flow_matching_learns_two_modes():
    """A chunk is one of two constant chunks with probability 1/2: samples must land near a mode
    (not at their mean, which a regression policy would output) and hit both about equally."""
    torch.manual_seed(0)
    H, A = 4, 2
    net = VelocityNet(A, H, 1, hidden=64, blocks=2, time_embed=16)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    modes = torch.stack([torch.full((H, A), 1.0), torch.full((H, A), -1.0)])
    modes[1, :, 1] = 0.5
    for _ in range(800):
        x1 = modes[torch.randint(0, 2, (128,))] + 0.05 * torch.randn(128, H, A)
        x0, t = torch.randn_like(x1), torch.rand(128)
        xt, v = flow_path(x0, x1, t)
        loss = per_chunk_error(net(xt, t, torch.zeros(128, 1)), v).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    x = euler_sample(net, torch.zeros(1000, 1), (H, A), 10, torch.Generator().manual_seed(1))
    dist = torch.stack([(x - m).abs().flatten(1).max(1).values for m in modes], 1)  # max-abs distance
    near, which = dist.min(1)
    assert (near < 0.3).float().mean() > 0.9
    assert 0.35 < (which == 0).float().mean() < 0.65
    mean_chunk = modes.mean(0)
    assert ((x - mean_chunk).abs().flatten(1).max(1).values < 0.3).float().mean() < 0.05


def test_receding_horizon_replans_every_n_actions():
    plans = []

    def plan(history):
        plans.append(history.clone())
        k = len(plans)
        return torch.arange(6, dtype=torch.float32).view(1, 6, 1).repeat(history.shape[0], 1, 1) + 100 * k

    rh = RecedingHorizon(plan, n_obs=2, n_action_steps=3)
    s0 = torch.tensor([[0.0], [10.0]])
    rh.reset(s0)
    got = []
    for step in range(7):
        got.append(rh.act(s0 + step)[0, 0].item())
    assert got == [100, 101, 102, 200, 201, 202, 300]
    assert len(plans) == 3
    assert plans[0][:, :, 0].tolist() == [[0.0, 0.0], [10.0, 10.0]]  # the first state repeated
    assert plans[1][:, :, 0].tolist() == [[2.0, 3.0], [12.0, 13.0]]  # t-1, t at the re-plan


# ---- chunk data ---------------------------------------------------------------------------------
def _steps(lengths):
    rows = []
    for e, n in enumerate(lengths):
        for t in range(n):
            rows.append({S.EPISODE_ID: f"ep{e}", S.STEP: t, S.STATE: [float(100 * e + t), 1.0],
                         S.ACTION: [float(100 * e + t), -float(t)]})
    return pl.DataFrame(rows)


def test_chunks_pad_the_observation_at_the_start_and_the_actions_at_the_end():
    steps = _steps([5, 20])
    cur = pl.DataFrame({S.EPISODE_ID: ["ep0", "ep0", "ep1"], S.START_STEP: [0, 3, 10],
                        S.CLASS: ["progressive", "failure_critical", "success"]})
    raw = NormStats(np.zeros(2, np.float32), np.ones(2, np.float32), np.zeros(2, np.float32), np.ones(2, np.float32))
    d = build_chunks(cur, steps, horizon=4, n_obs=3, norm=raw)
    b = d.batch(torch.arange(3))
    assert b["obs"].shape == (3, 6) and b["actions"].shape == (3, 4, 2)
    assert b["obs"][0, ::2].tolist() == [0.0, 0.0, 0.0]  # before t=0: the first state repeated
    assert b["obs"][1, ::2].tolist() == [1.0, 2.0, 3.0]  # oldest first, ending at t
    assert b["actions"][1, :, 0].tolist() == [3.0, 4.0, 4.0, 4.0]  # past the end: the last action
    assert b["actions"][2, :, 0].tolist() == [110.0, 111.0, 112.0, 113.0]
    assert b["cls"].tolist() == [CLASS_INDEX["progressive"], CLASS_INDEX["failure_critical"], CLASS_INDEX["success"]]
    assert b["success"].tolist() == [0.0, 0.0, 1.0]
    dropped = build_chunks(cur, steps, horizon=4, n_obs=3, pad="drop", norm=raw)
    assert len(dropped) == 2  # ep0 t=3 needs padding


def test_normalisation_is_fitted_saved_and_reloaded(tmp_path):
    steps = _steps([10, 10])
    cur = pl.DataFrame({S.EPISODE_ID: ["ep0", "ep1"], S.START_STEP: [0, 0], S.CLASS: ["success", "success"]})
    d = build_chunks(cur, steps, horizon=2, n_obs=1)
    assert torch.allclose(d.states[:, 0].mean(), torch.tensor(0.0), atol=1e-5)
    assert torch.allclose(d.states[:, 0].std(unbiased=False), torch.tensor(1.0), atol=1e-4)
    assert d.norm.state_std[1] == 1.0  # constant dimension: left unscaled
    d.norm.save(tmp_path / "norm.safetensors")
    back = NormStats.load(tmp_path / "norm.safetensors")
    a = torch.randn(3, 2)
    assert torch.allclose(back.denorm_action(back.norm_action(a)), a, atol=1e-5)
    np.testing.assert_array_equal(back.action_mean, d.norm.action_mean)


def test_chunks_from_a_dataset_and_its_errors(tmp_path):
    ds = add_curated(make_dataset(tmp_path / "ds", n_success=3, n_failed=2, num_steps=40))
    d = load_chunks(ds.path, horizon=16, n_obs=2)
    assert d.class_counts() == {"success": 120, "progressive": 40, "failure_critical": 40, "indeterminate": 0}
    assert d.n_success == 120 and (d.cls[:120] == CLASS_INDEX["success"]).all()  # the shared chunks come first
    assert d.state_dim == 6 and d.action_dim == 4
    curated, steps = load_tables(ds.path)
    bad = curated.with_columns(pl.when(pl.col(S.START_STEP) == 5).then(99).otherwise(pl.col(S.START_STEP))
                               .alias(S.START_STEP))
    with pytest.raises(CarfError, match="outside the episode"):
        build_chunks(bad, steps, 16, 2)
    ghost = pl.concat([curated, pl.DataFrame({S.EPISODE_ID: ["nope"], S.START_STEP: [0], S.CLASS: ["success"]},
                                             schema=curated.schema)])
    with pytest.raises(CarfError, match="no steps"):
        build_chunks(ghost, steps, 16, 2)
    with pytest.raises(CarfError, match="curated"):
        load_tables(make_dataset(tmp_path / "raw", n_success=1, n_failed=0, num_steps=20).path)


def test_quota_batches_hold_every_present_class():
    cls = torch.tensor([0] * 200 + [1] * 6 + [2] * 30)
    counts = quota_counts(np.array([True, True, True]), np.array([200, 6, 30]) / 236, 64, 0.25)
    assert counts.sum() == 64 and (counts >= 12).all()
    batches = epoch_batches(cls, 64, "quota", 0.25, torch.Generator().manual_seed(0))
    assert batches.shape == (math.ceil(236 / 64), 64)
    per_batch = torch.stack([torch.bincount(cls[b], minlength=3) for b in batches])
    assert (per_batch == torch.as_tensor(counts)).all()  # the same quota in every batch
    # the small class is drawn as a permutation, cycled: every member appears
    assert set(torch.cat([b[cls[b] == 1] for b in batches]).tolist()) == set(range(200, 206))
    absent = epoch_batches(torch.tensor([0] * 50 + [2] * 50), 16, "quota", 0.25, torch.Generator().manual_seed(0))
    assert not (torch.tensor([0] * 50 + [2] * 50)[absent] == 1).any()


def test_the_failed_chunk_sets_of_the_methods(tmp_path):
    """success_only: the successes alone; carf: + curated's failed classes; all_data: + every other chunk of
    a failed episode in `scores`, as indeterminate. The success chunks are the same rows for all three."""
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    none, cur, every = (load_chunks(ds.path, 16, 2, failed=f) for f in ("none", "curated", "all"))
    scores = ds.read(S.SCORES, [S.EPISODE_ID, S.SEGMENT_CLASS])
    failed_scored = scores.filter(pl.col(S.EPISODE_ID).str.starts_with("failure")).height
    assert every.class_counts()["indeterminate"] > 0
    assert len(every) - every.n_success == failed_scored  # every chunk of every failed episode
    c = cur.class_counts()
    assert c["indeterminate"] == 0 and every.class_counts()["progressive"] == c["progressive"]
    assert none.n_success == cur.n_success == every.n_success == len(none)
    for d in (cur, every):
        a, b = none.batch(torch.arange(len(none))), d.batch(torch.arange(none.n_success))
        assert torch.equal(a["obs"], b["obs"]) and torch.equal(a["actions"], b["actions"])
    ra = load_chunks(ds.path, 16, 2, failed="all", importance=True)
    assert ra.importance is not None and len(ra.importance) == len(ra)


def test_a_stream_depends_on_its_own_generator_only():
    cls = torch.tensor([0] * 10 + [1] * 5 + [2] * 5)
    a = BatchStream(torch.arange(10), cls, 4, "uniform", 0.25, torch.Generator().manual_seed(3))
    b = BatchStream(torch.arange(10), cls, 4, "uniform", 0.25, torch.Generator().manual_seed(3))
    f = BatchStream(torch.arange(10, 20), cls, 4, "quota", 0.25, torch.Generator().manual_seed(9))
    seq_a = [a.next() for _ in range(7)]
    seq_b = []
    for _ in range(7):
        seq_b.append(b.next())
        batch = f.next()  # the failed stream in between
        assert (batch >= 10).all() and set(cls[batch].tolist()) == {1, 2}
    assert all(torch.equal(x, y) for x, y in zip(seq_a, seq_b, strict=True))
    assert a.epoch().shape == (3, 4)  # ceil(10 / 4) batches an epoch
    r0, r1 = (BatchStream(torch.arange(10), cls, 2, "uniform", 0.25, torch.Generator().manual_seed(3), r, 2).epoch()
              for r in (0, 1))
    assert r0.shape == r1.shape == (2, 2) and not set(r0.flatten().tolist()) & set(r1.flatten().tolist())


def test_uniform_batches_are_a_permutation():
    cls = torch.zeros(100, dtype=torch.long)
    b = epoch_batches(cls, 32, "uniform", 0.25, torch.Generator().manual_seed(0))
    assert b.shape == (4, 32)
    assert set(b.flatten().tolist()) == set(range(100))


# ---- CGFM, EMA, evaluation maths --------------------------------------------------------------------
class LinearClassifier(torch.nn.Module):
    def __init__(self, w):
        super().__init__()
        self.w = w

    def forward(self, x, t, obs):
        return (x.flatten(1) * self.w).sum(1)


def test_guided_velocity_adds_the_scaled_classifier_score():
    w = torch.tensor([1.0, -2.0])
    x = torch.tensor([[[0.3, 0.1]], [[-0.5, 0.2]]])
    t = torch.tensor([0.5, 0.0])
    base = lambda x, t, obs: torch.ones_like(x)  # noqa: E731
    v = guided_velocity(base, LinearClassifier(w), scale=2.0)(x, t, torch.zeros(2, 1))
    # d/dx log sigmoid(w.x) = w (1 - sigmoid(w.x))
    grad = w * (1 - torch.sigmoid((x.flatten(1) * w).sum(1, keepdim=True)))
    factor = torch.tensor([[0.5 / 0.5], [1.0 / GUIDANCE_T_MIN]])
    assert torch.allclose(v.flatten(1), 1 + 2.0 * factor * grad, atol=1e-6)
    v0 = guided_velocity(base, LinearClassifier(w), scale=0.0)(x, t, torch.zeros(2, 1))
    assert torch.equal(v0, torch.ones_like(x))


def test_ema_follows_its_formula():
    m = torch.nn.Linear(1, 1, bias=False)
    torch.nn.init.constant_(m.weight, 0.0)
    ema = EMA(m, decay=0.9)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema.update(m)  # d = min(0.9, 2/11)
    assert ema.model.weight.item() == pytest.approx(1 - 2 / 11)
    for _ in range(100):
        ema.update(m)
    assert ema.model.weight.item() == pytest.approx(1.0, abs=1e-4)


def test_wilson_interval_known_values():
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    lo, hi = wilson_interval(37, 100)
    assert lo < 0.37 < hi


def test_episode_seeds_depend_on_seed_and_index_only():
    assert episode_seeds(3, 10) == episode_seeds(3, 10)
    assert episode_seeds(3, 10)[:4] == episode_seeds(3, 4)
    assert not set(episode_seeds(3, 10)) & set(episode_seeds(4, 10))

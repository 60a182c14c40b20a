"""The losses of every method against hand-computed values, and the repulsion's gradient."""

import pytest
import torch

from carf_train.chunks import FAIL_FAIL, INDET, SUC, SUC_FAIL
from carf_train.config import LAMBDA1, LAMBDA2, METHODS, RA_BC
from carf_train.losses import (
    RunningDelta,
    chunk_repulsion,
    class_terms,
    masked_mean,
    method_loss,
    per_chunk_error,
    rabc_weights,
    repulsion,
)

torch.set_num_threads(1)

S, P, F, N = SUC, SUC_FAIL, FAIL_FAIL, INDET  # N: iNdeterminate


def test_per_chunk_error_is_the_mean_squared_velocity_error():
    v_pred = torch.tensor([[[1.0], [2.0]], [[0.0], [0.0]]])  # (B=2, H=2, A=1)
    v_star = torch.tensor([[[0.0], [0.0]], [[3.0], [1.0]]])
    # chunk 0: (1 + 4) / 2 = 2.5; chunk 1: (9 + 1) / 2 = 5
    assert per_chunk_error(v_pred, v_star).tolist() == [2.5, 5.0]


def _loss(method, err, cls, **kw):
    """method_loss on a batch written as one list: the success chunks (class S) and the failed sub-batch."""
    s = cls == S
    return method_loss(method, err[s], LAMBDA1, LAMBDA2, err[~s] if (~s).any() else None,
                       cls[~s] if (~s).any() else None, **kw)


def test_carf_loss_equals_the_formula():
    err = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    cls = torch.tensor([S, S, P, P, F, F])
    loss, terms, present = _loss("carf", err, cls)
    # L_suc = 1.5, L_suc|fail = 3.5, L_fail|fail = 5.5 >= 3.5: R = 0
    assert terms["L_suc"].item() == pytest.approx(1.5)
    assert terms["L_suc|fail"].item() == pytest.approx(3.5)
    assert terms["L_fail|fail"].item() == pytest.approx(5.5)
    assert terms["repulsion"].item() == 0.0
    assert loss.item() == pytest.approx(1.5 + 0.05 * 3.5)
    assert all(present.values())
    # failure-critical error below the reference: R = 3.5 - 1.0 = 2.5
    err2 = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.5, 1.5])
    loss2, terms2, _ = _loss("carf", err2, cls)
    assert terms2["repulsion"].item() == pytest.approx(2.5)
    assert loss2.item() == pytest.approx(1.5 + 0.05 * 3.5 + 0.01 * 2.5)


def test_l_suc_is_the_mean_over_the_success_chunks_alone():
    """However many failed chunks ride along, L_suc is the mean of the B success errors (separate expectations)."""
    err_s = torch.tensor([1.0, 2.0, 6.0])
    for err_f in (None, torch.tensor([100.0]), torch.tensor([100.0, 50.0, 7.0, 1.0])):
        cls_f = None if err_f is None else torch.full((len(err_f),), P)
        _, terms, _ = method_loss("carf", err_s, LAMBDA1, LAMBDA2, err_f, cls_f)
        assert terms["L_suc"].item() == 3.0


@pytest.mark.parametrize("method,expected", [
    ("attract_only", 1.5 + 0.05 * 3.5),
    ("repel_only", 1.5 + 0.01 * 2.5),
    ("success_only", 1.5),
    # the pooled mean over the data: p_s = 1/3 of the chunks are successes -> 1/3 * 1.5 + 2/3 * 2.25
    ("all_data", (1 + 2 + 3 + 4 + 0.5 + 1.5) / 6),
    ("cgfm", (1 + 2 + 3 + 4 + 0.5 + 1.5) / 6),
])
def test_baseline_and_ablation_losses(method, expected):
    err = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.5, 1.5])
    cls = torch.tensor([S, S, P, P, F, F])
    loss, _, _ = _loss(method, err, cls, share_s=1 / 3)
    assert loss.item() == pytest.approx(expected)


def test_all_data_pools_the_sub_batches_at_their_share_of_the_data():
    """2 success errors (mean 1) and 1 failed (4) standing for data with 90 % successes: 0.9 + 0.4."""
    loss, _, _ = method_loss("all_data", torch.tensor([0.5, 1.5]), LAMBDA1, LAMBDA2, torch.tensor([4.0]),
                             torch.tensor([N]), share_s=0.9)
    assert loss.item() == pytest.approx(0.9 * 1.0 + 0.1 * 4.0)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("failed", [[], [P, P], [F, F], [P, F], [N, N], [P, N]])
def test_a_missing_class_contributes_nothing_and_no_nan(method, failed):
    w = torch.tensor(2.0, requires_grad=True)
    err_s = w * torch.tensor([1.0, 3.0])
    err_f = w * torch.arange(1.0, len(failed) + 1) if failed else None
    cls_f = torch.tensor(failed) if failed else None
    w_att, w_rep = ((cls_f == P).float(), (cls_f == F).float()) if failed else (None, None)  # carf_soft's hard weights
    rabc = torch.ones(2 + len(failed)) if method == RA_BC else None
    loss, terms, present = method_loss(method, err_s, LAMBDA1, LAMBDA2, err_f, cls_f, w_att, w_rep, 0.5, rabc)
    assert torch.isfinite(loss)
    for name, value in terms.items():
        assert torch.isfinite(value)
        if not present[name]:
            assert value.item() == 0.0
    if not (P in failed and F in failed):
        assert terms["repulsion"].item() == 0.0  # no reference or nothing to repel
    loss.backward()
    assert torch.isfinite(w.grad)


def test_ra_bc_weights_by_hand():
    """Deltas (0.2, 0.0, -0.1, 0.005), every pi = 1: mean 0.02625, sample variance 0.047269 / 3 = 0.015756
    (std 0.12552), lower bound mu - 2 sigma = -0.22480, scale 4 sigma + eps = 0.50210: soft weights of the
    last three (0.4477, 0.2486, 0.4577); 0.2 > kappa -> 1; sum 2.1540, renormalised to sum 4."""
    delta = torch.tensor([0.2, 0.0, -0.1, 0.005], dtype=torch.float64)
    stats = RunningDelta()
    w = stats.weights(delta, torch.ones(4, dtype=torch.float64))
    mean = (0.2 + 0.0 - 0.1 + 0.005) / 4
    var = sum((d - mean) ** 2 for d in (0.2, 0.0, -0.1, 0.005)) / 3
    assert stats.mean == pytest.approx(mean) and stats.std == pytest.approx(var ** 0.5)
    lo, scale = mean - 2 * var ** 0.5, 4 * var ** 0.5 + 1e-6
    raw = [1.0, (0.0 - lo) / scale, (-0.1 - lo) / scale, (0.005 - lo) / scale]
    assert raw[1:] == pytest.approx([0.4477, 0.2486, 0.4577], abs=1e-4) and sum(raw) == pytest.approx(2.1540, abs=1e-4)
    assert w.tolist() == pytest.approx([4 * r / sum(raw) for r in raw])
    assert w.sum().item() == pytest.approx(4.0)
    # the mean is clamped at 0 in the lower bound; a delta far below it gets 0, far above kappa 1
    assert rabc_weights(torch.tensor([-1.0, 0.5, 0.01]), mean=-0.3, std=0.1).tolist() == pytest.approx(
        [0.0, 1.0, (0.01 + 0.2) / (0.4 + 1e-6)])


def test_ra_bc_statistics_run_over_training_and_weight_by_the_sampling_share():
    stats = RunningDelta()
    stats.weights(torch.tensor([0.1, 0.3]), torch.ones(2))
    stats.weights(torch.tensor([0.2]), torch.ones(1))
    assert stats.mean == pytest.approx(0.2) and stats.std == pytest.approx(0.1)  # over all three draws
    # pi = 3 for the first chunk counts it three times: mean (3 * 0 + 1) / 4
    pi_stats = RunningDelta()
    w = pi_stats.weights(torch.tensor([0.0, 1.0]), torch.tensor([3.0, 1.0]))
    assert pi_stats.mean == pytest.approx(0.25)
    assert w.sum().item() == pytest.approx(2.0)
    # the loss is the mean of w_i e_i over the whole batch, success chunks first
    loss, _, _ = method_loss("ra_bc", torch.tensor([1.0]), LAMBDA1, LAMBDA2, torch.tensor([3.0]), torch.tensor([N]),
                             rabc=torch.tensor([1.5, 0.5]))
    assert loss.item() == pytest.approx((1.5 * 1.0 + 0.5 * 3.0) / 2)


def test_masked_mean_of_nothing_is_zero_with_a_gradient_path():
    v = torch.tensor([1.0, 2.0], requires_grad=True)
    m = masked_mean(v, torch.tensor([False, False]))
    assert m.item() == 0.0 and m.requires_grad
    m.backward()
    assert v.grad.tolist() == [0.0, 0.0]


def _errors(theta_fail: torch.Tensor, theta_prog: torch.Tensor, targets_fail, targets_prog):
    """Per-chunk errors of two tiny 'models': e = (theta - target)^2."""
    return (theta_fail - torch.tensor(targets_fail)) ** 2, (theta_prog - torch.tensor(targets_prog)) ** 2


def test_repulsion_gradient_is_minus_the_failure_loss_gradient_below_the_reference():
    th_f = torch.tensor(0.2, requires_grad=True)
    th_p = torch.tensor(0.0, requires_grad=True)
    e_f, e_p = _errors(th_f, th_p, [0.0, 0.5], [2.0, 3.0])  # L_fail|fail ~ 0.09, L_suc|fail = 6.5
    err = torch.cat([e_p, e_f])
    cls = torch.tensor([P, P, F, F])
    terms, _ = class_terms(err, cls)
    assert terms["L_fail|fail"].item() < terms["L_suc|fail"].item()
    (g_r,) = torch.autograd.grad(terms["repulsion"], th_f, retain_graph=True)
    (g_ff,) = torch.autograd.grad(terms["L_fail|fail"], th_f, retain_graph=True)
    assert g_r.item() == pytest.approx(-g_ff.item())
    assert g_ff.item() != 0.0
    # no gradient flows into the reference's parameters through stopgrad(L_suc|fail)
    (g_ref,) = torch.autograd.grad(terms["repulsion"], th_p, allow_unused=True)
    assert g_ref is None or g_ref.item() == 0.0


def test_repulsion_gradient_vanishes_above_the_reference():
    th_f = torch.tensor(5.0, requires_grad=True)
    th_p = torch.tensor(0.0, requires_grad=True)
    e_f, e_p = _errors(th_f, th_p, [0.0, 0.5], [1.0, 1.0])  # L_fail|fail ~ 22.6 > L_suc|fail = 1
    err = torch.cat([e_p, e_f])
    terms, _ = class_terms(err, torch.tensor([P, P, F, F]))
    assert terms["repulsion"].item() == 0.0
    (g_r,) = torch.autograd.grad(terms["repulsion"], th_f)
    assert g_r.item() == 0.0


def test_stopgrad_reference_in_the_full_carf_loss():
    """d L/d theta_prog comes from lambda1 L_suc|fail only, never from the repulsion's reference."""
    th_p = torch.tensor(0.0, requires_grad=True)
    th_f = torch.tensor(0.1, requires_grad=True)
    e_f, e_p = _errors(th_f, th_p, [0.0, 0.0], [2.0, 2.0])
    err = torch.cat([torch.zeros(1), e_p, e_f])
    cls = torch.tensor([S, P, P, F, F])
    loss, terms, _ = _loss("carf", err, cls)
    assert terms["repulsion"].item() > 0
    loss.backward()
    # L_suc|fail = (th_p - 2)^2 -> d/dth_p = 2 (th_p - 2) = -4, times lambda1
    assert th_p.grad.item() == pytest.approx(LAMBDA1 * -4.0)
    # repulsion = ReLU(c - th_f^2) -> -lambda2 * 2 th_f
    assert th_f.grad.item() == pytest.approx(-LAMBDA2 * 2 * 0.1)


def test_repulsion_is_relu_of_the_margin():
    assert repulsion(torch.tensor(2.0), torch.tensor(0.5)).item() == 1.5
    assert repulsion(torch.tensor(0.5), torch.tensor(2.0)).item() == 0.0


def test_carf_chunk_repels_each_failure_chunk_below_the_progressive_mean():
    """Per-chunk margin by hand: L_suc|fail = (3 + 4) / 2 = 3.5; fc errors 0.5 and 5.0 ->
    R = (ReLU(3.5 - 0.5) + ReLU(3.5 - 5.0)) / 2 = 1.5, while the batch margin ReLU(3.5 - 2.75) = 0.75."""
    err = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.5, 5.0])
    cls = torch.tensor([S, S, P, P, F, F])
    loss, terms, _ = _loss("carf_chunk", err, cls)
    assert terms["repulsion"].item() == pytest.approx(1.5)
    assert loss.item() == pytest.approx(1.5 + LAMBDA1 * 3.5 + LAMBDA2 * 1.5)
    _, carf_terms, _ = _loss("carf", err, cls)
    assert carf_terms["repulsion"].item() == pytest.approx(0.75)


def test_carf_chunk_gradient_reaches_only_the_chunks_below_the_reference():
    e = torch.tensor([3.0, 4.0, 0.5, 5.0], requires_grad=True)
    cls = torch.tensor([P, P, F, F])
    _, terms, _ = method_loss("carf_chunk", torch.zeros(1), LAMBDA1, LAMBDA2, e, cls)
    (g,) = torch.autograd.grad(terms["repulsion"], e)
    assert g.tolist() == pytest.approx([0.0, 0.0, -0.5, 0.0])  # stopgrad reference; 5.0 is above it


def test_carf_soft_weights_the_failed_chunks():
    """Weighted means by hand: w_att = (1, 0.5, 0), w_rep = (0, 0.5, 1) over errors (2, 4, 1):
    L_suc|fail = (2 + 2) / 1.5, L_fail|fail = (2 + 1) / 1.5, R = ReLU(8/3 - 2) = 2/3."""
    err = torch.tensor([1.0, 2.0, 4.0, 1.0])
    cls = torch.tensor([S, P, P, P])
    w_att = torch.tensor([0.0, 1.0, 0.5, 0.0])
    w_rep = torch.tensor([0.0, 0.0, 0.5, 1.0])
    loss, terms, present = _loss("carf_soft", err, cls, w_att=w_att[1:], w_rep=w_rep[1:])
    assert terms["L_suc"].item() == pytest.approx(1.0)
    assert terms["L_suc|fail"].item() == pytest.approx(4 / 1.5)
    assert terms["L_fail|fail"].item() == pytest.approx(3 / 1.5)
    assert terms["repulsion"].item() == pytest.approx(4 / 1.5 - 2.0)
    assert loss.item() == pytest.approx(1.0 + LAMBDA1 * 4 / 1.5 + LAMBDA2 * (4 / 1.5 - 2.0))
    assert all(present.values())
    with pytest.raises(ValueError):
        _loss("carf_soft", err, cls)


def test_the_repulsion_margin_scales_the_reference_and_one_is_the_papers():
    """R = ReLU(m sg(L_suc|fail) - L_fail|fail) (issue 28): at m = 1 the paper's R, closed once the failure-critical
    chunks are fitted worse than the progressive ones; m = 3 keeps it open until they are 3 times worse."""
    err = torch.tensor([1.0, 1.0, 2.0, 2.0])
    cls = torch.tensor([SUC_FAIL, SUC_FAIL, FAIL_FAIL, FAIL_FAIL])
    assert class_terms(err, cls)[0]["repulsion"].item() == 0.0
    assert class_terms(err, cls, margin=3.0)[0]["repulsion"].item() == pytest.approx(1.0)
    assert chunk_repulsion(err, cls, torch.tensor(1.0), margin=3.0).item() == pytest.approx(1.0)
    loss, terms, _ = method_loss("carf", torch.ones(2), 1.0, 0.5, err, cls, margin=3.0)
    assert loss.item() == pytest.approx(1.0 + 1.0 + 0.5 * 1.0) and terms["repulsion"].item() == pytest.approx(1.0)
    assert method_loss("carf", torch.ones(2), 1.0, 0.5, err, cls)[0].item() == pytest.approx(2.0)


def test_the_repulsion_margin_is_left_out_of_the_config_at_the_papers_value_and_checked():
    import json

    from carf_data.core.errors import CarfError
    from carf_train.config import make_config

    assert "repulsion_margin" not in json.loads(make_config(method="carf").to_json())  # fingerprints as before
    assert json.loads(make_config(method="carf", repulsion_margin=4.0).to_json())["repulsion_margin"] == 4.0
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(CarfError, match="repulsion_margin"):
            make_config(method="carf", repulsion_margin=bad)


def test_a_margin_with_room_makes_the_repulsion_act_in_training(tmp_path):
    """On the point-mass dataset the paper's R is rarely positive; with m = 50 it acts in every batch that has both
    failed classes, and the run's config says which margin trained it."""
    import json

    from train_factory import make_train_dataset

    from carf_train.config import TrainConfig
    from carf_train.train import train

    ds = make_train_dataset(tmp_path / "ds")
    kw = dict(method="carf", steps=6, batch_size=16, threads=1, hidden=32, blocks=1)
    wide = train(ds.path, tmp_path / "wide", TrainConfig(**kw, repulsion_margin=50.0))
    assert wide.repulsion_active == pytest.approx(1.0)
    assert json.loads((tmp_path / "wide" / "config.json").read_text())["repulsion_margin"] == 50.0

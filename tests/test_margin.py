"""What the repulsion's margin sees (carf_train.margin, issue 28 item 1): per-class errors at the end of a
run, the ratio over training, and nothing for a method without failed chunks."""

from __future__ import annotations

import json

import pytest
import torch
from train_factory import make_train_dataset

from carf_train.chunks import CLASS_INDEX
from carf_train.config import TrainConfig
from carf_train.margin import chunk_errors, margin_over_training
from carf_train.train import train


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_train_dataset(tmp_path_factory.mktemp("m") / "ds")


def test_a_carf_run_records_the_margin_and_each_class_error(ds, tmp_path):
    r = train(ds.path, tmp_path / "run", TrainConfig(method="carf", steps=6, batch_size=16, threads=1))
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    ce = s["chunk_error"]
    assert ce == r.chunk_error and ce["draws"] == 4
    for name in ("success", "progressive", "failure_critical"):
        assert ce[name]["n"] == len(ce[name]["errors"]) > 0 and ce[name]["mean"] > 0
    assert ce["fail_over_progressive"] == pytest.approx(ce["failure_critical"]["mean"] / ce["progressive"]["mean"])
    assert len(s["margin"]["fail_over_progressive"]) == len(r.metrics)
    m = r.metrics[-1]
    assert s["margin"]["fail_over_progressive"][-1] == pytest.approx(m["L_fail|fail"] / m["L_suc|fail"])


def test_success_only_has_no_margin(ds, tmp_path):
    train(ds.path, tmp_path / "run", TrainConfig(method="success_only", steps=3, batch_size=16, threads=1))
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["chunk_error"] is None and s["margin"] is None


def test_the_errors_use_fixed_draws_and_the_ratio_is_the_epoch_means(ds):
    """The same chunks and (x0, t) draws every call: two runs of one dataset compare chunk for chunk."""
    from carf_train.chunks import load_chunks
    from carf_train.train import FlowModel

    cfg = TrainConfig(method="carf")
    data = load_chunks(ds.path, cfg.horizon, cfg.n_obs, cfg.pad)
    torch.manual_seed(0)
    model = FlowModel(cfg, data.batch(torch.arange(1))["obs"].shape[1], data.action_dim)
    a, b = chunk_errors(model, data, draws=2), chunk_errors(model, data, draws=2)
    assert a == b and a["progressive"]["n"] == int((data.cls == CLASS_INDEX["progressive"]).sum())
    assert chunk_errors(model, data, draws=2, max_chunks=3)["failure_critical"]["n"] == 3
    assert margin_over_training([{"L_fail|fail": 2.0, "L_suc|fail": 4.0, "repulsion": 2.0}]) == {
        "fail_over_progressive": [0.5], "repulsion": [2.0]}
    assert margin_over_training([{"L_fail|fail": None, "L_suc|fail": None, "repulsion": None}]) is None

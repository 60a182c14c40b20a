"""`carf train --holdout-fraction` and `carf eval RUN --dataset DS` (issue 24, item 9): the held-out split, the
offline numbers against a direct computation from the recorded steps, the JSON, and the one-line refusals."""

import json
import subprocess

import numpy as np
import polars as pl
import pytest
import torch
from train_factory import make_train_dataset
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_train.config import EvalConfig, TrainConfig, make_config
from carf_train.evaluate import Policy
from carf_train.offline_eval import offline_evaluate
from carf_train.train import train

torch.set_num_threads(1)
TINY = dict(steps=60, hidden=32, blocks=1, batch_size=32)


@pytest.fixture(scope="module")
def held_run(tmp_path_factory):
    """A point-mass dataset (8 successful, 4 failed episodes) and a carf run that holds out a quarter of each."""
    root = tmp_path_factory.mktemp("offline")
    ds = make_train_dataset(root / "ds", n_success=8, n_failed=4)
    run = root / "run"
    train(ds.path, run, make_config(method="carf", holdout_fraction=0.25, **TINY))
    return ds, run


def test_a_run_holds_out_the_same_episodes_for_every_method_and_seed_and_trains_without_them(held_run, tmp_path):
    ds, run = held_run
    cfg = json.loads((run / "config.json").read_text())
    held = cfg["extra"]["held_out"]
    assert len(held["success"]) == 2 and len(held["failed"]) == 1  # round(0.25 * 8), round(0.25 * 4)
    assert all(e.startswith("success/") for e in held["success"]) and held["failed"][0].startswith("failure/")
    assert cfg["holdout_fraction"] == 0.25
    assert json.loads((run / "summary.json").read_text())["held_out"] == held
    curated = Dataset.open(ds.path).read(S.CURATED)
    trained = cfg["extra"]["class_counts"]
    ok_rows = curated.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS)
    kept = ok_rows.filter(~pl.col(S.EPISODE_ID).is_in(held["success"]))
    assert trained[S.SUCCESS_CLASS] == len(kept) < len(ok_rows)  # the held-out episodes' chunks are not trained on
    fail_rows = curated.filter(pl.col(S.CLASS) != S.SUCCESS_CLASS)
    assert trained[S.PROGRESSIVE] + trained[S.FAILURE_CRITICAL] == len(
        fail_rows.filter(~pl.col(S.EPISODE_ID).is_in(held["failed"])))

    other = tmp_path / "other"
    train(ds.path, other, make_config(method="all_data", seed=3, holdout_fraction=0.25, **TINY))
    assert json.loads((other / "config.json").read_text())["extra"]["held_out"] == held
    # nothing held out: the configuration reads as before (experiment records stay fresh)
    assert "holdout_fraction" not in json.loads(make_config(method="carf").to_json())
    assert TrainConfig.from_dict(cfg).holdout_fraction == 0.25


def _direct(ds, run, held, seed: int, cls: str) -> np.ndarray:
    """Per chunk and action dimension, the squared error of the run's policy (Policy.plan on the raw state
    history, noise drawn as offline_eval draws it: one generator, the chunks in (episode, start) order, success
    chunks first) against the recorded actions, normalised; computed from the `steps` table directly."""
    policy = Policy(run)
    h, n_obs = policy.cfg.horizon, policy.cfg.n_obs
    d = Dataset.open(ds.path)
    ids = held["success"] + held["failed"]
    cur = d.read(S.CURATED).filter(pl.col(S.EPISODE_ID).is_in(ids)).sort([S.EPISODE_ID, S.START_STEP])
    steps = d.read(S.STEPS)
    hist, target, which = [], [], []
    for eid, t, c in cur.select(S.EPISODE_ID, S.START_STEP, S.CLASS).iter_rows():
        ep = steps.filter(pl.col(S.EPISODE_ID) == eid).sort(S.STEP)
        st, ac = np.stack(ep[S.STATE].to_list()), np.stack(ep[S.ACTION].to_list())
        hist.append(st[[max(0, t - k) for k in range(n_obs - 1, -1, -1)]])
        target.append(ac[[min(t + k, len(ac) - 1) for k in range(h)]])
        which.append(c)
    # offline_eval orders its chunks by (episode, start): "failure/..." sorts before "success/..."
    x0 = torch.randn((len(cur), h, policy.action_dim), generator=torch.Generator().manual_seed(seed))
    raw = policy.plan(torch.from_numpy(np.stack(hist)).float(), x0).numpy()
    std, mean = policy.norm.action_std, policy.norm.action_mean
    sq = (((raw - mean) / std - (np.stack(target) - mean) / std) ** 2).mean(1)
    return sq[np.array(which) == cls]


def test_the_offline_numbers_are_the_direct_computation(held_run, tmp_path):
    ds, run = held_run
    held = json.loads((run / "config.json").read_text())["extra"]["held_out"]
    r = offline_evaluate(run, ds.path, EvalConfig(seed=7, samples=1), out=tmp_path / "o.json")
    ok = _direct(ds, run, held, 7, S.SUCCESS_CLASS)
    assert r.success["chunks"] == len(ok) == 2 * 60 and r.success["episodes"] == held["success"]
    np.testing.assert_allclose(r.success["rmse_per_dim"], np.sqrt(ok.mean(0)), rtol=1e-4)
    np.testing.assert_allclose(r.success["rmse"], np.sqrt(ok.mean()), rtol=1e-4)
    fc = _direct(ds, run, held, 7, S.FAILURE_CRITICAL)
    pr = _direct(ds, run, held, 7, S.PROGRESSIVE)
    assert r.failed["failure_critical"]["chunks"] == len(fc) > 0 and r.failed["progressive"]["chunks"] == len(pr) > 0
    np.testing.assert_allclose(r.failed["failure_critical"]["rmse"], np.sqrt(fc.mean()), rtol=1e-4)
    np.testing.assert_allclose(r.failed["progressive"]["rmse"], np.sqrt(pr.mean()), rtol=1e-4)
    np.testing.assert_allclose(r.failed["ratio"], np.sqrt(fc.mean()) / np.sqrt(pr.mean()), rtol=1e-4)
    assert json.loads((tmp_path / "o.json").read_text())["success"] == r.success

    # the same seed, the same numbers; the mean-action predictor (normalised zero) scores its own baseline
    again = offline_evaluate(run, ds.path, EvalConfig(seed=7, samples=1), out=tmp_path / "o.json")
    assert again.success == r.success and again.failed == r.failed
    mean = offline_evaluate(run, ds.path, EvalConfig(seed=7, samples=2), out=tmp_path / "z.json",
                            sample=lambda obs, x0: torch.zeros_like(x0))
    assert mean.success["rmse_per_dim"] == mean.success["baseline_rmse_per_dim"]
    assert mean.failed["ratio"] == pytest.approx(mean.failed["baseline_ratio"])
    assert r.success["baseline_rmse"] == pytest.approx(mean.success["baseline_rmse"])


def test_a_policy_that_returns_the_recorded_chunk_scores_zero(held_run, tmp_path):
    """An oracle: the sampler returns the recorded chunk of each observation (found by its observation), so
    every error is 0 and the ratio is undefined only where the distances are."""
    ds, run = held_run
    from carf_train.chunks import build_chunks
    from carf_train.offline_eval import _held_out_tables

    policy = Policy(run)
    held = json.loads((run / "config.json").read_text())["extra"]["held_out"]
    cur, steps = _held_out_tables(ds.path, held, run)
    data = build_chunks(cur, steps, policy.cfg.horizon, policy.cfg.n_obs, norm=policy.norm)
    b = data.batch(torch.arange(len(data)))
    table = {tuple(o.round(decimals=5).tolist()): a for o, a in zip(b["obs"], b["actions"], strict=True)}

    def oracle(obs, x0):
        return torch.stack([table[tuple(o.round(decimals=5).tolist())] for o in obs])

    r = offline_evaluate(run, ds.path, EvalConfig(samples=2), out=tmp_path / "oracle.json", sample=oracle)
    assert r.success["rmse"] < 1e-6 and max(r.success["rmse_per_dim"]) < 1e-6
    assert r.failed["failure_critical"]["rmse"] < 1e-6 and r.failed["progressive"]["rmse"] < 1e-6
    assert r.success["baseline_rmse"] > 0.1  # the recorded actions are not the mean


def test_eval_dataset_prints_json_and_one_line_refusals(held_run, tmp_path):
    ds, run = held_run
    res = CliRunner().invoke(app, ["eval", str(run), "--dataset", str(ds.path), "--json", "--samples-per-chunk", "1",
                                   "--seed", "7", "--out", str(tmp_path / "cli.json")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["kind"] == "offline" and out["method"] == "carf" and out["saved"] == str(tmp_path / "cli.json")
    assert out["success"] == json.loads((tmp_path / "cli.json").read_text())["success"]
    assert set(out["failed"]) >= {"failure_critical", "progressive", "ratio", "baseline_ratio", "episodes"}
    human = CliRunner().invoke(app, ["eval", str(run), "--dataset", str(ds.path), "--samples-per-chunk", "1",
                                     "--out", str(tmp_path / "h.json")], env={"COLUMNS": "200"})
    assert human.exit_code == 0, human.output
    assert "held-out successful episodes" in human.stdout and "ratio failure-critical / progressive" in human.stdout

    plain = tmp_path / "plain"  # trained on every episode: nothing to evaluate on, one line, exit 2
    train(ds.path, plain, make_config(method="success_only", **TINY))
    p = subprocess.run(["carf", "eval", str(plain), "--dataset", str(ds.path)], capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "every successful episode" in p.stderr and "--holdout-fraction" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (plain / "eval").exists()
    p = subprocess.run(["carf", "eval", str(run), "--dataset", str(ds.path), "--task", "pick_lift"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "not both" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(["carf", "train", str(ds.path), "--holdout-fraction", "0.9", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "--holdout-fraction" in p.stderr and not (tmp_path / "x").exists()

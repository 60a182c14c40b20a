"""`carf train` and `carf eval` end to end: the run folder, reproducibility, a real closed loop in the
pick_lift MuJoCo task and in a point mass, the Rerun recording, and one-line errors."""

import csv
import json
import os
import subprocess

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file
from train_factory import PointMass, make_pick_lift_dataset, make_train_dataset
from typer.testing import CliRunner

from carf_cli.app import app
from carf_train.config import EvalConfig, TrainConfig, make_config
from carf_train.evaluate import evaluate
from carf_train.train import train

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco's first import: the recording renders frames
torch.set_num_threads(1)
TINY = ["--epochs", "2", "--hidden", "32", "--blocks", "1", "--batch-size", "32"]


@pytest.fixture(scope="module")
def pick_lift_ds(tmp_path_factory):
    return make_pick_lift_dataset(tmp_path_factory.mktemp("pl") / "ds", n_success=3, n_failed=2)


def test_train_then_eval_on_pick_lift(pick_lift_ds, tmp_path):
    runner = CliRunner()
    run = tmp_path / "run"
    r = runner.invoke(app, ["train", str(pick_lift_ds.path), "--method", "carf", "--out", str(run), *TINY])
    assert r.exit_code == 0, r.output
    assert "trained carf" in r.output
    for name in ("model.safetensors", "model_last.safetensors", "norm.safetensors", "config.json",
                 "metrics.csv", "curves.png"):
        assert (run / name).is_file(), name
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert cfg.method == "carf" and cfg.epochs == 2 and cfg.lambda1 == 0.05 and cfg.lambda2 == 0.01
    assert cfg.extra["state_dim"] == 14 and cfg.extra["action_dim"] == 4
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert len(rows) == 2
    for term in ("loss", "L_suc", "L_suc|fail", "L_fail|fail", "repulsion"):
        assert np.isfinite(float(rows[-1][term])), term
    assert Image.open(run / "curves.png").size[0] > 100
    assert any(k.startswith("velocity.") for k in load_file(str(run / "model.safetensors")))

    r = runner.invoke(app, ["eval", str(run), "--task", "pick_lift", "--episodes", "2", "--seed", "3",
                            "--record", "1"])
    assert r.exit_code == 0, r.output
    assert "Wilson 95%" in r.output
    res = json.loads((run / "eval" / "pick_lift_seed3.json").read_text())
    assert res["episodes"] == 2 and len(res["per_episode"]) == 2
    assert 0 <= res["wilson95"][0] <= res["success_rate"] <= res["wilson95"][1] <= 1
    assert res["steps"] == sum(res["episode_steps"]) > 0

    from rerun.chunk import RrdReader

    reader = RrdReader(res["recording"])
    entities = {str(c.entity_path) for c in reader.stream().to_chunks()}
    assert "/rollouts/episode_000/state" in entities and "/rollouts/episode_000/action" in entities
    assert "/rollouts/episode_000/camera" in entities and "/rollouts/episode_000/ee" in entities
    rows = sum(c.num_rows for c in reader.stream().to_chunks() if str(c.entity_path).endswith("/action"))
    assert rows == res["episode_steps"][0]


def test_the_whole_pipeline_on_part_of_the_bundled_sample(tmp_path):
    """samples/ MCAP -> carf ingest -> label -> score -> train -> eval, a few episodes of each kind."""
    import shutil
    from pathlib import Path

    samples = Path(__file__).resolve().parents[1] / "samples"
    src = tmp_path / "src"
    for kind, n in (("success", 6), ("failure", 4)):
        (src / kind).mkdir(parents=True)
        for f in sorted((samples / kind).glob("*.mcap"))[:n]:
            shutil.copy(f, src / kind / f.name)
    ds, run = tmp_path / "ds", tmp_path / "run"
    runner = CliRunner()
    for args in (["ingest", str(src), "--mapping", str(samples / "mapping.toml"), "--out", str(ds)],
                 ["label", str(ds)], ["score", str(ds)],
                 ["train", str(ds), "--method", "carf", "--out", str(run), *TINY],
                 ["eval", str(run), "--task", "pick_lift", "--episodes", "2"]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, (args[0], r.output, r.exception)
    res = json.loads((run / "eval" / "pick_lift_seed0.json").read_text())
    assert res["episodes"] == 2 and res["method"] == "carf"
    counts = json.loads((run / "config.json").read_text())["extra"]["class_counts"]
    assert counts["success"] > 0 and counts["progressive"] + counts["failure_critical"] > 0


def test_every_method_trains_and_evaluates_on_the_same_initial_conditions(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=6, n_failed=3)
    results = {}
    for method in ("carf", "success_only", "all_data", "cgfm", "attract_only", "repel_only"):
        cfg = make_config(method=method, epochs=2, hidden=32, blocks=1, batch_size=32)
        train(ds.path, tmp_path / method, cfg)
        results[method] = evaluate(tmp_path / method, "point_mass", EvalConfig(episodes=4, seed=5, record=1),
                                   task_factory=PointMass)
    seeds = {tuple(r.initial_seeds) for r in results.values()}
    assert len(seeds) == 1  # the same initial conditions for every method
    from rerun.chunk import RrdReader

    starts = set()
    for r in results.values():
        for c in RrdReader(r.recording).stream().to_chunks():
            if str(c.entity_path).endswith("/state"):
                rows = c.to_record_batch().select(["step", "Scalars:scalars"]).to_pylist()
                first = [row for row in rows if row["step"] == 0]
                starts.add(tuple(np.round(first[0]["Scalars:scalars"], 6)))
    assert len(starts) == 1
    assert results["cgfm"].method == "cgfm"


def test_without_its_failure_terms_carf_is_success_only_bit_for_bit(tmp_path):
    """Common random numbers: every method draws the same success chunks, noise and flow times at a seed and
    the failed chunks on top, so with lambda1 = lambda2 = 0 carf (and its ablations) train success_only's
    weights exactly; with the default lambdas they differ."""
    ds = make_train_dataset(tmp_path / "pm", n_success=4, n_failed=3)
    tiny = {"steps": 12, "hidden": 32, "blocks": 1, "batch_size": 16}
    weights = {}
    for name, method, lambdas in (("success_only", "success_only", {}), ("carf0", "carf", {"lambda1": 0.0, "lambda2": 0.0}),
                                  ("repel0", "repel_only", {"lambda2": 0.0}), ("carf", "carf", {})):
        train(ds.path, tmp_path / name, make_config(method=method, **tiny, **lambdas))
        weights[name] = {f: load_file(str(tmp_path / name / f)) for f in ("model.safetensors", "model_last.safetensors")}

    def same(a, b):
        return all(torch.equal(weights[a][f][k], weights[b][f][k]) for f in weights[a] for k in weights[a][f])

    assert same("carf0", "success_only") and same("repel0", "success_only")
    assert not same("carf", "success_only")
    counts = json.loads((tmp_path / "carf" / "summary.json").read_text())["batch_class_counts"]
    assert counts["success_batch_size"] == 16 and counts["fail_batch_size"] == 8  # default: half the batch
    assert counts["per_step"]["success"] == {"mean": 16.0, "min": 16, "max": 16}
    assert counts["total"]["success"] == 12 * 16
    assert counts["total"]["progressive"] + counts["total"]["failure_critical"] == 12 * 8
    assert counts["per_step"]["failure_critical"]["min"] >= 1 and counts["total"]["indeterminate"] == 0
    only = json.loads((tmp_path / "success_only" / "summary.json").read_text())["batch_class_counts"]
    assert only["fail_batch_size"] == 0 and only["total"] == {**counts["total"], "progressive": 0,
                                                              "failure_critical": 0}


def test_all_data_and_ra_bc_draw_every_failed_chunk_indeterminate_included(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=3)
    for method in ("all_data", "ra_bc", "cgfm"):
        cfg = make_config(method=method, steps=40, hidden=32, blocks=1, batch_size=8, fail_batch_size=12)
        r = train(ds.path, tmp_path / method, cfg)
        assert np.isfinite(r.metrics[-1]["loss"])
        c = r.batch_class_counts
        assert c["fail_batch_size"] == 12 and c["per_step"]["success"]["min"] == 8
        assert c["total"]["indeterminate"] > 0  # the chunks `curated` drops
        assert sum(c["total"].values()) == 40 * (8 + 12)


def test_an_episode_does_not_depend_on_its_batch(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=4, n_failed=2)
    train(ds.path, tmp_path / "run", make_config(method="carf", epochs=1, hidden=32, blocks=1, batch_size=32))
    a = evaluate(tmp_path / "run", "pm", EvalConfig(episodes=5, seed=2, batch_envs=5), task_factory=PointMass,
                 out=tmp_path / "a.json")
    b = evaluate(tmp_path / "run", "pm", EvalConfig(episodes=5, seed=2, batch_envs=2), task_factory=PointMass,
                 out=tmp_path / "b.json")
    assert a.episode_steps == b.episode_steps and a.per_episode == b.per_episode


def test_same_seed_same_weights(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    w = []
    for k, seed in enumerate((1, 1, 2)):
        cfg = make_config(method="carf", epochs=2, hidden=32, blocks=1, batch_size=32, seed=seed)
        train(ds.path, tmp_path / f"r{k}", cfg)
        w.append(load_file(str(tmp_path / f"r{k}" / "model.safetensors")))
    assert all(torch.equal(w[0][k], w[1][k]) for k in w[0])
    assert not all(torch.equal(w[0][k], w[2][k]) for k in w[0])


@pytest.mark.parametrize("options", [{"pad": "drop"}, {"n_obs": 1, "balance": "uniform"},
                                     {"method": "repel_only", "balance": "quota", "n_action_steps": 16}])
def test_data_and_execution_options_train_and_run(tmp_path, options):
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    cfg = make_config(**{"method": "carf", "epochs": 1, "hidden": 32, "blocks": 1, "batch_size": 32, **options})
    r = train(ds.path, tmp_path / "run", cfg)
    assert np.isfinite(r.metrics[0]["loss"])
    e = evaluate(tmp_path / "run", "pm", EvalConfig(episodes=2), task_factory=PointMass)
    assert e.steps > 0
    saved = TrainConfig.from_dict(json.loads((tmp_path / "run" / "config.json").read_text()))
    assert all(getattr(saved, k) == v for k, v in options.items())


def test_paper_preset_and_overrides():
    cfg = make_config("paper", method="all_data")
    assert (cfg.lr, cfg.batch_size, cfg.epochs) == (1e-5, 64, 50)
    assert make_config("paper", lr=3e-4).lr == 3e-4


def test_user_errors_are_one_line(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=0, n_failed=3)
    out = subprocess.run(["carf", "train", str(ds.path), "--method", "carf", *TINY], capture_output=True, text=True)
    assert out.returncode == 2
    assert "no success chunks" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(["carf", "eval", str(tmp_path / "nowhere")], capture_output=True, text=True)
    assert out.returncode == 2 and "not a training run" in out.stderr and "Traceback" not in out.stderr
    r = CliRunner().invoke(app, ["train", str(ds.path), "--method", "nonsense"])
    assert r.exit_code != 0 and "unknown method" in str(r.exception)


def test_out_of_range_options_are_one_line_errors(tmp_path):
    """Zero epochs, an empty env batch, zero Euler steps or more executed actions than H: CarfError, no traceback."""
    from carf_data.core.errors import CarfError

    with pytest.raises(CarfError, match="epochs must be >= 1"):
        make_config(epochs=0)
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    train(ds.path, tmp_path / "run", make_config(method="carf", epochs=1, hidden=32, blocks=1, batch_size=32))
    for bad, match in (({"batch_envs": 0}, "batch-envs"), ({"flow_steps": 0}, "flow-steps"),
                       ({"n_action_steps": 17}, "must be in 1..H=16"), ({"n_action_steps": 0}, "must be in 1..H")):
        with pytest.raises(CarfError, match=match):
            evaluate(tmp_path / "run", "pm", EvalConfig(episodes=2, **bad), task_factory=PointMass,
                     out=tmp_path / "e.json")


def test_stale_curated_chunks_are_refused(tmp_path):
    """Labels re-run after `carf score` leave `curated` stale: training on it is a one-line error, as scoring
    stale labels is."""
    from carf_data.core.errors import CarfError

    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    ds.record_stage("score", {}, "scored")
    train(ds.path, tmp_path / "ok", make_config(method="carf", epochs=1, hidden=32, blocks=1, batch_size=32))
    ds.record_stage("label", {}, "relabelled")  # marks score (and so curated) stale
    with pytest.raises(CarfError, match="stale"):
        train(ds.path, tmp_path / "run", make_config(method="carf", epochs=1, hidden=32, blocks=1, batch_size=32))


def test_an_out_path_that_cannot_be_written_fails_before_the_work(tmp_path):
    from carf_data.core.errors import CarfError

    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    (tmp_path / "afile").write_text("")
    cfg = make_config(method="carf", epochs=1, hidden=32, blocks=1, batch_size=32)
    with pytest.raises(CarfError, match="run folder is a file"):
        train(ds.path, tmp_path / "afile", cfg)
    train(ds.path, tmp_path / "run", cfg)
    with pytest.raises(CarfError, match="is a file"):
        evaluate(tmp_path / "run", "pm", EvalConfig(episodes=1), task_factory=PointMass, out=tmp_path / "afile" / "e.json")
    with pytest.raises(CarfError, match="is a folder"):
        evaluate(tmp_path / "run", "pm", EvalConfig(episodes=1), task_factory=PointMass, out=tmp_path / "run")

"""`carf experiment`: the config's validation, a tiny experiment end to end, resuming after a kill, the
paired statistics against hand-computed cases, and the fairness of what every method gets."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from train_factory import make_train_dataset

from carf_data.core.errors import CarfError
from carf_train.experiment import config as exp_config
from carf_train.experiment.plan import runs
from carf_train.experiment.stats import mcnemar_exact, paired_bootstrap, paired_test

TINY = """
[experiment]
name = "tiny"
results = "results"
methods = ["success_only", "carf"]
seeds = [0]
scenes = 3
eval_seed = 5
steps = 8
[train]
hidden = 32
blocks = 1
batch_size = 32
[[task]]
name = "pick_lift"
successes = 3
injected = 2
natural = 1
settings = ["stop"]
train = { batch_size = 16 }
"""


def carf(*args, timeout=600, **kw):
    env = {**os.environ, "MUJOCO_GL": "egl", "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "carf_cli.app", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


def write(tmp_path: Path, text: str = TINY) -> Path:
    p = tmp_path / "exp.toml"
    p.write_text(text)
    return p


# ---- the experiment file -------------------------------------------------------------------------
@pytest.mark.parametrize("edit,needle", [
    (("methods =", "method ="), "unknown key 'method' in [experiment] (did you mean 'methods'?)"),
    (('"carf"]', '"crf"]'), "unknown method 'crf' (did you mean 'carf'?)"),
    (("successes = 3", "sucesses = 3"), "unknown key 'sucesses' in [[task]] #1 (did you mean 'successes'?)"),
    (('settings = ["stop"]', 'settings = ["halt"]'), "unknown setting 'halt'"),
    (("hidden = 32", "hiden = 32"), "unknown key 'hiden' in [train] (did you mean 'hidden'?)"),
    (('"success_only", ', ""), "must include success_only"),
    (("scenes = 3", 'scenes = "3"'), "[experiment] scenes = '3' must be a int"),
    (("injected = 2\nnatural = 1", "injected = 0\nnatural = 0"), "has no failed episodes"),
])
def test_a_mistake_in_the_experiment_file_is_one_line_naming_the_key(tmp_path, edit, needle):
    path = write(tmp_path, TINY.replace(*edit))
    with pytest.raises(CarfError) as e:
        exp_config.load(path)
    assert needle in str(e.value) and str(path) in str(e.value)
    res = carf("experiment", "run", path)
    assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_the_experiment_file_in_the_repository_is_valid():
    exp = exp_config.load(Path(__file__).resolve().parents[1] / "experiments" / "pick_place.toml")
    assert len(runs(exp)) == 2 * 8 * 3 and exp.scenes == 200


# ---- statistics against hand-computed cases ----------------------------------------------------------
def test_mcnemar_exact_by_hand():
    # b = 1, c = 6: P(X <= 1 | n = 7) = (1 + 7) / 128, two-sided 16 / 128
    assert mcnemar_exact(1, 6) == pytest.approx(16 / 128)
    assert mcnemar_exact(6, 1) == pytest.approx(16 / 128)
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(3, 3) == 1.0  # capped at 1
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 1024)


def test_paired_test_counts_the_discordant_pairs_and_bootstraps_the_difference():
    a = np.array([1, 1, 1, 0, 0, 1, 1, 0, 1, 1])
    b = np.array([1, 0, 0, 0, 1, 0, 1, 0, 0, 1])
    t = paired_test(a, b, rounds=4000)
    assert (t.a_only, t.b_only, t.pairs) == (4, 1, 10)
    assert t.diff == pytest.approx(0.7 - 0.4)
    assert t.p_mcnemar == pytest.approx(2 * (1 + 5) / 32)
    assert t.ci95[0] < t.diff < t.ci95[1]
    assert paired_bootstrap(a, a) == (0.0, 0.0)  # identical outcomes: no difference in any resample
    with pytest.raises(ValueError):
        paired_test(a, b[:5])


# ---- fairness ----------------------------------------------------------------------------------------
def test_success_only_does_not_depend_on_the_failed_episodes_beside_the_successes(tmp_path):
    """The same successes with and without failures beside them: the same normalisation, the same weights
    (before, NormStats were fitted on every curated episode, so the failures moved success_only)."""
    from carf_train.chunks import dataset_norm
    from carf_train.config import make_config
    from carf_train.train import train

    with_fail = make_train_dataset(tmp_path / "a", n_success=6, n_failed=4)
    alone = make_train_dataset(tmp_path / "b", n_success=6, n_failed=0)
    na, nb = dataset_norm(with_fail.path), dataset_norm(alone.path)
    assert np.array_equal(na.state_mean, nb.state_mean) and np.array_equal(na.action_std, nb.action_std)
    cfg = dict(method="success_only", steps=6, hidden=32, blocks=1, batch_size=32, seed=3)
    train(with_fail.path, tmp_path / "ra", make_config(**cfg))
    train(alone.path, tmp_path / "rb", make_config(**cfg))
    wa, wb = load_file(str(tmp_path / "ra" / "model.safetensors")), load_file(str(tmp_path / "rb" / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_every_method_takes_the_same_number_of_optimiser_steps(tmp_path):
    from carf_train.config import make_config
    from carf_train.train import train

    ds = make_train_dataset(tmp_path / "ds", n_success=6, n_failed=4)
    got = {}
    for m in ("success_only", "carf", "all_data", "carf_chunk"):
        r = train(ds.path, tmp_path / m, make_config(method=m, steps=7, hidden=16, blocks=1, batch_size=16))
        got[m] = (r.steps, round(r.epochs, 3))
        assert json.loads((tmp_path / m / "summary.json").read_text())["steps"] == 7
    assert {s for s, _ in got.values()} == {7}
    # epochs are passes over the successful chunks, which every method draws alike (issue 23)
    assert got["success_only"][1] == got["carf"][1] == got["all_data"][1]


def test_carf_soft_needs_scores(tmp_path):
    from carf_train.config import make_config
    from carf_train.train import train

    ds = make_train_dataset(tmp_path / "ds", n_success=3, n_failed=2)
    with pytest.raises(CarfError, match="carf_soft needs the `scores` table"):
        train(ds.path, tmp_path / "r", make_config(method="carf_soft", steps=2, hidden=16, blocks=1))


# ---- a tiny experiment end to end, resumed after a kill ------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiment")
    path = write(root)
    res = carf("experiment", "run", path, "--jobs", "2")
    assert res.returncode == 0, res.stdout + res.stderr
    return path


def _records(path: Path) -> dict[str, tuple[float, str]]:
    rec = path.parent / "results" / "records"
    return {str(p.relative_to(rec)): (p.stat().st_mtime_ns, p.read_text()) for p in sorted(rec.rglob("*.json"))}


def test_a_tiny_experiment_runs_end_to_end_and_reports(tiny):
    recs = _records(tiny)
    assert set(recs) == {"pick_lift-stop/dataset.json", "pick_lift-stop/success_only-s0.json",
                         "pick_lift-stop/carf-s0.json"}
    so = json.loads(recs["pick_lift-stop/success_only-s0.json"][1])
    cf = json.loads(recs["pick_lift-stop/carf-s0.json"][1])
    assert so["steps"] == cf["steps"] == 8 and len(so["outcomes"]) == so["scenes"] == 3
    assert so["train_config"]["batch_size"] == cf["train_config"]["batch_size"] == 16  # the task's own train
    assert so["train_config"]["hidden"] == 32  # and the file's [train] under it
    assert so["initial_seeds_digest"] == cf["initial_seeds_digest"]  # the same scenes
    assert cf["repulsion_active"] is not None and so["repulsion_active"] is None
    ds = json.loads(recs["pick_lift-stop/dataset.json"][1])
    assert ds["episodes"]["success"] == 3 and ds["episodes"]["failed"] == 3
    assert ds["episodes"]["failure_modes"].get("natural") == 1
    # every method of the cell trained with the very same normalisation file
    runs_dir = tiny.parent / "results" / "runs" / "pick_lift-stop"
    norms = {(runs_dir / r / "norm.safetensors").read_bytes() for r in ("success_only-s0", "carf-s0")}
    assert len(norms) == 1 and norms == {(tiny.parent / "results" / "data" / "pick_lift-stop" /
                                          "norm.safetensors").read_bytes()}
    res = carf("experiment", "report", tiny)
    assert res.returncode == 0, res.stderr
    md = (tiny.parent / "results" / "tiny.md").read_text()
    assert "## Table II" in md and "## Table III" in md and "| CARF |" in md and "McNemar" in md
    assert f"{so['successes']} / 3" in md
    assert (tiny.parent / "results" / "tiny.png").stat().st_size > 5000
    # what the margin saw (issue 28 item 1): carf's final fail / progressive ratio, from its run folder
    summary = json.loads((runs_dir / "carf-s0" / "summary.json").read_text())
    ratio = summary["chunk_error"]["fail_over_progressive"]
    assert "## What the margin sees" in md and f"| pick_lift, stop | carf | 1 | {ratio:.2f} |" in md
    assert "| pick_lift, stop | success_only |" not in md  # no failed chunk: nothing to measure
    # the record keeps what the margin saw, without the per-chunk errors (run folders are not committed)
    assert cf["chunk_error"]["fail_over_progressive"] == ratio and "errors" not in cf["chunk_error"]["progressive"]
    assert "chunk_error" not in so
    assert (tiny.parent / "results" / "tiny-margin.png").stat().st_size > 5000


def test_the_margin_section_reads_the_records_where_the_run_folders_are_gone(tiny, tmp_path):
    """A clone has the committed records but no run folders: the margin table comes from each record's
    chunk_error (issue 28); a record whose fingerprint is not the run's (stale) is not read."""
    import shutil

    copy = tmp_path / "clone"
    shutil.copytree(tiny.parent, copy, ignore=shutil.ignore_patterns("runs", "data", "tiny-margin.png"))
    cf = json.loads((copy / "results" / "records" / "pick_lift-stop" / "carf-s0.json").read_text())
    ratio = cf["chunk_error"]["fail_over_progressive"]
    res = carf("experiment", "report", copy / tiny.name)
    assert res.returncode == 0, res.stderr
    md = (copy / "results" / "tiny.md").read_text()
    assert f"| pick_lift, stop | carf | 1 | {ratio:.2f} | – |" in md and "its record (1 runs" in md
    assert not (copy / "results" / "tiny-margin.png").exists()  # no per-chunk errors: no picture
    cf["fingerprint"] = "not-this-run"
    (copy / "results" / "records" / "pick_lift-stop" / "carf-s0.json").write_text(json.dumps(cf))
    res = carf("experiment", "report", copy / tiny.name)
    assert res.returncode == 0, res.stderr
    assert "| pick_lift, stop | carf | 1 |" not in (copy / "results" / "tiny.md").read_text()


def test_calibration_shares_the_recordings_and_its_table_says_the_budget(tiny):
    """A second file on the same results folder, with calibration counts and its own budget: the
    calibration takes the recorded successes, and the report's table shows each record's steps and epochs
    (a task's budget can change between calibrations, and the rates are not comparable without it)."""
    cal = tiny.parent / "cal.toml"
    cal.write_text(TINY.replace('name = "tiny"', 'name = "cal"').replace('settings = ["stop"]',
                                                                         'settings = ["stop"]\ncalibrate = [2]\nsteps = 12'))
    res = carf("experiment", "calibrate", cal)
    assert res.returncode == 0, res.stdout + res.stderr
    rec = json.loads((tiny.parent / "results" / "calibration" / "pick_lift" / "n2-scenes6.json").read_text())
    assert rec["steps"] == 12 and rec["calibration_successes"] == 2 and len(rec["outcomes"]) == 3
    # on the calibration scenes (eval_seed + 1 by default), none of them a test scene
    test = json.loads((tiny.parent / "results" / "records" / "pick_lift-stop" / "success_only-s0.json").read_text())
    assert rec["eval_seed"] == 6 and test["eval_seed"] == 5
    assert rec["initial_seeds_digest"] != test["initial_seeds_digest"]
    assert not (tiny.parent / "results" / "calibration" / "pick_lift" / "n2.json").exists()
    assert carf("experiment", "report", cal).returncode == 0
    md = (tiny.parent / "results" / "cal.md").read_text()
    assert "| task | successes | steps | epochs | scenes (eval seed) | success rate % (Wilson 95 %) | record |" in md
    assert f"| pick_lift | 2 | 12 | {rec['epochs']:.1f} | 3 (6) | {100 * rec['success_rate']:.1f} (" in md
    assert "calibration scenes `calibration_seed = 6` (3 scenes, 0 shared with the test scenes)" in md


def test_a_rerun_does_nothing_and_a_killed_run_resumes_without_redoing_finished_runs(tiny):
    before = _records(tiny)
    res = carf("experiment", "run", tiny)
    assert res.returncode == 0 and "nothing to do" in res.stdout + res.stderr
    assert _records(tiny) == before
    # lose one record, start again and kill the run while it works on it
    lost = tiny.parent / "results" / "records" / "pick_lift-stop" / "carf-s0.json"
    lost.unlink()
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "experiment", "run", str(tiny)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            start_new_session=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "job(s) to run" in line:
            break
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert "0 dataset(s) to prepare, 1 job(s) to run" in "".join(lines)  # the dataset is not made again
    assert not lost.exists()
    res = carf("experiment", "run", tiny)
    assert res.returncode == 0, res.stdout + res.stderr
    said = res.stdout + res.stderr
    assert "1 finished record(s) skipped" in said and "1 job(s) done" in said
    after = _records(tiny)
    for name, value in before.items():
        if name != "pick_lift-stop/carf-s0.json":
            assert after[name] == value  # untouched: same bytes, same mtime
    assert json.loads(after["pick_lift-stop/carf-s0.json"][1])["outcomes"] == \
        json.loads(before["pick_lift-stop/carf-s0.json"][1])["outcomes"]  # and the redone run is the same run


def test_sources_find_recordings_a_task_name_with_a_slash_puts_in_a_subfolder(tmp_path):
    """`carf sim record metaworld/pick-place-v3` writes success/metaworld/pick-place-v3_0000.mcap: the
    calibration and the cells must find those files (they found none, and `carf ingest` got no SRC)."""
    from carf_train.experiment.plan import Cell
    from carf_train.experiment.prepare import sources

    cfg = exp_config.load(write(tmp_path, TINY.replace('"pick_lift"', '"metaworld/pick-place-v3"')))
    cell = Cell(cfg, cfg.tasks[0], "stop")
    for kind, names in (("success", ["a_0001", "a_0000", "a_0002"]), ("failure", ["a_0000_slip"])):
        d = cell.recordings / kind / "metaworld"
        d.mkdir(parents=True)
        for n in names:
            (d / f"{n}.mcap").write_bytes(b"")
    got = [Path(p).relative_to(cell.recordings).as_posix() for p in sources(cell, 2)]
    assert got == ["success/metaworld/a_0000.mcap", "success/metaworld/a_0001.mcap",
                   "failure/metaworld/a_0000_slip.mcap"]


def test_sources_without_recordings_is_one_clear_error(tmp_path):
    from carf_train.experiment.plan import Cell
    from carf_train.experiment.prepare import sources

    cfg = exp_config.load(write(tmp_path))
    cell = Cell(cfg, cfg.tasks[0], "stop")
    with pytest.raises(CarfError, match="no successful recordings"):
        sources(cell, 2)


def test_a_task_can_have_its_own_training_options_and_the_others_keep_their_records(tmp_path):
    """train = {...} under [[task]]: over the file's [train] for that task's runs (every method alike); the
    other tasks' run fingerprints, and every dataset's, are those of a file without it."""
    plain = TINY.replace("train = { batch_size = 16 }\n", "")
    two = plain + plain[plain.index("[[task]]"):].replace('"pick_lift"', '"pick_place"')
    base = {(r.cell.task.name, r.method): r for r in runs(exp_config.load(write(tmp_path, two)))}
    (tmp_path / "b").mkdir()
    own = exp_config.load(write(tmp_path / "b", two.replace('name = "pick_place"',
                                                            'name = "pick_place"\ntrain = { batch_size = 256 }')))
    by_task = {(r.cell.task.name, r.method): r for r in runs(own)}
    assert by_task[("pick_place", "carf")].cell.train == {"hidden": 32, "blocks": 1, "batch_size": 256}
    assert by_task[("pick_lift", "carf")].cell.train == {"hidden": 32, "blocks": 1, "batch_size": 32}
    assert by_task[("pick_lift", "carf")].fingerprint() == base[("pick_lift", "carf")].fingerprint()
    assert by_task[("pick_place", "carf")].fingerprint() != base[("pick_place", "carf")].fingerprint()
    assert by_task[("pick_place", "carf")].cell.data_fingerprint() == base[("pick_place", "carf")].cell.data_fingerprint()
    for bad, needle in (("train = { batch_sise = 8 }", "did you mean 'batch_size'"),
                        ("train = { batch_size = 0 }", "batch_size and steps/epochs must be >= 1"),
                        ("train = 3", "must be a table of training options")):
        with pytest.raises(CarfError, match=needle):
            exp_config.load(write(tmp_path, plain.replace('settings = ["stop"]', f'settings = ["stop"]\n{bad}')))


def test_a_task_can_have_its_own_budget_and_the_others_keep_their_records(tmp_path):
    """steps under [[task]]: that task's runs (every method alike) train for it; the fingerprints of the
    other tasks' runs, and every dataset's, are those of a file without the key."""
    plain = exp_config.load(write(tmp_path))
    two = TINY + TINY[TINY.index("[[task]]"):].replace('"pick_lift"', '"pick_place"')
    (tmp_path / "b").mkdir()
    longer = exp_config.load(write(tmp_path / "b", two.replace('name = "pick_place"',
                                                               'name = "pick_place"\nsteps = 40')))
    assert longer.tasks[1].steps == 40 and longer.tasks[0].steps is None
    by_task = {(r.cell.task.name, r.method): r for r in runs(longer)}
    assert by_task[("pick_place", "carf")].cell.steps == 40 and by_task[("pick_lift", "carf")].cell.steps == 8
    base = {(r.cell.task.name, r.method): r for r in runs(plain)}
    assert by_task[("pick_lift", "carf")].fingerprint() == base[("pick_lift", "carf")].fingerprint()
    assert by_task[("pick_place", "carf")].cell.data_fingerprint() == dict(
        (r.cell.task.name, r) for r in runs(exp_config.load(write(tmp_path / "b", two))))["pick_place"].cell.data_fingerprint()
    with pytest.raises(CarfError, match="steps must be >= 1"):
        exp_config.load(write(tmp_path, TINY.replace('name = "pick_lift"', 'name = "pick_lift"\nsteps = 0')))


# ---- issue 23: the scene-clustered bootstrap against an exact enumeration --------------------------------
def _exact_quantiles(d: np.ndarray) -> tuple[float, float]:
    """The 2.5 / 97.5 % quantiles of the scene bootstrap's distribution, by enumerating every resample of
    the scenes (n^n index tuples, each as likely), every seed of a scene together."""
    import itertools

    per_scene = d.mean(0)
    n = per_scene.size
    means = np.sort([per_scene[list(ix)].mean() for ix in itertools.product(range(n), repeat=n)])
    cdf = np.arange(1, means.size + 1) / means.size
    return float(means[np.searchsorted(cdf, 0.025)]), float(means[np.searchsorted(cdf, 0.975)])


def test_the_bootstrap_resamples_scenes_with_all_their_seeds_as_an_exact_enumeration_says():
    """2 seeds x 3 scenes; A beats B on scene 0 at both seeds, ties elsewhere. Resampling the 3 scenes, the
    mean difference is k/3 with k ~ Binomial(3, 1/3): P(k = 3) = 1/27 > 2.5 %, so the upper limit is 1.0.
    Resampling the 6 (seed, scene) pairs as independent (the old interval) makes it k/6, k ~ Bin(6, 1/3),
    P(k >= 5) = 13/729 < 2.5 %: an upper limit of 4/6, too narrow."""
    from carf_train.experiment.stats import scene_bootstrap

    a = np.array([[1, 0, 0], [1, 1, 0]])
    b = np.array([[0, 0, 0], [0, 1, 0]])
    assert _exact_quantiles(a - b) == (0.0, 1.0)
    t = paired_test(a, b, rounds=20_000)
    assert t.ci95 == (0.0, 1.0) and t.scenes == 3 and t.pairs == 6
    assert t.diff == pytest.approx(1 / 3) and t.seed_diffs == pytest.approx((1 / 3, 1 / 3)) and t.seed_sd == 0.0
    # the resampled means take the enumerated values with the enumerated frequencies
    draws = scene_bootstrap(a, b, rounds=20_000)
    freq = {k: np.mean(np.isclose(draws, k / 3)) for k in range(4)}
    for k, p in zip(range(4), (8 / 27, 12 / 27, 6 / 27, 1 / 27), strict=True):
        assert freq[k] == pytest.approx(p, abs=0.012)
    flat = (a - b).reshape(1, -1)  # one "seed" of 6 scenes: every pair its own cluster
    assert _exact_quantiles(flat) == pytest.approx((0.0, 4 / 6))
    assert paired_test(flat, np.zeros_like(flat), rounds=20_000).ci95 == pytest.approx((0.0, 4 / 6))
    # per-seed differences and their spread
    t2 = paired_test(np.array([[1, 1, 0, 0], [1, 0, 0, 0]]), np.array([[0, 0, 0, 0], [1, 0, 0, 0]]))
    assert t2.seed_diffs == pytest.approx((0.5, 0.0)) and t2.seed_sd == pytest.approx(np.std([0.5, 0.0], ddof=1))


# ---- issue 23: training options per method and per setting, variant record paths ------------------------
def test_method_and_setting_options_resolve_most_specific_first_and_name_the_variant_path(tmp_path):
    from carf_train.experiment.plan import Cell

    text = TINY.replace('settings = ["stop"]\ntrain = { batch_size = 16 }',
                        'settings = ["stop", "continue"]\n'
                        'train = { batch_size = 16, stop = { lr = 0.002, carf = { blocks = 2 } } }') \
        .replace("[[task]]", "[train.carf]\nhidden = 48\nbatch_size = 24\n[[task]]", 1)
    exp = exp_config.load(write(tmp_path, text))
    by = {(r.cell.setting, r.method): r for r in runs(exp)}
    stop, cont = Cell(exp, exp.tasks[0], "stop"), Cell(exp, exp.tasks[0], "continue")
    assert stop.train == cont.train == {"hidden": 32, "blocks": 1, "batch_size": 16}  # the cells' defaults
    # [train], [train.carf], then the task's train (its batch_size wins over [train.carf]'s), stop, stop.carf
    assert stop.train_for("carf") == {"hidden": 48, "blocks": 2, "batch_size": 16, "lr": 0.002}
    assert cont.train_for("carf") == {"hidden": 48, "blocks": 1, "batch_size": 16}
    assert stop.train_for("success_only") == {"hidden": 32, "blocks": 1, "batch_size": 16, "lr": 0.002}
    assert by[("stop", "carf")].record.name == "carf-s0+blocks=2+hidden=48+lr=0.002.json"
    assert by[("continue", "carf")].record.name == "carf-s0+hidden=48.json"
    assert by[("continue", "success_only")].record.name == "success_only-s0.json"  # no variant: as before
    assert by[("stop", "carf")].run_dir.name == "carf-s0+blocks=2+hidden=48+lr=0.002"
    assert by[("stop", "carf")].cell.train_config("carf", 0)["blocks"] == 2
    # the plain runs keep the fingerprints of a file without any variant
    (tmp_path / "plain").mkdir()
    plain = exp_config.load(write(tmp_path / "plain", TINY.replace('settings = ["stop"]', 'settings = ["stop", "continue"]')))
    fp = {(r.cell.setting, r.method): r.fingerprint() for r in runs(plain)}
    assert by[("continue", "success_only")].fingerprint() == fp[("continue", "success_only")]
    assert by[("continue", "carf")].fingerprint() != fp[("continue", "carf")]
    for bad, needle in (("[train.crf]\nhidden = 8\n", "'crf' is neither a method nor a setting (did you mean 'carf'?)"),
                        ("[train.carf]\nhiden = 8\n", "unknown key 'hiden' in [train].carf"),
                        ("[train.stop]\ncarf = 3\n", "[train].stop.carf must be a table"),
                        ("[train.carf]\nbatch_size = 0\n", "batch_size and steps/epochs must be >= 1")):
        with pytest.raises(CarfError, match=re.escape(needle)):
            exp_config.load(write(tmp_path, TINY.replace("[[task]]", bad + "[[task]]", 1)))


def test_the_calibration_scenes_must_not_be_the_test_scenes(tmp_path):
    text = TINY.replace('settings = ["stop"]', 'settings = ["stop"]\ncalibrate = [2]')
    assert exp_config.load(write(tmp_path, text)).calibration_scenes_seed == 6
    with pytest.raises(CarfError, match="calibration_seed = 5 shares 3 of its 3 scenes with the test scenes"):
        exp_config.load(write(tmp_path, text.replace("eval_seed = 5", "eval_seed = 5\ncalibration_seed = 5")))


def test_a_baseline_from_another_file_replaces_success_only(tmp_path):
    write(tmp_path)
    other = tmp_path / "var.toml"
    var = TINY.replace('methods = ["success_only", "carf"]', 'methods = ["carf"]\nbaseline = "exp.toml"')
    other.write_text(var)
    exp = exp_config.load(other)
    assert exp.baseline_from == (tmp_path / "exp.toml").resolve()
    assert {r.method for r in runs(exp)} == {"carf"}
    from carf_train.experiment.plan import baseline_runs

    base = baseline_runs(exp)
    assert list(base) == [("pick_lift-stop", 0)] and base[("pick_lift-stop", 0)].method == "success_only"
    for text, needle in ((var.replace('["carf"]', '["success_only", "carf"]'), "leave success_only out of methods"),
                         (var.replace('"exp.toml"', '"var.toml"'), "names this file itself"),
                         (var.replace('"exp.toml"', '"nope.toml"'), "no such experiment file"),
                         (var.replace("eval_seed = 5", "eval_seed = 7"), "is evaluated on other scenes")):
        other.write_text(text)
        with pytest.raises(CarfError, match=needle):
            exp_config.load(other)


# ---- issue 23: the committed records, old and new, make a report that tells them apart ---------------------
def test_the_committed_records_make_a_report_that_marks_the_old_ones_stale_and_without_provenance():
    """pick_place.toml shares its cells with table2.toml: the table's re-run (issue 23) replaced its records of
    the methods both files list; carf_chunk (not in the table) keeps its format-1 records, from before."""
    import json

    from carf_train.experiment.report import build

    root = Path(__file__).resolve().parents[1] / "experiments"
    exp = exp_config.load(root / "pick_place.toml")
    files = [root / "results" / "records" / f"pick_place-{s}" / f"{m}-s{seed}.json"
             for s in ("continue", "stop") for m in exp.methods for seed in exp.seeds]
    old = [f for f in files if "provenance" not in json.loads(f.read_text())]
    assert old and {f.name.split("-s")[0] for f in old} == {"carf_chunk"}
    md, numbers = build(exp)
    assert numbers["records"]["total"] == len(files)
    assert numbers["records"]["without_provenance"] == len(old) == numbers["records"]["stale"]
    assert numbers["records"]["current"] == len(files) - len(old)
    assert f"made before records carried provenance (record format 1) | {len(old)} |" in md
    assert "| carf_chunk (extension) | 0.252 (-19.3%) † |" in md  # shown, and marked
    assert "† before issue 23, on the test scenes" in md  # the old calibration: it chose on the test scenes


def test_the_table_config_lists_its_plan_and_an_estimate_without_running_anything():
    from carf_train.config import METHODS

    if "ra_bc" not in METHODS:
        pytest.skip("table2.toml lists ra_bc, which the training side of issue 23 adds")
    res = carf("experiment", "run", Path(__file__).resolve().parents[1] / "experiments" / "table2.toml",
               "--dry-run", "--jobs", "2")
    assert res.returncode == 0, res.stderr
    out = " ".join((res.stdout + res.stderr).split())
    assert "plan: 270 run(s)" in out  # 9 methods x 3 seeds x 10 cells
    # an estimate when something is left to run; with every record finished (as committed since 2026-12-25), none
    assert "estimated from the recorded run times" in out or "270 finished; would prepare 0 dataset(s) and run 0 job(s)" in out
    exp = exp_config.load(Path(__file__).resolve().parents[1] / "experiments" / "table2.toml")
    assert exp.loss("carf_pipeline") == "carf" and "carf" in exp.methods  # beside the faithful carf, same loss


# ---- issue 23: variants beside the tiny experiment's records, provenance, stale records, Ray --------------
def test_a_variant_against_the_tiny_baseline_writes_its_own_record_and_touches_no_other(tiny):
    before = _records(tiny)
    var = tiny.parent / "var.toml"
    var.write_text(TINY.replace('name = "tiny"', 'name = "var"')
                   .replace('methods = ["success_only", "carf"]', 'methods = ["carf"]\nbaseline = "exp.toml"')
                   .replace("[[task]]", "[train.carf]\nlr = 0.002\n[[task]]", 1))
    res = carf("experiment", "run", var)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "success_only from exp.toml: 1 of 1 record(s) current" in " ".join((res.stdout + res.stderr).split())
    after = _records(tiny)
    assert set(after) - set(before) == {"pick_lift-stop/carf-s0+lr=0.002.json"}
    assert all(after[k] == v for k, v in before.items())  # nothing else rewritten
    rec = json.loads(after["pick_lift-stop/carf-s0+lr=0.002.json"][1])
    assert rec["train_config"]["lr"] == 0.002 and rec["variant"] == {"lr": 0.002}
    from carf_train.experiment.report import build

    md, _ = build(exp_config.load(var))
    assert "- pick_lift (stop) carf: lr = 0.002" in md and "| Success-only IL (baseline) |" in md
    assert "success_only's records come from `exp.toml`" in md
    so = json.loads(before["pick_lift-stop/success_only-s0.json"][1])
    assert f"| success_only | {so['successes']} / 3 |" in md


@pytest.mark.parametrize("table,needle", [
    ('[method.carf_pipeline]\nloss = "crf"\n', "loss = 'crf' is not a training method (did you mean 'carf'?)"),
    ('[method.carf]\nloss = "carf"\n', "'carf' is a training method already"),
    ('[method.unused]\nloss = "carf"\n', "[method.unused] is defined but not in [experiment] methods"),
    ('[method.carf_pipeline]\nloss = "carf"\nlabel_args = ["--force"]\n', "method carf_pipeline: --force is set"),
    ('[method.carf_pipeline]\nloss = "carf"\nlabels = []\n', "unknown key 'labels' in [method.carf_pipeline]"),
])
def test_a_method_table_is_checked_key_by_key(tmp_path, table, needle):
    text = (TINY if "unused" in table else TINY.replace('"carf"]', '"carf", "carf_pipeline"]')) + table
    with pytest.raises(CarfError) as e:
        exp_config.load(write(tmp_path, text))
    assert needle in str(e.value)


def test_a_method_with_its_own_label_options_trains_the_carf_loss_on_a_dataset_variant(tiny):
    """[method.<name>]: its own dataset per cell (the same recordings, other `carf label` options), the cell's
    normalisation, the records of the other methods untouched."""
    from carf_data.core.store import Dataset

    before = _records(tiny)
    var = tiny.parent / "pipeline.toml"
    var.write_text(TINY.replace('name = "tiny"', 'name = "pipeline"')
                   .replace('methods = ["success_only", "carf"]', 'methods = ["carf", "carf_pipeline"]\nbaseline = "exp.toml"')
                   + '[method.carf_pipeline]\nloss = "carf"\nlabel_args = ["--kinds", "flip,replay"]\n')
    res = carf("experiment", "run", var)
    assert res.returncode == 0, res.stdout + res.stderr
    after = _records(tiny)
    assert set(after) - set(before) == {"pick_lift-stop/dataset+carf_pipeline.json", "pick_lift-stop/carf_pipeline-s0.json"}
    assert all(after[k] == v for k, v in before.items())  # nothing else rewritten
    rec = json.loads(after["pick_lift-stop/carf_pipeline-s0.json"][1])
    assert rec["method"] == "carf_pipeline" and rec["train_config"]["method"] == "carf"
    assert rec["provenance"]["stage_configs"]["label"]["kinds"] == ["flip", "replay"]
    data = tiny.parent / "results" / "data" / "pick_lift-stop"
    assert Dataset.open(data / "dataset").stage("label")["config"]["kinds"] == ["flip"]  # the cell's own: as it was
    assert (tiny.parent / "results" / "runs" / "pick_lift-stop" / "carf_pipeline-s0" / "norm.safetensors").read_bytes() \
        == (data / "norm.safetensors").read_bytes()
    res = carf("experiment", "run", var)  # current: nothing to do
    assert res.returncode == 0 and "nothing to do" in res.stdout + res.stderr
    res = carf("experiment", "report", var)  # the file's own method is a row of its tables, beside the baseline
    assert res.returncode == 0, res.stderr
    md = (tiny.parent / "results" / "pipeline.md").read_text()
    assert md.count("| carf_pipeline |") >= 2 and f"| {rec['successes']} / 3 |" in md
    # paired against the method whose loss it trains with (carf: the cell's record the tiny file made), scene for scene
    assert "carf_pipeline against carf, whose loss it trains with (paired, 3 pairs on 3 scenes)" in md, md


def test_records_carry_provenance_and_a_changed_dataset_makes_them_stale_until_rerun(tiny):
    from carf_train.experiment.provenance import dataset_digest
    from carf_train.experiment.report import build

    recs = tiny.parent / "results" / "records" / "pick_lift-stop"
    ds = json.loads((recs / "dataset.json").read_text())
    rec = json.loads((recs / "carf-s0.json").read_text())
    prov = rec["provenance"]
    data = tiny.parent / "results" / "data" / "pick_lift-stop"
    assert prov["dataset_digest"] == ds["dataset_digest"] == dataset_digest(data / "dataset", data / "norm.safetensors")
    assert set(prov["versions"]) >= {"carf", "torch", "mujoco", "numpy"} and prov["versions"]["torch"]
    assert len(prov["git_commit"]) == 40 and isinstance(prov["git_dirty"], bool)  # the tests run from a checkout
    assert prov["stage_configs"]["label"]["kinds"] and "config" not in prov["stage_configs"]["score"]
    # the record says it trained on another dataset: stale, reported, kept by `run`, redone by --rerun-stale
    rec["provenance"]["dataset_digest"] = "0000000000000000"
    rec["train_config"]["lr"] = 0.5
    (recs / "carf-s0.json").write_text(json.dumps(rec))
    md, _ = build(exp_config.load(tiny))
    assert "Records: 1 of 2 runs current, 1 stale" in md and "| carf † |" in md
    assert f"trained on dataset 0000000000000000, the cell's is now {ds['dataset_digest']}" in md
    assert "training configuration differs in lr" in md
    res = carf("experiment", "run", tiny)
    said = res.stdout + res.stderr
    assert res.returncode == 0 and "1 of them stale" in said and "nothing to do" in said
    res = carf("experiment", "run", tiny, "--rerun-stale")
    assert res.returncode == 0 and "1 job(s) done" in res.stdout + res.stderr, res.stdout + res.stderr
    again = json.loads((recs / "carf-s0.json").read_text())
    assert again["provenance"]["dataset_digest"] == ds["dataset_digest"] and again["train_config"]["lr"] != 0.5
    assert "Records: 2 of 2 runs current, 0 stale" in build(exp_config.load(tiny))[0]


def test_a_job_returns_its_record_and_only_the_driver_writes_it(tiny):
    from carf_train.experiment.plan import Run
    from carf_train.experiment.runner import job_run

    exp = exp_config.load(tiny)
    run = next(r for r in runs(exp) if r.method == "success_only")
    assert isinstance(run, Run)
    before = run.record.read_bytes()
    rec = job_run(str(tiny), "pick_lift", "stop", "success_only", 0)
    assert run.record.read_bytes() == before  # the job wrote no record
    assert rec["fingerprint"] == run.fingerprint() and rec["outcomes"] == json.loads(before)["outcomes"]


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs carf[ray]")
def test_a_run_as_ray_tasks_on_a_local_ray_gives_the_same_records(tiny):
    recs = tiny.parent / "results" / "records" / "pick_lift-stop"
    want = {n: json.loads((recs / n).read_text())["outcomes"] for n in ("success_only-s0.json", "carf-s0.json")}
    for n in want:
        (recs / n).unlink()
    res = carf("experiment", "run", tiny, "--ray", "local", "--jobs", "2")
    assert res.returncode == 0, res.stdout + res.stderr
    said = " ".join((res.stdout + res.stderr).split())
    assert "as Ray tasks on local" in said and "2 job(s) done" in said
    for n, outcomes in want.items():
        assert json.loads((recs / n).read_text())["outcomes"] == outcomes


def test_a_method_table_with_training_options_is_a_variant_of_its_loss_on_the_cells_dataset(tmp_path):
    """[method.<name>] train = {...} (issue 28: lambda2 per variant): its own options over its loss's, its own
    record, and the cell's dataset (no label / score options: no dataset of its own)."""
    from carf_train.experiment.plan import Cell

    text = TINY.replace('"carf"]', '"carf", "carf_l2_1"]') + '[method.carf_l2_1]\nloss = "carf"\ntrain = { lambda2 = 1.0 }\n'
    exp = exp_config.load(write(tmp_path, text))
    cell = Cell(exp, exp.tasks[0], "stop")
    assert cell.train_for("carf_l2_1") == {**cell.train_for("carf"), "lambda2": 1.0}
    assert not cell.has_variant("carf_l2_1") and cell.dataset_for("carf_l2_1") == cell.dataset
    by = {r.method: r for r in runs(exp)}
    assert by["carf_l2_1"].record.name == "carf_l2_1-s0+lambda2=1.0.json" and by["carf"].record.name == "carf-s0.json"
    assert by["carf_l2_1"].cell.train_config("carf_l2_1", 0)["lambda2"] == 1.0
    assert by["carf_l2_1"].fingerprint() != by["carf"].fingerprint()
    for bad, needle in (("train = { lamda2 = 1.0 }", "unknown key 'lamda2' in [method.carf_l2_1] train"),
                        ("train = { lambda2 = 1.0, stop = { lr = 1.0 } }", "train must be a table of training options"),
                        ("train = { batch_size = 0 }", "batch_size and steps/epochs must be >= 1")):
        with pytest.raises(CarfError, match=re.escape(needle)):
            exp_config.load(write(tmp_path, text.replace("train = { lambda2 = 1.0 }", bad)))


def test_a_task_names_the_failure_kinds_it_records_and_a_file_without_them_keeps_its_fingerprints(tmp_path):
    """``failures = [...]`` (issue 28: keypoint perturbations): checked against the task's expert, part of the
    recordings' fingerprint only when given."""
    from carf_train.experiment.plan import Cell

    plain = exp_config.load(write(tmp_path, TINY))
    (tmp_path / "kp").mkdir()
    kp = exp_config.load(write(tmp_path / "kp", TINY.replace('name = "pick_lift"',
                                                             'name = "pick_lift"\nfailures = ["translation", "close_early"]')))
    assert kp.tasks[0].failures == ("translation", "close_early") and plain.tasks[0].failures == ()
    assert Cell(kp, kp.tasks[0], "stop").data_fingerprint() != Cell(plain, plain.tasks[0], "stop").data_fingerprint()
    with pytest.raises(CarfError, match=re.escape("failures: 'open_early' is not a failure kind of pick_lift")):
        exp_config.load(write(tmp_path, TINY.replace('name = "pick_lift"', 'name = "pick_lift"\nfailures = ["open_early"]')))


def test_a_tasks_translation_range_reaches_the_recorder_and_is_part_of_the_recordings_fingerprint(tmp_path,
                                                                                                 monkeypatch):
    """``translation_range = [MIN, MAX]`` (issue 28 item 2: a magnitude sweep down to near misses): checked, part
    of the recordings' fingerprint only when given, and the recorder's FailureConfig carries it."""
    from carf_train.experiment import prepare
    from carf_train.experiment.plan import Cell
    from carf_train.sim import recorder

    plain = exp_config.load(write(tmp_path, TINY))
    (tmp_path / "near").mkdir()
    near = exp_config.load(write(tmp_path / "near", TINY.replace(
        'name = "pick_lift"', 'name = "pick_lift"\nfailures = ["translation"]\ntranslation_range = [0.005, 0.01]')))
    assert near.tasks[0].translation_range == (0.005, 0.01) and plain.tasks[0].translation_range is None
    wide = exp_config.load(write(tmp_path / "near", TINY.replace(
        'name = "pick_lift"', 'name = "pick_lift"\nfailures = ["translation"]\ntranslation_range = [0.02, 0.03]')))
    fps = {Cell(e, e.tasks[0], "stop").data_fingerprint() for e in (plain, near, wide)}
    assert len(fps) == 3
    for bad in ("[0.01]", "[0.02, 0.01]", "[-0.01, 0.01]", "[0.01, 1.5]", '["a", "b"]'):
        with pytest.raises(CarfError, match="translation_range"):
            exp_config.load(write(tmp_path, TINY.replace('name = "pick_lift"',
                                                         f'name = "pick_lift"\ntranslation_range = {bad}')))
    seen = {}

    def fake_record(task, n, n_failed, out, cfg, n_natural=0):  # the recorder's own test is tests/test_sim.py
        seen["failure"] = cfg.failure
        raise RuntimeError("stop here")

    monkeypatch.setattr(recorder, "record", fake_record)
    with pytest.raises(RuntimeError, match="stop here"):
        prepare.record_cell(Cell(near, near.tasks[0], "stop"))
    assert (seen["failure"].translation_min, seen["failure"].translation_max) == (0.005, 0.01)
    assert seen["failure"].mode == "stop"


def test_a_task_with_images_is_a_camera_cell_and_a_file_without_them_keeps_its_fingerprints(tmp_path):
    from carf_train.experiment.plan import Cell

    plain = exp_config.load(write(tmp_path, TINY))
    (tmp_path / "cam").mkdir()
    cam = exp_config.load(write(tmp_path / "cam", TINY.replace('settings = ["stop"]', 'settings = ["stop"]\nimages = true\nimage_size = 16')
                                .replace("batch_size = 32", 'batch_size = 32\ncameras = ["front"]')))
    assert cam.tasks[0].images and cam.tasks[0].image_size == 16 and not plain.tasks[0].images
    assert Cell(cam, cam.tasks[0], "stop").data_fingerprint() != Cell(plain, plain.tasks[0], "stop").data_fingerprint()
    assert Cell(cam, cam.tasks[0], "stop").train_config("carf", 0)["cameras"] == ["front"]
    for bad, needle in (("image_size = 16", "image_size needs images = true"),
                        ("images = true\nimage_size = 4", "image_size = 4 must be 8..512 px")):
        with pytest.raises(CarfError, match=re.escape(needle)):
            exp_config.load(write(tmp_path, TINY.replace('settings = ["stop"]', f'settings = ["stop"]\n{bad}')))


def test_a_task_names_the_cameras_it_records(tmp_path, monkeypatch):
    """``cameras = [...]`` with images (issue 29 item 4: the wrist camera beside the front one): checked, part
    of the recordings' fingerprint only when given, and the recorder's RecordConfig carries it."""
    from carf_train.experiment import prepare
    from carf_train.experiment.plan import Cell
    from carf_train.sim import recorder

    def load(dirname, extra):
        (tmp_path / dirname).mkdir(exist_ok=True)
        return exp_config.load(write(tmp_path / dirname, TINY.replace(
            'settings = ["stop"]', f'settings = ["stop"]\nimages = true\nimage_size = 16{extra}')))

    front, both = load("front", ""), load("both", '\ncameras = ["front", "wrist"]')
    assert front.tasks[0].cameras == () and both.tasks[0].cameras == ("front", "wrist")
    assert Cell(front, front.tasks[0], "stop").data_fingerprint() != Cell(both, both.tasks[0], "stop").data_fingerprint()
    for bad, needle in (('cameras = ["front"]', "cameras needs images = true"),
                        ('images = true\ncameras = ["front", "front"]', "must be distinct camera names")):
        with pytest.raises(CarfError, match=re.escape(needle)):
            exp_config.load(write(tmp_path, TINY.replace('settings = ["stop"]', f'settings = ["stop"]\n{bad}')))
    seen = {}

    def fake_record(task, n, n_failed, out, cfg, n_natural=0):  # the recorder's own test is tests/test_sim.py
        seen["cameras"] = cfg.cameras
        raise RuntimeError("stop here")

    monkeypatch.setattr(recorder, "record", fake_record)
    for exp, want in ((both, ("front", "wrist")), (front, recorder.RecordConfig.cameras)):
        with pytest.raises(RuntimeError, match="stop here"):
            prepare.record_cell(Cell(exp, exp.tasks[0], "stop"))
        assert seen["cameras"] == want


@pytest.mark.slow
def test_a_camera_experiment_records_the_camera_trains_on_it_and_evaluates_from_rendered_frames(tmp_path):
    """issue 29 item 4's machinery: images recorded at the task's size, a camera policy per method, `carf eval`
    rendering the camera in closed loop (about a minute on an idle core)."""
    text = (TINY.replace('settings = ["stop"]', 'settings = ["stop"]\nimages = true\nimage_size = 16')
            .replace("batch_size = 32", 'batch_size = 8\ncameras = ["front"]').replace("steps = 8", "steps = 4")
            .replace("scenes = 3", "scenes = 2").replace("train = { batch_size = 16 }\n", ""))
    r = carf("experiment", "run", write(tmp_path, text))
    assert r.returncode == 0, r.stdout + r.stderr
    assert '[cameras]\nfront = ' in (tmp_path / "results" / "data" / "pick_lift-stop" / "recordings" / "mapping.toml").read_text()
    for method in ("success_only", "carf"):
        rec = json.loads((tmp_path / "results" / "records" / "pick_lift-stop" / f"{method}-s0.json").read_text())
        assert rec["train_config"]["cameras"] == ["front"] and rec["train_config"]["image_size"] == 16
        ev = json.loads((tmp_path / "results" / "runs" / "pick_lift-stop" / f"{method}-s0" / "eval.json").read_text())
        assert ev["episodes"] == 2 and ev["timing"]["render_s"] > 0


def test_provenance_dirty_means_code_not_the_experiments_own_records(tmp_path):
    """A run records the tree as dirty when tracked code differs from the commit, not when only records or
    reports under an experiment's results folder do (each run of a table rewrites them)."""
    import subprocess

    from carf_train.experiment.provenance import checkout_state

    def git(*a):
        subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "x.py").write_text("a = 1\n")
    rec = tmp_path / "experiments" / "results" / "records" / "cell"
    rec.mkdir(parents=True)
    (rec / "m-s0.json").write_text("{}")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    assert checkout_state(tmp_path / "src")["git_dirty"] is False
    (rec / "m-s0.json").write_text('{"success_rate": 0.5}')
    assert checkout_state(tmp_path / "src")["git_dirty"] is False
    (tmp_path / "src" / "x.py").write_text("a = 2\n")
    state = checkout_state(tmp_path / "src")
    assert state["git_dirty"] is True and state["git_changed"] == ["src/x.py"]

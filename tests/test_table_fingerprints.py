"""experiments/table2.toml keeps its records current across issue 27's new defaults: every cell's and run's
fingerprint is the one main computed before `carf label` / `carf score` changed their defaults
(tests/table2_fingerprints.json, written from main's code at 52f2bd4), and a faithful cell's dataset is
labelled and scored with the paper's setup exactly as before (the label and score stage configurations
that provenance compares, and the label stage's fingerprint, on the bundled sample's real MCAPs)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from carf_data.label import synthetic_kinds as SK
from carf_data.label.config import LabelConfig
from carf_train.experiment import config, plan, prepare, provenance

ROOT = Path(__file__).resolve().parents[1]
MAIN = json.loads((Path(__file__).with_name("table2_fingerprints.json")).read_text())


def _exp(results: Path | None = None):
    exp = config.load(ROOT / "experiments" / "table2.toml")
    return exp if results is None else replace(exp, results=results)


def test_every_cell_run_and_variant_fingerprint_is_mains():
    exp = _exp()
    cells = {c.key: {"data_fingerprint": c.data_fingerprint(), "fingerprint": c.fingerprint()} for c in plan.cells(exp)}
    runs = {f"{r.cell.key}/{r.name}": r.fingerprint() for r in plan.runs(exp)}
    variants = {v.key: v.fingerprint() for v in plan.variants(exp)}
    assert cells == MAIN["cells"]
    assert runs == MAIN["runs"] and len(runs) == 270
    assert variants == MAIN["variants"]


def test_the_paper_setup_is_pinned_where_a_task_or_method_gives_none():
    """The paper's flips without object state, and object_offset's shift as the table's carf_pipeline records
    were made with it (1-3 spreads, not carf label's default now), unless the options say otherwise."""
    assert SK.LEGACY_OBJECT_SHIFT != LabelConfig.object_shift
    shift = ["--object-shift", "1.0,3.0"]
    assert prepare.paper_setup([], []) == (["--kinds", "flip", *shift], ["--no-object-state"])
    assert prepare.paper_setup(["--object-shift", "0.5,1"], [])[0] == ["--object-shift", "0.5,1", "--kinds", "flip"]
    exp = _exp()
    for cell in plan.cells(exp):
        assert cell.task.label_args == () and cell.task.score_args == ()  # so the pin is what keeps them faithful
        label, score = prepare.paper_setup(*cell.dataset_args("carf_pipeline"))  # its own kinds and state
        assert (label, score) == (["--kinds", "flip,object_offset", *shift], ["--object-state"])


@pytest.mark.slow
def test_a_faithful_cells_dataset_is_labelled_and_scored_as_on_main(tmp_path):
    """build_dataset (the experiment's `carf ingest` / `carf label` / `carf score` subprocesses) on the sample's
    recordings, whose mapping names the block: the recorded stage configurations equal main's (flips only, no
    object state), and so does the label stage's fingerprint (part of the dataset digest records compare)."""
    exp = _exp(tmp_path / "results")
    cell = next(c for c in plan.cells(exp) if c.key == "pick_lift-continue")
    cell.recordings.mkdir(parents=True)
    (cell.recordings / "mapping.toml").write_bytes((ROOT / "samples" / "mapping.toml").read_bytes())
    files = sorted(str(p) for p in (ROOT / "samples").rglob("*.mcap"))
    prepare.build_dataset(cell, files, cell.dataset, cell.data_dir / "logs")
    want = MAIN["sample_dataset"][cell.key]
    got = json.loads(json.dumps(provenance.stage_configs(cell.dataset), default=str))
    # object_shift is recorded since it became a knob; with flips only it changes nothing (nor the fingerprint)
    assert got["label"].pop("object_shift") == list(SK.LEGACY_OBJECT_SHIFT)
    assert got["label"] == want["stage_configs"]["label"] and got["label"]["kinds"] == ["flip"]
    assert got["score"] == want["stage_configs"]["score"] and got["score"]["object_state"] is False
    manifest = json.loads((cell.dataset / "carf.json").read_text())
    assert manifest["stages"]["label"]["fingerprint"] == want["label_fingerprint"]

"""Success labels that exist under other names: a metadata record `outcome` holding {"result": ...}, value
lists, and "every episode of this source succeeded" (raw simulator demos), on real files (mcap's JSON
writer, h5py)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from layout_fixtures import MAPPING_FIELDS, write_layout_mcap
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest

CLOCK = '[clock]\ntopic = "/arm/command"\n'


def _mapping(labels: str) -> str:
    return CLOCK + MAPPING_FIELDS + "\n[labels]\n" + labels


def _outcomes(tmp_path, values: dict[str, str]):
    rec = tmp_path / "rec"
    for name, outcome in values.items():
        write_layout_mcap(rec / f"{name}.mcap", outcome=outcome, duration_s=1.0)
    return rec


def _success(ds_path) -> dict[str, bool | None]:
    ep = Dataset.open(ds_path).read(S.EPISODES).sort(S.EPISODE_ID)
    return dict(zip(ep[S.EPISODE_ID].to_list(), ep[S.SUCCESS].to_list(), strict=True))


def test_a_missing_label_says_which_records_and_keys_were_found(tmp_path):
    rec = _outcomes(tmp_path, {"a": "success", "b": "failure"})
    (tmp_path / "m.toml").write_text(_mapping('success = ["metadata"]\n'))
    res = CliRunner().invoke(app, ["ingest", str(rec), "--out", str(tmp_path / "ds"), "--mapping",
                                   str(tmp_path / "m.toml")])
    assert res.exit_code == 0, res.output
    line = next(ln for ln in res.stderr.splitlines() if "no success label" in ln)
    assert "no metadata record 'carf'" in line and "'outcome' (result='success', operator='lab')" in line
    assert "[labels] metadata_name" in line
    # The record named, the key still the default: the hint names the keys the record has.
    report = ingest([rec], tmp_path / "ds2", loads_mapping(_mapping('success = ["metadata"]\nmetadata_name = "outcome"\n')))
    assert report.unlabeled == ["a", "b"]
    assert "record 'outcome' has no key 'success' (result='success', operator='lab')" in report.unlabeled_hint
    assert "metadata_key" in report.unlabeled_hint


def test_metadata_key_and_value_lists_reach_the_label(tmp_path):
    rec = _outcomes(tmp_path, {"a": "success", "b": "failure"})
    m = loads_mapping(_mapping('success = ["metadata"]\nmetadata_name = "outcome"\nmetadata_key = "result"\n'))
    assert ingest([rec], tmp_path / "ds", m).unlabeled == []
    assert _success(tmp_path / "ds") == {"a": True, "b": False}  # "success" / "failure" are understood words

    rec = _outcomes(tmp_path / "2", {"a": "OK", "b": "dropped", "c": "ok"})
    base = 'success = ["metadata"]\nmetadata_name = "outcome"\nmetadata_key = "result"\n'
    ingest([rec], tmp_path / "ds2", loads_mapping(_mapping(base + 'success_values = ["ok"]\n')))
    assert _success(tmp_path / "ds2") == {"a": True, "b": False, "c": True}  # only success_values: others failed
    report = ingest([rec], tmp_path / "ds3", loads_mapping(_mapping(
        base + 'success_values = ["ok"]\nfailure_values = ["crashed"]\n')))
    assert len(report.bad) == 1 and "result = 'dropped' is in neither [labels] success_values" in report.bad[0][1]


def test_every_episode_succeeded_without_a_regex(tmp_path):
    # Raw robosuite demos: no masks, no metadata; the simulator only saved the successful ones.
    with h5py.File(tmp_path / "demo.hdf5", "w") as f:
        for i in range(3):
            f.create_dataset(f"data/demo_{i}/states", data=np.random.default_rng(i).normal(size=(8, 5)))
            f.create_dataset(f"data/demo_{i}/actions", data=np.ones((8, 7)))
    m = loads_mapping('[fields]\nstate = "states"\naction = "actions"\ngripper = "actions[-1]"\n'
                      '[gripper]\nopen = -1.0\nclosed = 1.0\n[labels]\nall = "success"\n')
    report = ingest([tmp_path / "demo.hdf5"], tmp_path / "ds", m)
    assert report.unlabeled == [] and report.bad == []
    assert set(_success(tmp_path / "ds").values()) == {True}
    assert Dataset.open(tmp_path / "ds").manifest["sources"][str(tmp_path / "demo.hdf5")]["label_sources"] == ["all"]


@pytest.mark.parametrize(("labels", "message"), [
    ('all = "yes"\n', "[labels] all must be one of success, failure"),
    ('all = "success"\nsuccess = ["path"]\n', "sets both `all` and `success`"),
    ('success_values = ["ok"]\nfailure_values = ["OK"]\n', "ok is in both success_values and failure_values"),
    ("success_values = [true]\n", "success_values must be a list of strings"),
    ('metadata_kye = "result"\n', "did you mean `metadata_key`?"),
])
def test_label_settings_are_checked(labels, message):
    with pytest.raises(CarfError, match=None) as e:
        loads_mapping(_mapping(labels))
    assert message in str(e.value)

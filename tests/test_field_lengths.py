"""A mapped array whose length varies across files (a velocity that is empty in some recordings): the
files on the wrong side are rejected with the field and the files named, whatever order they come in.
Files written with mcap's JSON writer and h5py."""

from __future__ import annotations

import h5py
import numpy as np
from layout_fixtures import MAPPING_FIELDS, write_layout_mcap

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest

MAPPING = loads_mapping('[clock]\ntopic = "/arm/command"\n' + MAPPING_FIELDS)


def test_files_with_an_empty_array_are_the_ones_rejected(tmp_path):
    # Sorted order puts the two empty ones first: they used to fix the dataset at 6 state dimensions and
    # the correct files (12) were rejected with a message naming no field.
    rec = tmp_path / "rec"
    for name, vel in (("a", 0), ("b", 0), ("c", 6), ("d", 6)):
        write_layout_mcap(rec / f"{name}.mcap", velocity=vel, duration_s=1.0)
    report = ingest([rec], tmp_path / "ds", MAPPING)
    assert sorted(p.rsplit("/", 1)[-1] for p, _ in report.bad) == ["a.mcap", "b.mcap"]
    cause = report.bad[0][1]
    assert "field '/arm/state.velocity' (state) is empty in this file" in cause and "a.mcap" in cause
    st = Dataset.open(tmp_path / "ds").read(S.STEPS)
    assert st[S.EPISODE_ID].unique().sort().to_list() == ["c", "d"]
    assert set(st[S.STATE].list.len().to_list()) == {12}


def test_a_length_that_differs_names_the_field_and_the_files_on_each_side(tmp_path):
    rec = tmp_path / "rec"
    for name, vel in (("a", 6), ("b", 6), ("c", 3)):
        write_layout_mcap(rec / f"{name}.mcap", velocity=vel, duration_s=1.0)
    report = ingest([rec], tmp_path / "ds", MAPPING)
    assert len(report.bad) == 1
    path, cause = report.bad[0]
    assert path.endswith("c.mcap")
    assert "state/action have 9/7 dimensions but the dataset has 12/7" in cause
    assert "field '/arm/state.velocity' has 3 values here and 6 in " in cause
    assert str(rec / "a.mcap") in cause and str(rec / "b.mcap") in cause
    # Re-ingesting only the odd file into the same dataset names the files already in it.
    report = ingest([rec / "c.mcap"], tmp_path / "ds", MAPPING)
    assert "has 3 values here and 6 in " in report.bad[0][1] and str(rec / "a.mcap") in report.bad[0][1]


def test_hdf5_demos_of_one_file_name_the_field_whose_length_differs(tmp_path):
    with h5py.File(tmp_path / "demo.hdf5", "w") as f:
        for i, d in enumerate((4, 4, 2)):
            f.create_dataset(f"data/demo_{i}/obs/joint_pos", data=np.zeros((6, 3)))
            f.create_dataset(f"data/demo_{i}/obs/joint_vel", data=np.zeros((6, d)))
            f.create_dataset(f"data/demo_{i}/actions", data=np.zeros((6, 7)))
    m = loads_mapping('[fields]\nstate = ["obs/joint_pos", "obs/joint_vel"]\naction = "actions"\n[labels]\nall = "success"\n')
    report = ingest([tmp_path / "demo.hdf5"], tmp_path / "ds", m)
    assert len(report.bad) == 1
    assert "state/action have 5/7 dimensions, other episodes of the file 7/7: field 'obs/joint_vel' has 2 values " \
           "here and 4 in them" in report.bad[0][1]

"""State fields named by role in the mapping (`[fields] proprio`, `[fields] objects`) and where they sit
in `steps.state` (carf_data.core.state_layout; issues 27 and 29)."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from carf_data.core import schema as S  # noqa: E402
from carf_data.core.errors import CarfError  # noqa: E402
from carf_data.core.state_layout import object_starts, role_columns, state_layout  # noqa: E402
from carf_data.core.store import Dataset  # noqa: E402
from carf_data.ingest.mapping import load_mapping, loads_mapping  # noqa: E402
from carf_data.ingest.stage import ingest  # noqa: E402

BASE = """
[clock]
topic = "/carf/state"
[fields]
action = "/carf/action.data"
"""


def test_roles_name_state_fields_verbatim_and_a_stray_one_is_one_clear_error():
    m = loads_mapping(BASE + 'state = ["/s.data[0:4]", "/s.data[4:]"]\nproprio = "/s.data[0:4]"\nobjects = ["/s.data[4:]"]\n')
    assert m.fields.proprio == ("/s.data[0:4]",) and m.fields.objects == ("/s.data[4:]",)
    with pytest.raises(CarfError, match=r"proprio names '/s.data\[0:3\]', which is not one of the state fields") as e:
        loads_mapping(BASE + 'state = ["/s.data[0:4]", "/s.data[4:]"]\nproprio = "/s.data[0:3]"\n', "rig.toml")
    assert "split `state`" in str(e.value) and "rig.toml" in str(e.value)


def test_a_mapping_without_roles_keeps_its_fingerprint():
    """The roles are recorded only when given: every dataset ingested before they existed stays current."""
    m = loads_mapping(BASE + 'state = "/carf/state.data"\n')
    assert "proprio" not in m.to_config()["fields"] and "objects" not in m.to_config()["fields"]
    with_roles = loads_mapping(BASE + 'state = "/carf/state.data"\nproprio = "/carf/state.data"\n')
    assert with_roles.fingerprint() != m.fingerprint()


def test_the_layout_of_a_recorded_task_places_proprio_and_objects(tmp_path):
    """`carf sim record` maps the state part by part: the same state vector, with its parts named."""
    from carf_train.sim import make_task
    from carf_train.sim.recorder import RecordConfig, record, run_episode

    cfg = RecordConfig(images=False)
    record("pick_place", 1, 0, tmp_path / "rec", cfg)
    ingest([tmp_path / "rec"], tmp_path / "ds", load_mapping(tmp_path / "rec" / "mapping.toml"))
    ds = Dataset(tmp_path / "ds")
    task = make_task("pick_place")
    layout = state_layout(ds.manifest)
    assert list(layout.values())[0] == (0, 4) and max(b for _, b in layout.values()) == task.state_dim
    np.testing.assert_array_equal(role_columns(ds.manifest, "proprio"), np.arange(4))
    assert object_starts(ds.manifest) == (4, 11, 18)  # the red block and two distractors, x first
    steps = ds.read(S.STEPS).sort(S.STEP)
    sim = run_episode(task, "pick_place", 0, None, cfg)
    np.testing.assert_array_equal(np.stack(steps[S.STATE].to_numpy()), sim.states)  # the same state as before


def test_label_takes_the_objects_from_the_mapping(tmp_path):
    """`carf label --kinds flip,object_offset` needs no --objects when the mapping names the objects."""
    from carf_data.label.stage import LabelConfig, label_dataset
    from carf_train.sim.recorder import RecordConfig, record

    record("pick_lift", 2, 1, tmp_path / "rec", RecordConfig(images=False, failure_kinds=("slip",)))
    ingest([tmp_path / "rec"], tmp_path / "ds", load_mapping(tmp_path / "rec" / "mapping.toml"))
    ds = Dataset(tmp_path / "ds")
    label_dataset(ds, LabelConfig(kinds=("flip", "object_offset"), variants=1))
    assert list(ds.stage("label")["config"]["objects"]) == [4]
    syn = ds.read(S.SYNTHETIC)
    assert syn.filter(syn[S.VARIANT_ID].str.contains("object_offset")).height > 0
    with pytest.raises(CarfError, match=r"\[fields\] objects"):
        LabelConfig(kinds=("flip", "object_offset")).validate()  # neither the mapping nor --objects

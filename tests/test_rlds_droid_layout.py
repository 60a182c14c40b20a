"""DROID's layout (issue 25 item 1: the RLDS dataset that keeps its failed episodes): a builder folder with the
feature names, dtypes and shapes of the DROID release's features.json (tests/layout_fixtures.py:
write_droid_layout). The unedited draft maps what a DROID user would map (joint and cartesian state, the 7-d
action, the gripper position, the two cameras, the instruction as the task, success from the episode's path)
and ingest + label with it gives every episode's outcome, task, frames and number of subtasks."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

pytest.importorskip("crc32c", reason="the formats extra (pip install -e '.[formats]')")

from layout_fixtures import DROID_IMAGE, hand_subtasks, hand_success, write_droid_layout
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import load_mapping

EPISODES = 12
runner = CliRunner()


def _episode(episode_id: str) -> int:
    """The layout's episode number of an ingested id (RLDS ids hash episode_metadata/file_path)."""
    for ep in range(EPISODES):
        where = (f"gs://xembodiment_data/r2d2/r2d2-data-full/LAB/{'success' if hand_success(ep) else 'failure'}/"
                 f"2023-07-0{ep % 9 + 1}/ep_{ep:03d}/trajectory.h5")
        if episode_id.endswith(hashlib.sha256(f"file_path:{where}".encode()).hexdigest()[:12]):
            return ep
    raise AssertionError(episode_id)


def test_the_unedited_draft_of_a_droid_layout_ingests_and_labels_it(tmp_path):
    src = write_droid_layout(tmp_path / "droid" / "1.0.0", EPISODES)
    draft = tmp_path / "droid.toml"
    res = runner.invoke(app, ["inspect", str(src), "--draft-mapping", str(draft)])
    assert res.exit_code == 0, res.output
    m = load_mapping(draft)
    assert m.fields.state == ("steps/observation/cartesian_position", "steps/observation/joint_position")
    assert m.fields.action == ("steps/action",) and m.fields.gripper == "steps/observation/gripper_position[0]"
    assert (m.gripper.open, m.gripper.closed) == (0.0, 1.0)  # DROID: 0 open .. 1 closed, following action[6]
    assert set(m.cameras) == {"exterior_1_left", "wrist_left"}
    assert m.labels.success[0] == "path"  # .../success/... or .../failure/... in episode_metadata/file_path
    assert "language_embedding" not in draft.read_text().split("[fields]")[1].split("[gripper]")[0].replace("#", "")

    res = runner.invoke(app, ["ingest", str(src), "--mapping", str(draft), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["label", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES)
    index = [_episode(e) for e in ep[S.EPISODE_ID].to_list()]
    assert sorted(index) == list(range(EPISODES))
    assert ep[S.SUCCESS].to_list() == [hand_success(i) for i in index]
    assert set(ep[S.TASK].to_list()) == {"put the marker in the cup"}
    k = np.asarray(ep[S.NUM_SUBTASKS].to_list())
    assert (k == np.asarray([hand_subtasks(i) for i in index])).sum() >= EPISODES - 1, k
    frames = ds.read(S.frames_table("exterior_1_left"))
    assert len(frames) == int(ep[S.NUM_STEPS].sum())
    import io

    from PIL import Image

    assert Image.open(io.BytesIO(frames[S.IMAGE][0])).size == (DROID_IMAGE[1], DROID_IMAGE[0])

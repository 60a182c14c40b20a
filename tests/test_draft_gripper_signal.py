"""The draft mapping finds the gripper from its signal, not only its name (issue 25, item 6): on the held-out-style
hand layout (a jaw opening in mm, ``/hand/status.opening_mm``, switched by ``/teleop/cmd.grip``; written with
mcap_ros2's writer, tests/layout_fixtures.py) the unedited draft labels K right in at least 22 of 24 episodes,
through `carf inspect --draft-mapping`, `carf ingest` and `carf label`. A two-level signal that follows no action
dimension, and a constant one, are not proposed; a field named like an outcome never is.

The same layout in the formats without timestamps (one step per control period), the opening under a name no
gripper pattern matches: an HDF5 key ``obs/hand_opening_mm``, a Zarr ``data/state`` column, an RLDS scalar
``steps/observation/hand_opening_mm``, a LeRobot v2.1 ``observation.state`` element named ``hand_opening_mm``; each
unedited draft finds it and labels K right in at least 22 of 24 episodes, and none takes it when it follows no
command."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from layout_fixtures import (
    hand_steps,
    hand_subtasks,
    hand_success,
    write_hand_hdf5,
    write_hand_mcap,
    write_hand_rlds,
    write_hand_zarr,
)
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.draft import draft_mapping
from carf_data.ingest.gripper_signal import follows, two_levels
from carf_data.ingest.mapping import load_mapping, loads_mapping
from carf_data.ingest.sources import inspect_paths

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
EPISODES = 24


def _write(root, n: int, **kw) -> list:
    return [write_hand_mcap(root / ("failure" if ep % 6 == 5 else "success") / f"ep_{ep:02d}.mcap", ep, **kw)
            for ep in range(n)]


def _draft(files) -> str:
    found = inspect_paths(files)
    return draft_mapping(found["files"], found["varying"])


def _line(text: str, start: str) -> str | None:
    return next((x for x in text.splitlines() if x.startswith(start)), None)


def test_the_unedited_draft_finds_the_jaw_from_its_signal_and_labels_k_right(tmp_path):
    rec = tmp_path / "rec"
    files = _write(rec, EPISODES)
    draft = tmp_path / "hand.toml"
    res = runner.invoke(app, ["inspect", *map(str, files), "--draft-mapping", str(draft)])
    assert res.exit_code == 0, res.output
    text = draft.read_text()
    line = _line(text, "gripper =")
    assert line is not None and line.startswith('gripper = "/hand/status.opening_mm"'), text
    # The line names its evidence: the two levels, the transitions per episode, the command it follows and the lag.
    assert re.search(r"two levels, about 80 and \d+(\.\d+)?", line), line
    assert re.search(r"\d+(\.\d+)? transitions per episode", line), line
    assert re.search(r"follows /teleop/cmd\.grip \d+ steps? \([\d.]+ s\) later", line), line
    assert line in (ROOT / "docs" / "mapping.md").read_text()  # the docs show the line as the draft writes it
    m = load_mapping(draft)
    assert m.fields.gripper == "/hand/status.opening_mm"
    assert (m.gripper.open, m.gripper.closed) == (pytest.approx(80.0, abs=1.0), pytest.approx(0.0, abs=4.0))
    assert m.fields.action[-1] == "/teleop/cmd.grip" and m.gripper.action_index == -1
    # The hand's own grasp flag follows the command too, but is named like an outcome: never state, action or gripper.
    mapped = [*m.fields.state, *m.fields.action, m.fields.gripper]
    assert not [p for p in mapped if "grasp_success" in p or "force_limit" in p], mapped

    res = runner.invoke(app, ["ingest", str(rec), "--mapping", str(draft), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["label", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES).sort(S.EPISODE_ID)
    assert len(ep) == EPISODES
    k = np.asarray(ep[S.NUM_SUBTASKS].to_list())
    index = [int(re.search(r"ep_(\d+)", e).group(1)) for e in ep[S.EPISODE_ID].to_list()]
    truth = np.asarray([hand_subtasks(i) for i in index])
    right = int((k == truth).sum())
    print(f"\nunedited draft on the hand layout: K right in {right} of {EPISODES} episodes")
    assert right >= 22, list(zip(truth.tolist(), k.tolist(), strict=True))
    assert ep[S.SUCCESS].to_list() == [i % 6 != 5 for i in index]  # from the folders, as the draft says


def test_a_two_level_signal_that_follows_no_command_is_not_proposed(tmp_path):
    text = _draft(_write(tmp_path / "rec", 8, follows=False))
    line = _line(text, "gripper =")
    assert line is None or "CHECK" in line, line
    # The draft says what it saw, so a person can map it by hand.
    assert re.search(r"# /hand/status\.opening_mm switches between two levels .* but follows no action dimension",
                     text), text
    assert loads_mapping(text).fields.gripper is None


def test_a_constant_field_is_not_proposed(tmp_path):
    text = _draft(_write(tmp_path / "rec", 6, constant=True))
    assert _line(text, "gripper =") is None
    assert "opening_mm switches" not in text
    assert "# gripper: none found" in text


def test_a_name_still_counts_when_the_signal_agrees():
    """Names and signal combine: the layout of tests/test_inspect.py (a gripper named width_mm) keeps its gripper,
    now with the signal's evidence on its line."""
    import tempfile

    from layout_fixtures import write_layout_mcap

    with tempfile.TemporaryDirectory() as d:
        files = [write_layout_mcap(Path(d) / f"ep_{i}.mcap", ep=i, state_hz=40.0, action_hz=20.0, gripper_hz=12.5)
                 for i in range(4)]
        line = _line(_draft(files), "gripper =")
    assert line.startswith('gripper = "/gripper/width.width_mm"  # named like a gripper; two levels'), line
    assert "follows /arm/command.gripper" in line


def test_two_levels_and_follows_on_plain_arrays():
    """The signal tests themselves: a square wave with a ramp is two-level, a sine and a ramp are not; a lagged copy
    of a command follows it with that lag, an unrelated square wave does not."""
    t = np.arange(0, 8, 0.1)
    cmd = ((t > 2) & (t < 5)).astype(float)
    jaw = 80 - 50 * np.clip(np.interp(t - 0.3, t, cmd), 0, 1)
    ns = (t * 1e9).astype(np.int64)
    assert two_levels([jaw]) is not None
    assert two_levels([np.sin(t)]) is None and two_levels([t]) is None and two_levels([np.full(len(t), 3.0)]) is None
    f = follows([(ns, jaw)], [(ns, cmd)])
    assert f is not None and f.kappa < -0.8 and 0.2 <= f.lag_s <= 0.45
    other = ((t > 0.5) & (t < 1.5) | (t > 6.5)).astype(float)
    assert follows([(ns, jaw)], [(ns, other)]) is None


def write_hand_lerobot(root: Path, episodes: int, *, follows: bool = True) -> Path:
    """The hand layout as a LeRobot v2.1 folder at 30 fps (tests/test_lerobot_v21_ingest.py's writer): the opening is
    the last element of observation.state, named hand_opening_mm in info.json; next.success marks the outcome."""
    from test_lerobot_v21_ingest import write_v21

    eps = []
    for ep in range(episodes):
        v = hand_steps(ep, 30.0, follows=follows)
        eps.append((np.hstack([v["joint_pos"], v["opening_mm"][:, None]]), v["action"], hand_success(ep)))
    write_v21(root, episodes=eps, fps=30, names={"observation.state": [f"joint{i}" for i in range(6)] + ["hand_opening_mm"],
                                                 "action": [f"joint{i}_vel" for i in range(6)] + ["close"]})
    return root


def _episode_number(fmt: str, episode_id: str) -> int:
    """The hand layout's episode number of an ingested episode id (RLDS ids hash episode_metadata/file_path)."""
    if fmt == "rlds":
        import hashlib

        return next(i for i in range(EPISODES) if episode_id.endswith(hashlib.sha256(
            f"file_path:/data/hand/{'success' if hand_success(i) else 'failure'}/ep_{i:02d}/trajectory.h5".encode()
        ).hexdigest()[:12]))
    return int(re.search(r"(?:demo_|episode_)0*(\d+)$", episode_id).group(1))


# format: (write it under a folder and return the path `carf inspect` takes, the gripper's field, the command's).
STEP_FORMATS = {
    "hdf5": (lambda d, n, **kw: write_hand_hdf5(d / "hand.hdf5", n, **kw), "obs/hand_opening_mm[0]", "actions[6]"),
    "zarr": (lambda d, n, **kw: write_hand_zarr(d / "hand.zarr", n, **kw), "state[6]", "action[6]"),
    "rlds": (lambda d, n, **kw: write_hand_rlds(d / "hand_rlds" / "1.0.0", n, **kw), "steps/observation/hand_opening_mm",
             "steps/action[6]"),
    "lerobot": (lambda d, n, **kw: write_hand_lerobot(d / "hand_lr", n, **kw), "observation.state[6]", "action[6]"),
}
NEEDS = {"zarr": "zarr", "rlds": "crc32c"}  # the formats extra (pip install -e '.[formats]')


def _format(fmt: str):
    """STEP_FORMATS[fmt], or a skip when its reader's package (the formats extra) is not installed."""
    if fmt in NEEDS:
        pytest.importorskip(NEEDS[fmt], reason="the formats extra (pip install -e '.[formats]')")
    return STEP_FORMATS[fmt]


@pytest.mark.parametrize("fmt", list(STEP_FORMATS))
def test_the_unedited_draft_of_a_format_without_timestamps_finds_the_opening_and_labels_k_right(tmp_path, fmt):
    write, spec, command = _format(fmt)
    rec = tmp_path / "rec"
    rec.mkdir()
    src = write(rec, EPISODES)
    draft = tmp_path / "hand.toml"
    res = runner.invoke(app, ["inspect", str(src), "--draft-mapping", str(draft)])
    assert res.exit_code == 0, res.output
    text = draft.read_text()
    line = _line(text, "gripper =")
    assert line is not None and line.startswith(f"gripper = {spec!r}".replace("'", '"') + "  # two levels, about 80 and"), text
    assert re.search(rf"follows {re.escape(command)} \d+ steps? \([\d.]+ s\) later \(kappa -0\.9\d", line), line
    m = load_mapping(draft)
    assert m.gripper.open == pytest.approx(80.0, abs=1.0) and m.gripper.closed == pytest.approx(2.6, abs=1.0)
    assert (m.gripper.action_index, m.gripper.action_open, m.gripper.action_closed) == (-1, 0.0, 1.0)
    # A key the gripper takes whole is left out of the state; a state vector it is one element of stays whole.
    assert (spec.split("[")[0] in m.fields.state) == (fmt in ("zarr", "lerobot")), m.fields.state

    res = runner.invoke(app, ["ingest", str(rec), "--mapping", str(draft), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["label", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES)
    assert len(ep) == EPISODES
    index = [_episode_number(fmt, e) for e in ep[S.EPISODE_ID].to_list()]
    truth = np.asarray([hand_subtasks(i) for i in index])
    k = np.asarray(ep[S.NUM_SUBTASKS].to_list())
    right = int((k == truth).sum())
    print(f"\nunedited {fmt} draft on the hand layout: K right in {right} of {EPISODES} episodes")
    assert right >= 22, list(zip(truth.tolist(), k.tolist(), strict=True))
    assert ep[S.SUCCESS].to_list() == [hand_success(i) for i in index]  # the labels the draft names


@pytest.mark.parametrize("fmt", list(STEP_FORMATS))
def test_a_format_without_timestamps_does_not_take_an_opening_that_follows_no_command(tmp_path, fmt):
    write, spec, _command = _format(fmt)
    src = write(tmp_path, 12, follows=False)
    text = _draft([src])
    line = _line(text, "gripper =")
    assert line is None or spec not in line, line  # HDF5 and RLDS fall back to a two-level command, by convention
    assert re.search(rf"# {re.escape(spec)} switches between two levels .* but follows no action dimension", text), text
    assert loads_mapping(text).fields.gripper != spec

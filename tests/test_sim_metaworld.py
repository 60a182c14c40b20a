"""MetaWorld tasks through the carf interface (needs the metaworld extra: run by .ci/metaworld)."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
metaworld = pytest.importorskip("metaworld")

from carf_train.sim import make_task  # noqa: E402
from carf_train.sim.recorder import RecordConfig, failure_kinds_for, record, run_episode  # noqa: E402

pytestmark = [pytest.mark.metaworld, pytest.mark.filterwarnings("ignore::UserWarning")]
ENVS = ("metaworld/pick-place-v3", "metaworld/assembly-v3")


@pytest.fixture(scope="module", params=ENVS)
def task(request):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = make_task(request.param)
    yield t
    t.close()


def test_interface(task):
    s = task.reset(1)
    assert s.dtype == np.float32 and s.shape == (task.state_dim,) == (39,)
    np.testing.assert_array_equal(task.reset(1), s)
    assert not np.array_equal(task.reset(2), s)
    s2 = task.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(task.ee_pos(), s2[:3], atol=1e-6)
    assert 0.05 < task.gripper() <= 0.11 and task.control_hz == 80.0


def test_every_seed_resets(task):
    """MetaWorld re-draws a scene whose object and goal are too close; a seed must never hang that."""
    starts = {task.reset(s).tobytes() for s in range(40)}
    assert len(starts) == 40


def test_expert_succeeds(task):
    for seed in range(3):
        ep = run_episode(task, task.name, seed, None, RecordConfig(images=False))
        assert ep.success, f"{task.name} expert failed on seed {seed}"


def test_each_failure_fails(task):
    for kind in failure_kinds_for(task.name):
        ep = run_episode(task, task.name, 100_000, kind, RecordConfig(images=False))
        assert not ep.success and ep.failure_step is not None, kind
        assert ep.num_steps == task.max_steps


def test_records_through_the_same_writer(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    summary = record("metaworld/pick-place-v3", 1, 1, tmp_path, RecordConfig(images=True, image_size=32,
                                                                             failure_kinds=("slip",)))
    assert "open = 0.1" in (tmp_path / "mapping.toml").read_text()
    with open(summary.paths[1], "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in r.iter_metadata()}["carf"]
        topics = {c.topic for _, c, _, _ in r.iter_decoded_messages()}
    assert meta["task"] == "metaworld/pick-place-v3" and meta["failure_mode"] == "slip" and meta["success"] == "false"
    assert "/camera/front/image/compressed" in topics and "/carf/state" in topics

"""LeRobot 0.4.4 judges carf's reader of LeRobot v3.0 video features (issue 25): its own writer
(``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``, AV1 by libsvtav1 as it encodes by
default) writes episodes one after the other into one MP4, placed by ``meta/episodes``' ``from_timestamp``, and
`carf ingest` must give each row the frame LeRobot was fed for it, within AV1's loss.

Runs in LeRobot 0.4.4's own environment (``.ci/lerobot``); skipped elsewhere. tests/test_lerobot_video.py has the
layouts written by hand; tests/test_lerobot21_judge.py has LeRobot 0.3.3's v2.1 videos."""

from __future__ import annotations

import importlib.metadata
import json
import os

import numpy as np
import pytest

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: nothing may come from the hub
lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
if not importlib.metadata.version("lerobot").startswith("0.4."):
    pytest.skip(f"lerobot {importlib.metadata.version('lerobot')} does not write v3.0 (.ci/lerobot has 0.4.4)",
                allow_module_level=True)

from typer.testing import CliRunner  # noqa: E402
from video_frames import frame, worst_error  # noqa: E402

from carf_cli.app import app  # noqa: E402
from carf_data.core import schema as S  # noqa: E402
from carf_data.core.store import Dataset  # noqa: E402

pytestmark = pytest.mark.lerobot
FPS = 10
LENGTHS = [7, 5, 6]
H, W = 64, 96
MAPPING = """
[source]
format = "lerobot"

[fields]
state = "observation.state"
action = "action"

[cameras]
front = "observation.images.front"

[labels]
all = "success"
"""


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot_v3_video") / "koch_video"
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["j0", "j1"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a0", "a1"]},
        "observation.images.front": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    ds = lerobot_dataset.LeRobotDataset.create("local/koch-video", fps=FPS, features=features, root=root,
                                               use_videos=True, image_writer_processes=0, image_writer_threads=0)
    for e, n in enumerate(LENGTHS):
        for i in range(n):
            ds.add_frame({"task": "pick the cube", "observation.state": np.array([e, i], np.float32),
                          "action": np.array([0.1 * i, -0.1 * i], np.float32), "observation.images.front": frame(e, i, H, W)})
        ds.save_episode()
    ds.finalize()
    return root


def test_carf_ingest_takes_each_rows_frame_from_lerobots_v3_videos(written, tmp_path):
    info = json.loads((written / "meta" / "info.json").read_text())
    assert info["codebase_version"].startswith("v3") and info["features"]["observation.images.front"]["dtype"] == "video"
    (tmp_path / "m.toml").write_text(MAPPING)
    res = CliRunner().invoke(app, ["ingest", str(written), "--mapping", str(tmp_path / "m.toml"), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    frames = Dataset.open(tmp_path / "ds").read(S.frames_table("front"))
    worst = worst_error(frames, [f"koch_video/episode_{e:06d}" for e in range(len(LENGTHS))], LENGTHS, H, W)
    print(f"\nLeRobot 0.4.4's v3 AV1 videos through carf ingest: mean absolute error at most {worst:.2f} levels per frame")

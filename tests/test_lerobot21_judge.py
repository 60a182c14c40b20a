"""LeRobot 0.3.3, the last release that writes LeRobot v2.1, judges carf's v2.1 reader (issue 25, item 2): its own
writer (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``) writes a small v2.1 dataset (state, action,
``next.success``, an image feature, two tasks) and `carf ingest` must read it value for value: states, actions,
timestamps, tasks, success labels and every image (decoded: LeRobot stores PNG).

Runs in LeRobot 0.3.3's own environment (``.ci/lerobot21``); skipped elsewhere (no lerobot, or another version:
``.ci/lerobot`` has 0.4.4, which writes v3). tests/test_lerobot_v21_ingest.py has the hand-written v2.1 folders.
"""

from __future__ import annotations

import importlib.metadata
import io
import json
import os

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner
from video_frames import frame, worst_error  # noqa: E402

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: nothing may come from the hub
pytest.importorskip("lerobot")
if not importlib.metadata.version("lerobot").startswith("0.3."):
    pytest.skip(f"lerobot {importlib.metadata.version('lerobot')} writes v3, not v2.1 (.ci/lerobot21 has 0.3.3)",
                allow_module_level=True)


def _torchvision_without_its_c_ops() -> None:
    """Import torchvision where its C ops cannot load. PyPI's torchvision links the CUDA build of torch
    (libc10_cuda.so); beside the CPU torch its ``_C`` extension does not load, and torchvision 0.28 still registers
    fake kernels for two of those ops (``nms``, ``qnms``) at import, which fails ("operator torchvision::nms does
    not exist"). LeRobot 0.3.3's dataset module imports torchvision (for its transforms) but calls none of its ops,
    so the two schemas are defined here first, and only when that import fails."""
    import torch

    try:
        import torchvision  # noqa: F401
    except RuntimeError as e:
        if "torchvision::nms" not in str(e):
            raise
        lib = torch.library.Library("torchvision", "DEF")
        lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        lib.define("qnms(Tensor qdets, Tensor scores, float iou_threshold) -> Tensor")
        _torchvision_without_its_c_ops.lib = lib  # kept alive: the schemas live as long as the library object
        import torchvision  # noqa: F401


_torchvision_without_its_c_ops()
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

FPS = 10
LENGTHS = [7, 5, 6]
TASKS = ["pick the cube", "open the drawer"]
SUCCESS = [True, False, True]
H, W = 8, 12
MAPPING = """
[source]
format = "lerobot"

[fields]
state = "observation.state"
action = "action"
gripper = "action[-1]"

[gripper]
open = -1.0
closed = 1.0

[cameras]
front = "observation.images.front"
"""


def values(e: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n)[:, None]
    return (np.sin(0.3 * t + np.arange(6) + e).astype(np.float32), np.cos(0.2 * t + np.arange(7) - e).astype(np.float32))


def image(e: int, i: int) -> np.ndarray:
    rng = np.random.default_rng(100 * e + i)
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The dataset as LeRobot 0.3.3's writer leaves it."""
    root = tmp_path_factory.mktemp("lerobot21") / "so100_pick"
    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"j{i}" for i in range(6)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "observation.images.front": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("local/so100_pick", fps=FPS, root=root, robot_type="so100", features=features,
                               use_videos=False, image_writer_threads=0, image_writer_processes=0)
    for e, n in enumerate(LENGTHS):
        st, ac = values(e, n)
        for i in range(n):
            ds.add_frame({"observation.state": st[i], "action": ac[i],
                          "next.success": np.array([SUCCESS[e] and i == n - 1]),
                          "observation.images.front": image(e, i)}, task=TASKS[e % 2])
        ds.save_episode()
    return root


def test_lerobot_033_writes_v21(written):
    info = json.loads((written / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_episodes"] == len(LENGTHS)
    assert sorted(p.name for p in (written / "data" / "chunk-000").iterdir()) == [
        f"episode_{e:06d}.parquet" for e in range(len(LENGTHS))]
    assert (written / "meta" / "tasks.jsonl").exists() and (written / "meta" / "episodes.jsonl").exists()


def test_carf_ingest_reads_lerobots_v21_value_for_value(written, tmp_path):
    mapping = tmp_path / "so100.toml"
    mapping.write_text(MAPPING)
    res = CliRunner().invoke(app, ["ingest", str(written), "--mapping", str(mapping), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    ids = [f"so100_pick/episode_{e:06d}" for e in range(len(LENGTHS))]
    assert ep[S.EPISODE_ID].to_list() == ids
    assert ep[S.SUCCESS].to_list() == SUCCESS  # next.success, any frame
    assert ep[S.TASK].to_list() == [TASKS[e % 2] for e in range(len(LENGTHS))]  # through meta/tasks.jsonl
    assert ep[S.NUM_STEPS].to_list() == LENGTHS and ep[S.FPS].to_list() == pytest.approx([FPS] * len(LENGTHS))
    steps, frames = ds.read(S.STEPS), ds.read(S.frames_table("front"))
    for e, (eid, n) in enumerate(zip(ids, LENGTHS, strict=True)):
        s = steps.filter(steps[S.EPISODE_ID] == eid).sort(S.STEP)
        want_s, want_a = values(e, n)
        np.testing.assert_array_equal(np.asarray(s[S.STATE].to_list(), np.float32), want_s)
        np.testing.assert_array_equal(np.asarray(s[S.ACTION].to_list(), np.float32), want_a)
        np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), np.clip((want_a[:, -1] + 1) / 2, 0, 1), atol=1e-6)
        np.testing.assert_allclose(np.asarray(s[S.TIMESTAMP_NS]) / 1e9, np.arange(n) / FPS, atol=1e-6)
        f = frames.filter(frames[S.EPISODE_ID] == eid).sort(S.STEP)
        assert f.height == n and f[S.MEDIA_TYPE].unique().to_list() == ["image/png"]
        for i, blob in enumerate(f[S.IMAGE].to_list()):
            np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(blob)).convert("RGB")), image(e, i))


VH, VW = 64, 96  # video frames (AV1 by LeRobot's default encoder, libsvtav1)


@pytest.fixture(scope="module")
def written_video(tmp_path_factory):
    """A v2.1 dataset with a video feature, as LeRobot 0.3.3's writer encodes it (one MP4 per episode)."""
    root = tmp_path_factory.mktemp("lerobot21v") / "so100_video"
    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"j{i}" for i in range(6)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
        "observation.images.front": {"dtype": "video", "shape": (VH, VW, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("local/so100_video", fps=FPS, root=root, robot_type="so100", features=features,
                               use_videos=True, image_writer_threads=0, image_writer_processes=0)
    for e, n in enumerate(LENGTHS):
        st, ac = values(e, n)
        for i in range(n):
            ds.add_frame({"observation.state": st[i], "action": ac[i], "observation.images.front": frame(e, i, VH, VW)},
                         task=TASKS[e % 2])
        ds.save_episode()
    return root


def test_carf_ingest_decodes_the_videos_lerobot_033_writes(written_video, tmp_path):
    info = json.loads((written_video / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    assert len(list((written_video / "videos").rglob("*.mp4"))) == len(LENGTHS)
    mapping = tmp_path / "so100.toml"
    mapping.write_text(MAPPING)
    res = CliRunner().invoke(app, ["ingest", str(written_video), "--mapping", str(mapping), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    frames = Dataset.open(tmp_path / "ds").read(S.frames_table("front"))
    worst = worst_error(frames, [f"so100_video/episode_{e:06d}" for e in range(len(LENGTHS))], LENGTHS, VH, VW)
    print(f"\nLeRobot 0.3.3's AV1 videos through carf ingest: mean absolute error at most {worst:.2f} levels per frame")

"""LeRobot itself judges `carf export --format lerobot` (run in LeRobot's own environment: `.ci/lerobot`).

1. `lerobot.datasets.lerobot_dataset.LeRobotDataset` loads the export offline, and its frames, actions, images,
   tasks, carf columns and episode boundaries (also through `delta_timestamps` action chunks) are carf's tables.
2. LeRobot's own writer (`LeRobotDataset.create` / `add_frame` / `save_episode`), fed the same frames, writes the
   same `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet` and `meta/episodes` rows, bit for bit, and the
   same data (images compared decoded: LeRobot re-encodes them as PNG, carf embeds the recorded JPEG).
"""

from __future__ import annotations

import io
import json
import os

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: a load that would download fails instead
lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from export_factory import make_scored  # noqa: E402
from PIL import Image  # noqa: E402

from carf_data.core import schema as S  # noqa: E402
from carf_data.export import lerobot as L  # noqa: E402
from carf_data.export.selection import CLASS_CODE  # noqa: E402

pytestmark = pytest.mark.lerobot
LeRobotDataset = lerobot_dataset.LeRobotDataset


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("judge")
    ds = make_scored(root / "ds", n_success=4, n_failed=3, num_steps=60, changes=(30,))
    r = L.export_lerobot(ds, root / "lerobot", L.ExportConfig())
    assert r.class_frames.keys() == {S.SUCCESS_CLASS, S.PROGRESSIVE} and r.episodes > 4
    return ds, root / "lerobot", r


def _carf_rows(ds, out):
    """carf's steps, scores and frames for each exported frame, in export order."""
    prov = pl.read_parquet(out / L.CARF_EPISODES_PATH)
    rows = prov.with_columns(pl.int_ranges(S.START_STEP, S.END_STEP).alias(S.STEP)).explode(S.STEP)
    rows = rows.join(ds.read(S.STEPS), on=[S.EPISODE_ID, S.STEP], how="left", maintain_order="left")
    sc = ds.read(S.SCORES).select(S.EPISODE_ID, pl.col(S.START_STEP).alias(S.STEP), S.SEGMENT_CLASS, S.IMPORTANCE)
    return prov, rows.join(sc, on=[S.EPISODE_ID, S.STEP], how="left", maintain_order="left")


def _jpeg_at(ds, eid, step):
    f = ds.read(S.frames_table("front")).filter((pl.col(S.EPISODE_ID) == eid) & (pl.col(S.STEP) <= step))
    f = f.sort(S.STEP)
    return f[S.IMAGE][-1]


def test_lerobot_loads_the_export_and_sees_carfs_tables(exported):
    ds, out, r = exported
    lr = LeRobotDataset("local/carf-export", root=out)
    assert len(lr) == r.frames and lr.meta.total_episodes == r.episodes and lr.fps == r.fps == 20
    assert lr.meta.camera_keys == ["observation.images.front"]
    prov, rows = _carf_rows(ds, out)
    hf = lr.hf_dataset.with_format(None)
    assert np.array_equal(np.asarray(hf["observation.state"], np.float32), np.stack(rows[S.STATE].to_numpy()))
    assert np.array_equal(np.asarray(hf["action"], np.float32), np.stack(rows[S.ACTION].to_numpy()))
    assert hf["carf.class"] == [CLASS_CODE[c] for c in rows[S.SEGMENT_CLASS]]
    assert np.array_equal(np.asarray(hf["carf.importance"], np.float32), rows[S.IMPORTANCE].to_numpy())
    assert hf["carf.step"] == rows[S.STEP].to_list()
    # no annotations here: every frame's class is the episode's (success) or the scorer's
    want = [L.LABEL_SOURCE_CODE[S.FROM_EPISODE if c == S.SUCCESS_CLASS else S.FROM_SCORER] for c in rows[S.SEGMENT_CLASS]]
    assert hf["carf.label_source"] == want
    # Episode boundaries: LeRobot's episode table says where each exported run lies, frame_index restarts at 0.
    sizes = (prov[S.END_STEP] - prov[S.START_STEP]).to_numpy()
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    for e in range(r.episodes):
        ep = lr.meta.episodes[e]
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (starts[e], starts[e] + sizes[e])
        assert ep["tasks"] == ["toy"]
    assert hf["frame_index"] == [i for n in sizes for i in range(n)]
    assert np.allclose(hf["timestamp"], np.asarray(hf["frame_index"]) / 20)
    # A frame through __getitem__: the image is the carf JPEG of the latest camera frame at or before the step.
    for i in (0, starts[-1] + 1, len(lr) - 1):
        item = lr[int(i)]
        eid, step = rows[S.EPISODE_ID][int(i)], rows[S.STEP][int(i)]
        want = np.asarray(Image.open(io.BytesIO(_jpeg_at(ds, eid, step))).convert("RGB"), np.float32) / 255
        assert np.allclose(item["observation.images.front"].numpy().transpose(1, 2, 0), want, atol=1e-6)
        assert item["task"] == "toy"


def test_action_chunks_stop_at_the_exported_episode_boundaries(exported):
    ds, out, r = exported
    h = 16
    lr = LeRobotDataset("local/carf-export", root=out, delta_timestamps={"action": [k / r.fps for k in range(h)]})
    prov, rows = _carf_rows(ds, out)
    sizes = (prov[S.END_STEP] - prov[S.START_STEP]).to_numpy()
    e = int(np.argmax(sizes))  # the longest exported episode (a successful one: 60 frames)
    i = int(np.cumsum(sizes)[e] - 3)  # three frames before its end
    item = lr[i]
    assert item["action_is_pad"].tolist() == [False] * 3 + [True] * (h - 3)
    want = np.stack(rows[S.ACTION].to_numpy()[i:i + 3])
    assert np.array_equal(item["action"][:3].numpy(), want)
    assert np.array_equal(item["action"][3:].numpy(), np.repeat(want[-1:], h - 3, 0))  # LeRobot repeats the last


def test_lerobots_own_writer_writes_the_same_meta_and_stats(exported, tmp_path):
    ds, out, r = exported
    info = json.loads((out / L.INFO_PATH).read_text())
    feats = {k: {**v, "shape": tuple(v["shape"])} for k, v in info["features"].items() if k not in L.DEFAULT_FEATURES}
    ref_root = tmp_path / "by_lerobot"
    ref = LeRobotDataset.create("local/by-lerobot", fps=info["fps"], features=feats, root=ref_root, use_videos=False)
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(out / L.TASKS_PATH).to_pylist()
    task_of = {t["task_index"]: t["__index_level_0__"] for t in tasks}
    for e in range(r.episodes):
        for row in (x for x in data if x["episode_index"] == e):
            frame = {"task": task_of[row["task_index"]]}
            for k, ft in feats.items():
                if ft["dtype"] == "image":
                    frame[k] = np.asarray(Image.open(io.BytesIO(row[k]["bytes"])).convert("RGB"))
                else:
                    frame[k] = np.asarray(row[k], dtype=ft["dtype"]).reshape(ft["shape"])
            ref.add_frame(frame)
        ref.save_episode()
    ref.finalize()

    assert json.loads((ref_root / L.STATS_PATH).read_text()) == json.loads((out / L.STATS_PATH).read_text())
    assert json.loads((ref_root / L.INFO_PATH).read_text()) == info
    ep_ref = pq.read_table(ref_root / "meta/episodes/chunk-000/file-000.parquet")
    ep_out = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    assert ep_out.column_names == ep_ref.column_names
    assert ep_out.to_pylist() == ep_ref.to_pylist()
    import pandas as pd

    assert pd.read_parquet(out / L.TASKS_PATH).equals(pd.read_parquet(ref_root / L.TASKS_PATH))
    d_ref = pq.read_table(ref_root / "data/chunk-000/file-000.parquet")
    d_out = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert d_out.schema.remove_metadata() == d_ref.schema.remove_metadata()
    plain = [c for c in d_out.column_names if not c.startswith(L.IMAGES)]
    assert d_out.select(plain).equals(d_ref.select(plain))
    dec = [np.asarray(Image.open(io.BytesIO(x["bytes"])).convert("RGB")) for x in
           d_ref["observation.images.front"].to_pylist()]
    mine = [np.asarray(Image.open(io.BytesIO(x["bytes"])).convert("RGB")) for x in
            d_out["observation.images.front"].to_pylist()]
    assert all(np.array_equal(a, b) for a, b in zip(dec, mine, strict=True))

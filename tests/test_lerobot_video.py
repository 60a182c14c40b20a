"""LeRobot video features (issue 25): frames decoded from the dataset's MP4s at each row's time, in the v3.0
layout (many episodes one after the other in one file, placed by meta/episodes' from_timestamp) and the v2.1
layout (one file per episode). The videos are written with PyAV as LeRobot's own encoder writes them (AV1 by
libsvtav1, yuv420p, a key frame every 2 frames); every frame is a flat grey whose level encodes its index, so a
frame taken from the wrong time or the wrong episode shows."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

av = pytest.importorskip("av", reason="the formats extra (pip install -e '.[formats]')")

from PIL import Image  # noqa: E402

from carf_data.core import schema as S  # noqa: E402
from carf_data.core.store import Dataset  # noqa: E402
from carf_data.ingest.mapping import parse_mapping  # noqa: E402
from carf_data.ingest.stage import ingest  # noqa: E402

FPS = 10
SIZE = 64  # libsvtav1's smallest frame
KEY = "observation.images.front"
LENGTHS = (8, 6, 7)


def level(episode: int, frame: int) -> int:
    return 20 + 30 * episode + 3 * frame


def write_video(path: Path, levels: list[int], fps: int = FPS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as box:
        stream = box.add_stream("libsvtav1", fps, options={"g": "2", "crf": "30"})
        stream.pix_fmt, stream.width, stream.height = "yuv420p", SIZE, SIZE
        for v in levels:
            img = Image.fromarray(np.full((SIZE, SIZE, 3), v, np.uint8))
            for packet in stream.encode(av.VideoFrame.from_image(img)):
                box.mux(packet)
        for packet in stream.encode():
            box.mux(packet)


def _rows(episodes: list[int]) -> pa.Table:
    cols: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",
                                             "episode_index", "index", "task_index")}
    for e in episodes:
        n = LENGTHS[e]
        cols["observation.state"] += [[float(e), float(i)] for i in range(n)]
        cols["action"] += [[0.1 * i, -0.1 * i] for i in range(n)]
        cols["timestamp"] += [i / FPS for i in range(n)]
        cols["frame_index"] += list(range(n))
        cols["episode_index"] += [e] * n
        cols["task_index"] += [0] * n
    cols["index"] = list(range(len(cols["frame_index"])))
    return pa.table({"observation.state": pa.array(cols["observation.state"], pa.list_(pa.float32(), 2)),
                     "action": pa.array(cols["action"], pa.list_(pa.float32(), 2)),
                     "timestamp": pa.array(cols["timestamp"], pa.float32()),
                     **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")}})


def _info(version: str, video_path: str) -> dict:
    return {"codebase_version": version, "fps": FPS, "chunks_size": 1000, "total_episodes": len(LENGTHS),
            "video_path": video_path,
            "features": {"observation.state": {"dtype": "float32", "shape": [2]},
                         "action": {"dtype": "float32", "shape": [2]},
                         KEY: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"],
                               "info": {"video.fps": FPS, "video.codec": "av1", "video.pix_fmt": "yuv420p"}}}}


def write_v3(root: Path) -> Path:
    """Episodes 0 and 1 in data file 0, episode 2 in data file 1; the video of 0 and 1 in one MP4 (episode 1 from
    0.8 s on), episode 2's in a second MP4."""
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(_info(
        "v3.0", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")))
    pq.write_table(pa.table({"task_index": [0], "task": ["pick the cube"]}), root / "meta" / "tasks.parquet")
    for f, eps in enumerate(([0, 1], [2])):
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(_rows(eps), root / "data" / "chunk-000" / f"file-{f:03d}.parquet")
        write_video(root / "videos" / KEY / "chunk-000" / f"file-{f:03d}.mp4",
                    [level(e, i) for e in eps for i in range(LENGTHS[e])])
    start = {0: 0.0, 1: LENGTHS[0] / FPS, 2: 0.0}
    pq.write_table(pa.table({
        "episode_index": [0, 1, 2], "length": list(LENGTHS),
        f"videos/{KEY}/chunk_index": [0, 0, 0], f"videos/{KEY}/file_index": [0, 0, 1],
        f"videos/{KEY}/from_timestamp": [start[e] for e in range(3)],
        f"videos/{KEY}/to_timestamp": [start[e] + LENGTHS[e] / FPS for e in range(3)]}),
        root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


def write_v21(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(_info(
        "v2.1", "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "pick the cube"}) + "\n")
    for e in range(len(LENGTHS)):
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(_rows([e]), root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
        write_video(root / "videos" / "chunk-000" / KEY / f"episode_{e:06d}.mp4",
                    [level(e, i) for i in range(LENGTHS[e])])
    return root


MAPPING = parse_mapping({"source": {"format": "lerobot"}, "fields": {"state": "observation.state", "action": "action"},
                         "cameras": {"front": KEY}, "labels": {"all": "success"}})


def _check_frames(ds_path: Path, name: str) -> None:
    fr = Dataset.open(ds_path).read(S.frames_table("front")).sort(S.EPISODE_ID, S.STEP)
    for e, n in enumerate(LENGTHS):
        f = fr.filter(fr[S.EPISODE_ID] == f"{name}/episode_{e:06d}")
        assert f[S.STEP].to_list() == list(range(n))
        np.testing.assert_allclose(f[S.TIMESTAMP_NS].to_numpy(), np.arange(n) / FPS * 1e9, atol=1e3)  # float32 rows
        for i, blob in enumerate(f[S.IMAGE].to_list()):
            img = np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"), np.float64)
            assert img.shape == (SIZE, SIZE, 3)
            assert abs(img.mean() - level(e, i)) < 1.5, (e, i, img.mean(), level(e, i))  # levels 3 apart


@pytest.mark.parametrize("version", ["v3", "v21"])
def test_video_frames_are_decoded_at_each_rows_time(tmp_path, version):
    root = (write_v3 if version == "v3" else write_v21)(tmp_path / "koch_video")
    r = ingest([root], tmp_path / "ds", MAPPING)
    assert r.bad == [] and r.episodes_added == len(LENGTHS)
    _check_frames(tmp_path / "ds", "koch_video")
    unchecked = [w for w in r.warnings if "MP4s of its video features carry no checksum" in w]
    assert len(unchecked) == (2 if version == "v3" else 3)  # once per data file


def test_a_missing_or_damaged_video_is_that_data_files_one_line_and_the_others_land(tmp_path):
    root = write_v3(tmp_path / "koch_video")
    (root / "videos" / KEY / "chunk-000" / "file-001.mp4").unlink()
    r = ingest([root], tmp_path / "ds", MAPPING)
    assert r.episodes_added == 2 and len(r.bad) == 1
    assert "file-001.parquet" in r.bad[0][0] and "video file videos/observation.images.front/chunk-000/file-001.mp4 is " \
        "missing (feature 'observation.images.front', episode 2)" in r.bad[0][1]
    (root / "videos" / KEY / "chunk-000" / "file-001.mp4").write_bytes(b"\x00" * 300)
    r = ingest([root], tmp_path / "ds2", MAPPING)
    assert len(r.bad) == 1 and "cannot be decoded" in r.bad[0][1]


def test_rows_past_the_video_are_refused_with_the_time(tmp_path):
    """A data file whose rows run past its video (a cut-short encode): no frame near the row's time."""
    root = write_v21(tmp_path / "koch_video")
    write_video(root / "videos" / "chunk-000" / KEY / "episode_000001.mp4", [level(1, i) for i in range(3)])
    r = ingest([root], tmp_path / "ds", MAPPING)
    assert r.episodes_added == 2 and len(r.bad) == 1
    assert "episode_000001.mp4 has no frame within 0.5 frame of 0.3000 s (feature 'observation.images.front', " \
        "episode 1, frame 3, and 2 more; nearest 0.2000 s)" in r.bad[0][1]


def test_the_draft_maps_the_video_and_ingests_it(tmp_path):
    from carf_data.ingest.draft import draft_mapping
    from carf_data.ingest.mapping import loads_mapping
    from carf_data.ingest.sources import inspect_paths

    root = write_v3(tmp_path / "koch_video")
    found = inspect_paths([root])
    text = draft_mapping(found["files"], found["varying"])
    m = loads_mapping(text.replace('success = ["path"]', 'all = "success"'))
    assert list(m.cameras.values()) == [KEY], text
    name = next(iter(m.cameras))
    r = ingest([root], tmp_path / "ds", m)
    assert r.bad == [] and r.episodes_added == len(LENGTHS)
    assert len(Dataset.open(tmp_path / "ds").read(S.frames_table(name))) == sum(LENGTHS)


def test_fuzzed_videos_are_refused_or_read_never_crash(tmp_path):
    """tests/mcap_fuzz.py's byte operations on one episode's MP4, read below ingest's catch-all: carf's own error
    or some frames (an MP4 carries no checksum), never another exception."""
    from mcap_fuzz import mutant_outcomes

    from carf_data.ingest.sources import Unit

    root = write_v21(tmp_path / "koch_video")
    mp4 = root / "videos" / "chunk-000" / KEY / "episode_000001.mp4"
    unit = Unit(root / "data" / "chunk-000" / "episode_000001.parquet", root.parent, "lerobot")
    outcomes = mutant_outcomes(mp4, mp4.read_bytes(), unit, MAPPING, 40, label="LeRobot video")
    assert outcomes["refused"] > 0, outcomes

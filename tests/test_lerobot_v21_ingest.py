"""LeRobot v2.1 folders (the layout LeRobot 0.3.x writes, still the most common on the Hub) ingest as directly as
v3.0: ``meta/info.json`` says ``codebase_version`` "v2.1", one Parquet file per episode under
``data/chunk-000/episode_000000.parquet``, tasks in ``meta/tasks.jsonl``, episodes in ``meta/episodes.jsonl``.

The folder is written here the way lerobot 0.3.3's ``LeRobotDataset.save_episode`` writes it (read from its
source at the v0.3.3 tag: ``create_empty_dataset_info``, ``write_task``, ``write_episode``,
``write_episode_stats``, ``_save_episode_table`` through ``datasets.Dataset.to_parquet``): the same file names,
the same info.json keys and the same Arrow types (``Sequence(length=n)`` is a fixed-size list, ``Value`` a scalar,
``Image`` a ``{bytes, path}`` struct), with the ``huggingface`` schema metadata. lerobot 0.3.3 itself is not
installed to write it (a CI environment of its own, as ``.ci/lerobot`` has for 0.4.4, is still to come)."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import lerobot_default, parse_mapping
from carf_data.ingest.sources import detect, inspect_path
from carf_data.ingest.stage import ingest

FPS = 10
LENGTHS = [7, 5, 6]
TASKS = ["pick the cube", "open the drawer"]
SUCCESS = [True, False, True]


def _png(i: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.full((4, 6, 3), i * 20 % 255, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def values(e: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n)[:, None]
    return (np.sin(0.3 * t + np.arange(6) + e).astype(np.float32), np.cos(0.2 * t + np.arange(7) - e).astype(np.float32))


def write_v21(root, *, images: bool = False, version: str = "v2.1", episodes: list | None = None,
              names: dict[str, list[str]] | None = None, fps: float = FPS) -> None:
    """A LeRobot v2.1 dataset as lerobot 0.3.3 leaves it on disk after ``save_episode`` calls: three (``values``,
    ``LENGTHS``, ``SUCCESS``), or ``episodes`` ((state (n, d), action (n, m), success) each) with the feature
    ``names`` given."""
    episodes = episodes or [(*values(e, n), SUCCESS[e]) for e, n in enumerate(LENGTHS)]
    ds, da = episodes[0][0].shape[1], episodes[0][1].shape[1]
    names = names or {"observation.state": [f"j{i}" for i in range(ds)], "action": [f"a{i}" for i in range(da)]}
    lengths = [len(st) for st, _ac, _ok in episodes]
    features = {
        "observation.state": {"dtype": "float32", "shape": [ds], "names": names["observation.state"]},
        "action": {"dtype": "float32", "shape": [da], "names": names["action"]},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        **({"observation.images.front": {"dtype": "image", "shape": [4, 6, 3],
                                         "names": ["height", "width", "channels"]}} if images else {}),
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": version, "robot_type": "so100", "total_episodes": len(lengths),
            "total_frames": sum(lengths), "total_tasks": len(TASKS), "total_videos": 0, "total_chunks": 1,
            "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(TASKS)))
    hf = {"info": {"features": {
        "observation.state": {"feature": {"dtype": "float32", "_type": "Value"}, "length": ds, "_type": "Sequence"},
        "action": {"feature": {"dtype": "float32", "_type": "Value"}, "length": da, "_type": "Sequence"},
        "next.success": {"dtype": "bool", "_type": "Value"},
        **({"observation.images.front": {"_type": "Image"}} if images else {}),
        **{k: {"dtype": features[k]["dtype"], "_type": "Value"} for k in
           ("timestamp", "frame_index", "episode_index", "index", "task_index")}}}}
    index = 0
    rows, stats = [], []
    for e, (st, ac, ok) in enumerate(episodes):
        n = len(st)
        st, ac = np.asarray(st, np.float32), np.asarray(ac, np.float32)
        cols = {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(st.reshape(-1)), ds),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(ac.reshape(-1)), da),
            "next.success": pa.array([ok and i == n - 1 for i in range(n)]),
        }
        if images:
            cols["observation.images.front"] = pa.array(
                [{"bytes": _png(i), "path": f"frame_{i:06d}.png"} for i in range(n)],
                pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        cols.update({
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "episode_index": pa.array(np.full(n, e), pa.int64()),
            "index": pa.array(np.arange(index, index + n), pa.int64()),
            "task_index": pa.array(np.full(n, e % 2), pa.int64()),
        })
        index += n
        table = pa.table(cols).replace_schema_metadata({"huggingface": json.dumps(hf)})
        path = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        rows.append({"episode_index": e, "tasks": [TASKS[e % 2]], "length": n})
        stats.append({"episode_index": e, "stats": {"action": {"min": ac.min(0).tolist(), "max": ac.max(0).tolist(),
                                                               "count": [n]}}})
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in rows))
    (root / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(x) + "\n" for x in stats))


def test_a_v21_folder_ingests_like_v3(tmp_path):
    write_v21(tmp_path / "so100_pick")
    assert detect(tmp_path / "so100_pick") == "lerobot"
    r = ingest([tmp_path / "so100_pick"], tmp_path / "ds", lerobot_default())
    assert r.bad == [] and len(r.ingested) == 3 and r.episodes_added == 3  # one unit per episode file
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.EPISODE_ID].to_list() == [f"so100_pick/episode_{e:06d}" for e in range(3)]
    assert ep[S.SUCCESS].to_list() == SUCCESS
    assert ep[S.TASK].to_list() == [TASKS[0], TASKS[1], TASKS[0]]  # from meta/tasks.jsonl
    assert ep[S.NUM_STEPS].to_list() == LENGTHS and ep[S.FPS].to_list() == pytest.approx([FPS] * 3)
    steps = ds.read(S.STEPS)
    for e, n in enumerate(LENGTHS):
        s = steps.filter(steps[S.EPISODE_ID] == f"so100_pick/episode_{e:06d}").sort(S.STEP)
        want_s, want_a = values(e, n)
        np.testing.assert_array_equal(np.asarray(s[S.STATE].to_list(), np.float32), want_s)
        np.testing.assert_array_equal(np.asarray(s[S.ACTION].to_list(), np.float32), want_a)
        np.testing.assert_allclose(np.asarray(s[S.TIMESTAMP_NS]) / 1e9, np.arange(n) / FPS, atol=1e-6)


def test_v21_selectors_gripper_and_image_feature(tmp_path):
    write_v21(tmp_path / "so100", images=True)
    m = parse_mapping({"source": {"format": "lerobot"},
                       "fields": {"state": "observation.state", "action": "action", "gripper": "action[-1]"},
                       "gripper": {"open": -1.0, "closed": 1.0}, "cameras": {"front": "observation.images.front"}})
    r = ingest([tmp_path], tmp_path / "ds", m)  # the parent folder: the dataset is found below it
    assert r.bad == [] and r.episodes_added == 3
    ds = Dataset.open(tmp_path / "ds")
    s = ds.read(S.STEPS)
    s = s.filter(s[S.EPISODE_ID] == "so100/episode_000001").sort(S.STEP)
    _st, ac = values(1, LENGTHS[1])
    np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), np.clip((ac[:, -1] + 1) / 2, 0, 1), atol=1e-6)
    fr = ds.read(S.frames_table("front"))
    fr = fr.filter(fr[S.EPISODE_ID] == "so100/episode_000001").sort(S.STEP)
    assert fr.height == LENGTHS[1] and fr[S.MEDIA_TYPE].unique().to_list() == ["image/png"]
    assert fr[S.IMAGE].to_list()[2] == _png(2)  # the bytes as stored


def test_v21_re_ingest_reads_only_the_changed_episode_file(tmp_path):
    write_v21(tmp_path / "so100")
    ingest([tmp_path / "so100"], tmp_path / "ds", lerobot_default())
    p = tmp_path / "so100" / "data" / "chunk-000" / "episode_000002.parquet"
    t = pq.read_table(p)
    pq.write_table(t.slice(0, 4), p)
    r = ingest([tmp_path / "so100"], tmp_path / "ds", lerobot_default())
    assert r.unchanged == 2 and [x.rsplit("/", 1)[-1] for x in r.ingested] == ["episode_000002.parquet"]


def test_inspect_a_v21_folder(tmp_path):
    write_v21(tmp_path / "so100")
    info = inspect_path(tmp_path / "so100")
    assert info["notes"]["codebase_version"] == "v2.1" and info["notes"]["data files"] == 3
    assert ("action", "float32[7]") in info["fields"]
    stats = {x["path"]: x for x in info["stats"]}  # ranges over the rows of the first episode file
    _st, ac = values(0, LENGTHS[0])
    assert stats["action"]["len"] == [7, 7] and stats["action"]["min"] == pytest.approx(float(ac.min()))
    assert stats["timestamp"]["max"] == pytest.approx((LENGTHS[0] - 1) / FPS)


@pytest.mark.parametrize("version", ["v1.6", "v4.0", ""])
def test_other_versions_are_refused_with_a_hint(tmp_path, version):
    write_v21(tmp_path / "old", version=version)
    with pytest.raises(CarfError, match="is not supported .carf reads v2.0, v2.1 and v3.x.*conversion scripts"):
        ingest([tmp_path / "old"], tmp_path / "ds", lerobot_default())


@pytest.mark.parametrize("damage, needle", [
    ("{not json\n", "meta/tasks.jsonl line 1 is not JSON"),
    ('{"task_index": "zero", "task": "x"}\n', "meta/tasks.jsonl line 1 is not"),
])
def test_a_broken_tasks_jsonl_is_one_line_per_file(tmp_path, damage, needle):
    write_v21(tmp_path / "so100")
    (tmp_path / "so100" / "meta" / "tasks.jsonl").write_text(damage)
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "ingest", "so100", "--out", "ds"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 1 and "Traceback" not in res.stderr and needle in res.stderr, res.stderr


def test_a_truncated_v21_episode_file_is_named_and_the_others_land(tmp_path):
    write_v21(tmp_path / "so100")
    p = tmp_path / "so100" / "data" / "chunk-000" / "episode_000001.parquet"
    p.write_bytes(p.read_bytes()[:60])
    r = ingest([tmp_path / "so100"], tmp_path / "ds", lerobot_default())
    assert [b[0] for b in r.bad] == [str(p)] and "not a readable Parquet file" in r.bad[0][1]
    assert r.episodes_added == 2


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_fuzzed_v21_episode_files_read_or_are_refused_never_crash(tmp_path):
    """tests/mcap_fuzz.py's byte operations on one v2.1 episode file, read below ingest's catch-all: refused with
    carf's own error, or read to some tables (pyarrow writes no page checksums by default: the unprotected case);
    nothing else escapes."""
    from mcap_fuzz import mutant_outcomes

    from carf_data.ingest.sources import Unit

    write_v21(tmp_path / "so100")
    src = tmp_path / "so100" / "data" / "chunk-000" / "episode_000000.parquet"
    m = lerobot_default()
    root = tmp_path / "so100"
    outcomes = mutant_outcomes(src, src.read_bytes(), Unit(src, root, "lerobot"), m, 80, label="v2.1 episode file")
    assert outcomes["refused"] > 0, outcomes


def test_the_docs_lerobot_draft_is_what_the_command_writes(tmp_path):
    """docs/mapping.md's v2.1 draft is the one `carf inspect --draft-mapping` writes for ``write_v21``'s folder, and
    the unedited draft ingests it with every episode labelled from next.success."""
    from doc_examples import doc_block

    from carf_data.ingest.draft import draft_mapping
    from carf_data.ingest.mapping import loads_mapping
    from carf_data.ingest.sources import inspect_paths

    write_v21(tmp_path / "so100_pick")
    found = inspect_paths([tmp_path / "so100_pick"])
    written = draft_mapping(found["files"], found["varying"])
    assert written.split("\n\n", 1)[1] == doc_block("lerobot-draft")
    m = loads_mapping(written)
    assert m.labels.success == ("next.success",)
    r = ingest([tmp_path / "so100_pick"], tmp_path / "ds", m)
    assert r.bad == [] and r.unlabeled == [] and r.episodes_added == 3
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.SUCCESS].to_list() == SUCCESS and ep[S.TASK].to_list() == [TASKS[0], TASKS[1], TASKS[0]]


def test_the_docs_lerobot_inspect_is_what_the_command_prints(tmp_path):
    from doc_examples import doc_block, inspect_output

    write_v21(tmp_path / "so100_pick")
    assert doc_block("lerobot-inspect") == inspect_output(tmp_path, "so100_pick")

"""Zarr replay buffers in the layout diffusion_policy's ReplayBuffer writes (``data/<key>`` + ``meta/episode_ends``,
Zarr format 2, Blosc-compressed image chunks of one frame), written here by zarr itself; also a ``.zarr.zip``
(UMI's single-file store), a Zarr format 3 store, and an image array compressed with imagecodecs' JPEG codec
through numcodecs (when imagecodecs is installed)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap_fuzz import mutant_outcomes

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.draft import draft_mapping
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.sources import Unit, detect, inspect_paths
from carf_data.ingest.stage import ingest

zarr = pytest.importorskip("zarr", reason="the formats extra (pip install -e '.[formats]')")
numcodecs = pytest.importorskip("numcodecs")

ENDS = [9, 16, 28]
H = W = 16
MAPPING = """
[source]
format = "zarr"
fps = 10
{extra}
[fields]
state = ["state", "robot0_gripper_width"]
action = "action"
gripper = "robot0_gripper_width[0]"

[gripper]
open = 0.08
closed = 0.0

[cameras]
front = "img"

[labels]
success = ["csv", "path"]
csv = "labels.csv"
"""


def truth() -> dict[str, np.ndarray]:
    n = ENDS[-1]
    t = np.arange(n)[:, None]
    return {"state": np.sin(0.3 * t + np.arange(5)).astype(np.float32),
            "action": np.cos(0.2 * t + np.arange(2)).astype(np.float32),
            "robot0_gripper_width": (0.08 * (np.arange(n) % 7 < 4)).astype(np.float32)[:, None],
            "img": np.stack([np.full((H, W, 3), 8 * i % 256, np.uint8) for i in range(n)])}


def write_buffer(path: Path, *, zarr_format: int = 2, img_codec=None) -> Path:
    """A replay buffer as diffusion_policy's ReplayBuffer.create_empty_zarr + add_episode leave it."""
    v = truth()
    store = None
    if path.name.endswith(".zip"):
        from zarr.storage import ZipStore

        path.parent.mkdir(parents=True, exist_ok=True)
        store = ZipStore(str(path), mode="w")
        root = zarr.open_group(store, mode="w", zarr_format=zarr_format)
    else:
        root = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    data, meta = root.require_group("data"), root.require_group("meta")
    blosc = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    kw = {"compressors": blosc} if zarr_format == 2 else {}
    for k in ("state", "action", "robot0_gripper_width"):
        data.create_array(k, shape=v[k].shape, chunks=(10,) + v[k].shape[1:], dtype=v[k].dtype, **kw)[:] = v[k]
    img_kw = {"compressors": img_codec} if img_codec is not None else kw
    data.create_array("img", shape=v["img"].shape, chunks=(1, H, W, 3), dtype="u1", **img_kw)[:] = v["img"]
    meta.create_array("episode_ends", shape=(len(ENDS),), dtype="i8", **({"compressors": None}
                                                                          if zarr_format == 2 else {}))[:] = ENDS
    if store is not None:
        store.close()
    return path


def check_steps(ds: Dataset, name: str) -> None:
    v = truth()
    steps = ds.read(S.STEPS)
    for i, (a, b) in enumerate(zip([0, *ENDS[:-1]], ENDS, strict=True)):
        s = steps.filter(steps[S.EPISODE_ID] == f"{name}/episode_{i:06d}").sort(S.STEP)
        np.testing.assert_array_equal(np.asarray(s[S.STATE].to_list(), np.float32),
                                      np.concatenate([v["state"][a:b], v["robot0_gripper_width"][a:b]], 1))
        np.testing.assert_array_equal(np.asarray(s[S.ACTION].to_list(), np.float32), v["action"][a:b])
        np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), 1 - v["robot0_gripper_width"][a:b, 0] / 0.08, atol=1e-6)
        np.testing.assert_array_equal(s[S.TIMESTAMP_NS].to_numpy(), np.arange(b - a) * 100_000_000)


def test_a_replay_buffer_ingests_one_episode_per_episode_end(tmp_path):
    store = write_buffer(tmp_path / "rec" / "pusht.zarr")
    assert detect(store) == "zarr"
    (tmp_path / "rec" / "labels.csv").write_text("episode_index,success\n0,true\n1,false\n2,true\n")
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.bad == [] and len(r.ingested) == 1 and r.episodes_added == 3
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.EPISODE_ID].to_list() == [f"pusht/episode_{i:06d}" for i in range(3)]
    assert ep[S.NUM_STEPS].to_list() == [9, 7, 12] and ep[S.FPS].to_list() == [10.0] * 3
    assert ep[S.SUCCESS].to_list() == [True, False, True]  # the CSV, by position in meta/episode_ends
    check_steps(ds, "pusht")
    fr = ds.read(S.frames_table("front"))
    assert fr.height == ENDS[-1] and fr[S.MEDIA_TYPE].unique().to_list() == ["image/jpeg"]
    # No checksum codec: one warning for the store, not one per episode.
    unchecked = [w for w in r.warnings if "cannot be checked for corruption" in w]
    assert len(unchecked) == 1 and "no array of this Zarr store has a checksum codec" in unchecked[0]


def test_zip_store_and_zarr_format_3_read_the_same(tmp_path):
    write_buffer(tmp_path / "rec" / "success" / "umi.zarr.zip")
    write_buffer(tmp_path / "rec" / "failure" / "v3.zarr", zarr_format=3)
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.bad == [] and r.episodes_added == 6
    ds = Dataset.open(tmp_path / "ds")
    check_steps(ds, "success/umi")  # the store's path without .zarr.zip
    check_steps(ds, "failure/v3")
    ep = ds.read(S.EPISODES)
    got = dict(zip(ep[S.EPISODE_ID].to_list(), ep[S.SUCCESS].to_list(), strict=True))
    assert got == {**{f"success/umi/episode_{i:06d}": True for i in range(3)},  # the path rule
                   **{f"failure/v3/episode_{i:06d}": False for i in range(3)}}


def test_a_csv_with_file_and_episode_index_labels_several_stores(tmp_path):
    write_buffer(tmp_path / "rec" / "a.zarr")
    write_buffer(tmp_path / "rec" / "b.zarr.zip")
    (tmp_path / "rec" / "labels.csv").write_text("file,episode_index,success\na.zarr,1,false\nb.zarr.zip,2,false\n"
                                                 "a.zarr,0,true\n")
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES)
    got = dict(zip(ep[S.EPISODE_ID].to_list(), ep[S.SUCCESS].to_list(), strict=True))
    assert got == {"a/episode_000000": True, "a/episode_000001": False, "a/episode_000002": None,
                   "b/episode_000000": None, "b/episode_000001": None, "b/episode_000002": False}
    assert len(r.unlabeled) == 3


def test_re_ingest_skips_an_unchanged_store_and_rereads_an_edited_one(tmp_path):
    store = write_buffer(tmp_path / "rec" / "pusht.zarr")
    m = loads_mapping(MAPPING.format(extra=""))
    ingest([tmp_path / "rec"], tmp_path / "ds", m)
    r = ingest([tmp_path / "rec"], tmp_path / "ds", m)
    assert r.unchanged == 1 and r.ingested == []
    g = zarr.open_group(str(store), mode="r+")
    g["data/action"][3] = [5.0, 5.0]
    r = ingest([tmp_path / "rec"], tmp_path / "ds", m)
    assert len(r.ingested) == 1
    steps = Dataset.open(tmp_path / "ds").read(S.STEPS)
    s = steps.filter(steps[S.EPISODE_ID] == "pusht/episode_000000").sort(S.STEP)
    assert s[S.ACTION].to_list()[3] == [5.0, 5.0]


@pytest.mark.parametrize("damage, needle", [
    ("no_fps", "a Zarr replay buffer has no timestamps: set [source] fps"),
    ("ends", "meta/episode_ends is not increasing: episode 1 ends at row 5, after row 9"),
    ("short", "data/action has 20 rows, but meta/episode_ends ends at row 28"),
    ("key", "key 'state' (from 'state') is not in data/; keys: action, img, robot0_gripper_width"),
    ("layout", "not a replay buffer: it needs data/<key> arrays and meta/episode_ends"),
])
def test_a_bad_store_is_named_and_the_others_land(tmp_path, damage, needle):
    good = write_buffer(tmp_path / "rec" / "good.zarr")
    bad = write_buffer(tmp_path / "rec" / "bad.zarr")
    g = zarr.open_group(str(bad), mode="r+")
    mapping = MAPPING.format(extra="")
    if damage == "no_fps":
        mapping = mapping.replace("fps = 10\n", "")
    elif damage == "ends":
        g["meta/episode_ends"][:] = [9, 5, 28]
    elif damage == "short":
        g["data/action"].resize((20, 2))
    elif damage == "key":
        shutil.rmtree(bad / "data" / "state")
    else:
        shutil.rmtree(bad / "meta")
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(mapping))
    if damage == "no_fps":  # the mapping's fault: every store
        assert len(r.bad) == 2 and needle in r.bad[0][1]
        return
    assert [p for p, _ in r.bad] == [str(bad)], r.bad
    assert needle in r.bad[0][1] and r.episodes_added == 3
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.SOURCE].unique().to_list() == [str(good)]


def test_inspect_and_the_draft_mapping(tmp_path):
    store = write_buffer(tmp_path / "rec" / "pusht.zarr")
    found = inspect_paths([store])
    info = found["files"][0]
    assert info["format"] == "zarr" and info["notes"]["episodes"] == 3
    assert info["notes"]["steps per episode"] == "7 .. 12"
    fields = dict(info["fields"])
    assert fields["img"].startswith("uint8[28, 16, 16, 3]") and "blosc" in fields["img"]
    stats = {s["path"]: s for s in info["stats"]}
    assert stats["robot0_gripper_width"]["min"] == 0.0 and stats["robot0_gripper_width"]["max"] == pytest.approx(0.08)
    text = draft_mapping(found["files"], found["varying"])
    assert 'format = "zarr"' in text and 'action = "action"' in text and 'img = "img"' in text
    assert 'gripper = "robot0_gripper_width[0]"' in text and "open = 0.08" in text
    (tmp_path / "rec" / "labels.csv").write_text("episode_index,success\n0,true\n1,false\n2,true\n")
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(text))  # the unedited draft
    assert r.bad == [] and r.episodes_added == 3 and r.unlabeled == []


def test_imagecodecs_jpeg_arrays_decode(tmp_path):
    codecs = pytest.importorskip("imagecodecs.numcodecs")
    codecs.register_codecs()
    write_buffer(tmp_path / "rec" / "umi.zarr", img_codec=codecs.Jpeg(level=95))
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.bad == [] and Dataset.open(tmp_path / "ds").read(S.frames_table("front")).height == ENDS[-1]


def test_a_missing_zarr_names_the_extra(tmp_path, monkeypatch):
    write_buffer(tmp_path / "rec" / "pusht.zarr")
    monkeypatch.setitem(sys.modules, "zarr", None)  # as if the package were not installed
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert len(r.bad) == 1 and "needs the `zarr` and `numcodecs` packages" in r.bad[0][1] and "carf[formats]" in r.bad[0][1]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_fuzzed_zip_stores_read_or_are_refused_never_crash(tmp_path):
    """tests/mcap_fuzz.py's byte operations on a .zarr.zip, read below ingest's catch-all: refused with carf's own
    error, or read to some tables (no checksum: the unprotected case the warning names); nothing else escapes."""
    src = write_buffer(tmp_path / "orig" / "umi.zarr.zip")
    m = loads_mapping(MAPPING.format(extra=""))
    work = tmp_path / "mut"
    work.mkdir()
    target = work / src.name
    outcomes = mutant_outcomes(target, src.read_bytes(), Unit(target, work, "zarr"), m, 80, label=".zarr.zip")
    assert outcomes["refused"] > 0, outcomes


def test_the_docs_zarr_draft_is_what_the_command_writes(tmp_path):
    from doc_examples import doc_block

    store = write_buffer(tmp_path / "pusht.zarr")
    found = inspect_paths([store])
    written = draft_mapping(found["files"], found["varying"])
    assert written.split("\n\n", 1)[1] == doc_block("zarr-draft")


def test_the_store_itself_as_src_and_the_cli_names_a_bad_store(tmp_path):
    import subprocess

    store = write_buffer(tmp_path / "pusht.zarr")
    r = ingest([store], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.bad == [] and Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.EPISODE_ID].to_list()[0] == \
        "pusht/episode_000000"  # its folder is the root: the id does not start with "."
    (tmp_path / "rig.toml").write_text(MAPPING.format(extra=""))
    zarr.open_group(str(store), mode="r+")["meta/episode_ends"][:] = [9, 5, 28]
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "ingest", "pusht.zarr", "--out", "ds2", "--mapping",
                          "rig.toml"], cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert "bad:" in res.stderr and "meta/episode_ends is not increasing" in res.stderr


def test_the_docs_zarr_inspect_is_what_the_command_prints(tmp_path):
    from doc_examples import doc_block, inspect_output

    write_buffer(tmp_path / "pusht.zarr")
    assert doc_block("zarr-inspect") == inspect_output(tmp_path, "pusht.zarr")

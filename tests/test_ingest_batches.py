"""Ingest writes a batch of files as one part per table (``stage.batches``), and keeps the per-file guarantees:
a re-read, pruned or rejected file's rows leave the shared part, its batch-mates' rows stay, exactly once, and
nothing but the listed parts is left on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from ingest_fixtures import RIG_MAPPING, state_of, write_rig_mcap
from test_ingest_cleanup import assert_only_listed_parts

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest import stage
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import IngestConfig, batches, ingest

N_FILES = 40  # > MIN_BATCHES: several files per batch


def rig():
    return loads_mapping(RIG_MAPPING, "rig.toml")


def recordings(rec: Path, n: int = N_FILES) -> Path:
    for i in range(n):
        write_rig_mcap(rec / "success" / f"ep_{i:04d}.mcap", ep=i, n=6, camera_every=3)
    return rec


def states(ds: Dataset) -> dict[str, np.ndarray]:
    st = ds.read(S.STEPS).sort(S.EPISODE_ID, S.STEP)
    return {k[0]: np.asarray(g[S.STATE].to_list(), np.float32) for k, g in st.group_by(S.EPISODE_ID)}


def test_batches_are_bounded_and_cover_every_unit_in_order():
    assert batches([]) == []
    assert batches([10] * 3) == [[0], [1], [2]]  # few files: one per part, as before batches
    got = batches([10] * 200)
    assert [i for g in got for i in g] == list(range(200))
    assert len(got) >= stage.MIN_BATCHES and max(map(len, got)) <= stage.BATCH_FILES
    big = batches([stage.BATCH_BYTES // 2 + 1] * 40)
    assert all(len(g) == 1 for g in big)  # two would pass the byte bound


def test_a_batch_is_one_part_and_reads_the_same_as_one_file_per_part(tmp_path):
    rec = recordings(tmp_path / "rec")
    r = ingest([rec], tmp_path / "ds", rig())
    assert r.bad == [] and len(r.ingested) == N_FILES
    ds = Dataset.open(tmp_path / "ds")
    assert len(batches([1] * N_FILES)) == len(ds.parts(S.STEPS)) < N_FILES
    assert ds.read(S.STEPS).height == 6 * N_FILES and ds.read(S.EPISODES).height == N_FILES
    got = states(ds)
    for i in range(N_FILES):
        np.testing.assert_array_equal(got[f"success/ep_{i:04d}"], state_of(i, 6, 10))
    # Each source lists the parts that hold its rows; a batch-mate lists the same ones.
    src = ds.manifest["sources"]
    assert len({rec["parts"][S.STEPS] for rec in src.values()}) == len(ds.parts(S.STEPS))
    assert_only_listed_parts(tmp_path / "ds")
    # Workers and one process write the same parts.
    ingest([rec], tmp_path / "two", rig(), IngestConfig(workers=2))
    assert Dataset.open(tmp_path / "two").parts(S.STEPS) == ds.parts(S.STEPS)


def test_a_changed_file_leaves_its_batch_and_its_batch_mates_stay(tmp_path):
    rec = recordings(tmp_path / "rec")
    ingest([rec], tmp_path / "ds", rig())
    write_rig_mcap(rec / "success" / "ep_0001.mcap", ep=77, n=9, camera_every=3)  # re-recorded
    r = ingest([rec], tmp_path / "ds", rig())
    assert [Path(p).name for p in r.ingested] == ["ep_0001.mcap"] and r.unchanged == N_FILES - 1
    ds = Dataset.open(tmp_path / "ds")
    got = states(ds)
    assert len(got) == N_FILES and ds.read(S.STEPS).height == 6 * (N_FILES - 1) + 9
    np.testing.assert_array_equal(got["success/ep_0001"], state_of(77, 9, 10))
    for i in (0, 2, 3, N_FILES - 1):
        np.testing.assert_array_equal(got[f"success/ep_{i:04d}"], state_of(i, 6, 10))
    assert ds.read(S.frames_table("front")).filter(
        ds.read(S.frames_table("front"))[S.EPISODE_ID] == "success/ep_0001").height == 3
    assert_only_listed_parts(tmp_path / "ds")
    # Nothing changed since: the next run touches nothing.
    manifest = (tmp_path / "ds" / S.MANIFEST).read_bytes()
    again = ingest([rec], tmp_path / "ds", rig())
    assert again.unchanged == N_FILES and not again.changed
    assert (tmp_path / "ds" / S.MANIFEST).read_bytes() == manifest


def test_a_pruned_file_leaves_its_batch(tmp_path):
    rec = recordings(tmp_path / "rec")
    ingest([rec], tmp_path / "ds", rig())
    (rec / "success" / "ep_0002.mcap").unlink()
    r = ingest([rec], tmp_path / "ds", rig(), IngestConfig(prune=True))
    assert r.changed and [Path(p).name for p in r.removed] == ["ep_0002.mcap"]
    ds = Dataset.open(tmp_path / "ds")
    got = states(ds)
    assert sorted(got) == sorted(f"success/ep_{i:04d}" for i in range(N_FILES) if i != 2)
    assert ds.read(S.STEPS).height == 6 * (N_FILES - 1)
    assert "success/ep_0002" not in ds.read(S.frames_table("front"))[S.EPISODE_ID].to_list()
    assert_only_listed_parts(tmp_path / "ds")


def test_a_file_rejected_after_its_batch_was_written_is_filtered_out(tmp_path):
    rec = recordings(tmp_path / "rec")
    write_rig_mcap(rec / "success" / "ep_0001.mcap", ep=1, n=6, state_dim=12)  # another rig, mid-batch
    r = ingest([rec], tmp_path / "ds", rig())
    assert [Path(p).name for p, _ in r.bad] == ["ep_0001.mcap"] and "dimensions" in r.bad[0][1]
    ds = Dataset.open(tmp_path / "ds")
    got = states(ds)
    assert "success/ep_0001" not in got and len(got) == N_FILES - 1
    np.testing.assert_array_equal(got["success/ep_0000"], state_of(0, 6, 10))
    assert "success/ep_0001" not in ds.read(S.frames_table("front"))[S.EPISODE_ID].to_list()
    assert_only_listed_parts(tmp_path / "ds")

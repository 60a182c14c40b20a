import polars as pl
import pyarrow as pa
import pytest
from dataset_factory import make_dataset

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset


def test_write_replaces_table_atomically_and_sweeps_old_parts(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=30)
    first = ds.part_paths(S.STEPS)
    assert all(p.exists() for p in first)
    steps = ds.read(S.STEPS)
    assert steps.height == 90
    ds.write(S.STEPS, steps.filter(pl.col(S.STEP) < 10))
    assert not any(p.exists() for p in first)
    again = Dataset.open(tmp_path / "ds")
    assert again.read(S.STEPS).height == 30


def test_unlisted_part_is_invisible_to_readers(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=1, n_failed=0, num_steps=10)
    ds.write_part(S.STEPS, ds.read(S.STEPS))  # written but never published (as if killed here)
    assert Dataset.open(tmp_path / "ds").read(S.STEPS).height == 10


def test_schema_is_enforced_on_write(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    with pytest.raises(ValueError, match="missing columns"):
        ds.write(S.LABELS, pa.table({S.EPISODE_ID: ["a"]}))


def test_recording_a_stage_marks_descendants_stale(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=1, n_failed=0, num_steps=10)
    ds.record_stage("label", {}, "fp-label")
    ds.record_stage("score", {}, "fp-score")
    assert ds.is_current("score", "fp-score")
    ds.record_stage("label", {"beta": 2}, "fp-label-2")
    assert ds.stage("score")["status"] == "stale"
    assert not ds.is_current("score", "fp-score")


def test_open_missing_dataset_is_a_user_error(tmp_path):
    with pytest.raises(CarfError, match="carf ingest"):
        Dataset.open(tmp_path / "nothing")


def test_sweep_deletes_temporary_files_even_of_a_kept_part(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=1, n_failed=0, num_steps=10)
    (part,) = ds.parts(S.STEPS)
    folder = tmp_path / "ds" / S.STEPS
    orphan = folder / f"{part}.parquet.tmp-123-abcdef12"  # a run killed while writing this same part name
    orphan.write_bytes(b"half a parquet file")
    (folder / "0123456789abcdef.parquet").write_bytes(b"an unlisted part")
    ds.sweep(S.STEPS, keep=[part])
    assert sorted(p.name for p in folder.iterdir()) == [f"{part}.parquet"]
    assert Dataset.open(tmp_path / "ds").read(S.STEPS).height == 10


def test_a_dataset_path_with_glob_characters_reads(tmp_path):
    ds = make_dataset(tmp_path / "d[red]*x?", n_success=1, n_failed=0, num_steps=10)
    assert Dataset.open(ds.path).read(S.STEPS).height == 10

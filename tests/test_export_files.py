"""The data files of `carf export --format lerobot`: split at episode boundaries by the episodes' Arrow sizes (as
LeRobot's writer splits them), each file one slice of the whole columns, the episodes table pointing at the file
that holds each episode."""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from export_factory import make_scored

from carf_data.export import lerobot as L


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    return make_scored(tmp_path_factory.mktemp("files") / "ds", n_success=4, n_failed=3, num_steps=60, changes=(30,))


@pytest.mark.parametrize("ft", [
    {"dtype": "float32", "shape": [6]}, {"dtype": "float32", "shape": [1]},
    {"dtype": "int64", "shape": [1]}, {"dtype": "int64", "shape": [3]}, {"dtype": "bool", "shape": [1]},
    {"dtype": "bool", "shape": [3]}])
def test_the_size_of_an_episodes_column_is_what_arrow_says_of_it_built_alone(ft):
    """The split rule adds up each episode's table size (``Table.nbytes`` of a table built from that episode alone,
    bool columns in bits rounded up to bytes); the export computes it for every episode at once."""
    frames = np.array([1, 2, 7, 8, 9, 15, 16, 17, 63, 64, 65, 299, 300, 1001])
    rng = np.random.default_rng(0)
    for n, got in zip(frames, L._nbytes(ft, frames), strict=True):
        values = rng.normal(size=(int(n), *ft["shape"])) > 0 if ft["dtype"] == "bool" else \
            rng.normal(size=(int(n), *ft["shape"])) * 100
        alone = L._column(values, {**ft, "names": None})
        assert pa.Table.from_arrays([alone], names=["x"]).nbytes == got, n


def test_small_data_files_hold_whole_episodes_and_together_the_one_file_export(scored, tmp_path):
    one = L.export_lerobot(scored, tmp_path / "one", L.ExportConfig())
    limit_mb = 0.02  # ~20 kB: several files of a few episodes each (the camera's JPEG bytes are most of it)
    L.export_lerobot(scored, tmp_path / "split", L.ExportConfig(data_file_size_mb=limit_mb))
    files = sorted((tmp_path / "split" / "data").rglob("*.parquet"))
    assert len(files) > 3 and len(list((tmp_path / "one" / "data").rglob("*.parquet"))) == 1
    whole = pq.read_table(next((tmp_path / "one" / "data").rglob("*.parquet")))
    parts = [pq.read_table(f) for f in files]
    assert pa.concat_tables(parts).equals(whole)  # the same frames, in the same order
    assert parts[0].schema.metadata == whole.schema.metadata
    eps = pl.read_parquet(tmp_path / "split" / L.EPISODES_PATH.format(chunk_index=0, file_index=0))
    assert len(eps) == one.episodes
    for row in eps.iter_rows(named=True):  # each episode lies whole in the file its row names
        f = tmp_path / "split" / L.DATA_PATH.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        data = pl.read_parquet(f)
        mine = data.filter(pl.col(L.EPISODE_INDEX) == row["episode_index"])
        assert len(mine) == row["length"] == row["dataset_to_index"] - row["dataset_from_index"]
        assert mine[L.INDEX].to_list() == list(range(row["dataset_from_index"], row["dataset_to_index"]))
    # the files' frames, file by file, are the frames of the episodes the episodes table assigns them
    assert [len(p) for p in parts] == eps.group_by("data/file_index", maintain_order=True).agg(
        pl.col("length").sum())["length"].to_list()

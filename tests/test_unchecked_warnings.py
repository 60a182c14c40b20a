"""Files that cannot be checked say so (issue 25, item 7): one warning per file naming what no checksum covers.
Before, a byte flipped inside a rosbag2-written MCAP (chunks without CRCs) ingested silently as other steps.
(ROS bags and Zarr stores: tests/test_rosbag_ingest.py, tests/test_zarr_ingest.py.)"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from test_hdf5_ingest import ROBOMIMIC, _demo
from test_mcap_integrity import MAPPING, write

from carf_data.ingest.mapping import parse_mapping
from carf_data.ingest.stage import ingest

FIXTURE = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "mcap" / "cdr_test_0.mcap"


def unchecked(report) -> list[str]:
    return [w for w in report.warnings if "cannot be checked for corruption" in w]


def test_mcap_chunks_without_crc_are_named_once_per_file(tmp_path):
    write(tmp_path / "rec" / "a.mcap", crcs=False)
    write(tmp_path / "rec" / "b.mcap", crcs=False, compression="zstd")
    write(tmp_path / "rec" / "c.mcap")  # mcap's writer default: chunk CRCs
    r = ingest([tmp_path / "rec"], tmp_path / "ds", MAPPING)
    assert r.bad == [] and r.episodes_added == 3
    w = unchecked(r)
    assert [x.split(":", 1)[0] for x in w] == [str(tmp_path / "rec" / "a.mcap"), str(tmp_path / "rec" / "b.mcap")]
    assert all("1 of its 1 chunks carry no CRC" in x for x in w)


def test_the_rosbag2_written_fixture_says_its_chunks_are_unchecked(tmp_path):
    if not FIXTURE.is_file():
        pytest.skip(f"{FIXTURE} absent")
    m = parse_mapping({"fields": {"state": "/array_topic.float64_values", "action": "/array_topic.float32_values"}})
    r = ingest([FIXTURE], tmp_path / "ds", m)
    assert r.bad == []
    (w,) = unchecked(r)
    assert "chunks carry no CRC (written without chunk CRCs, as rosbag2's MCAP writer does)" in w


def _h5(path: Path, fletcher32: bool) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for i, n in enumerate((6, 5)):
            g = f.create_group(f"data/demo_{i}")
            for k, v in _demo(i, n).items():
                g.create_dataset(k, data=v, fletcher32=fletcher32, chunks=True if fletcher32 else None)
        f.create_dataset("mask/success", data=np.array([b"demo_0"]))
    return path


def test_hdf5_without_checksums_is_named_once_per_file(tmp_path):
    _h5(tmp_path / "rec" / "plain.hdf5", fletcher32=False)
    _h5(tmp_path / "rec" / "summed.hdf5", fletcher32=True)
    r = ingest([tmp_path / "rec"], tmp_path / "ds", parse_mapping(ROBOMIMIC))
    assert r.bad == [] and r.episodes_added == 4
    (w,) = unchecked(r)  # two demos in the plain file, one warning; none for the checksummed file
    assert w.startswith(str(tmp_path / "rec" / "plain.hdf5")) and "the fletcher32 filter" in w


def test_lerobot_parquet_without_page_crcs_is_named_and_a_flipped_byte_under_a_crc_is_refused(tmp_path):
    """LeRobot data files: pages without a CRC (pyarrow's default, the Hub's datasets) warn once per file; a
    file written with page CRCs is read with them checked, so a flipped byte in a page is a bad file."""
    import pyarrow.parquet as pq
    from test_lerobot_ingest import write_lerobot

    from carf_data.ingest.mapping import lerobot_default
    from carf_data.ingest.sources.parquet_check import has_page_crcs, header_has_crc

    root = tmp_path / "koch"
    write_lerobot(root)
    plain, summed = root / "data" / "chunk-000" / "file-000.parquet", root / "data" / "chunk-000" / "file-001.parquet"
    pq.write_table(pq.read_table(summed), summed, write_page_checksum=True)
    assert has_page_crcs(plain) is False and has_page_crcs(summed) is True
    assert header_has_crc(b"\xff\xff") is None and header_has_crc(b"") is None  # not a page header: no verdict
    r = ingest([root], tmp_path / "ds", lerobot_default())
    assert r.bad == [] and r.episodes_added == 3
    (w,) = unchecked(r)  # two episodes in the plain file, one warning; none for the file with CRCs
    assert w.startswith(str(plain)) and "Parquet pages carry no CRC" in w
    meta = pq.ParquetFile(summed).metadata.row_group(0).column(0)
    data = bytearray(summed.read_bytes())
    data[meta.data_page_offset + meta.total_compressed_size // 2] ^= 0x5A  # inside the first column's pages
    summed.write_bytes(bytes(data))
    r = ingest([root], tmp_path / "ds2", lerobot_default())
    assert [str(b[0]) for b in r.bad] == [str(summed)] and "CRC" in r.bad[0][1] and r.episodes_added == 2

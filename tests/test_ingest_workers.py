"""`--workers N` reads files in parallel processes and writes the same tables as one process."""

from __future__ import annotations

from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import load_mapping
from carf_data.ingest.stage import IngestConfig, ingest


def test_workers_match_single_process(tmp_path):
    rec = tmp_path / "rec"
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    for i in range(4):
        write_rig_mcap(rec / ("success" if i % 2 else "failure") / f"ep_{i:04d}.mcap", ep=i, n=12 + i)
    (rec / "failure" / "broken.mcap").write_bytes(b"not an mcap at all")
    m = load_mapping(tmp_path / "rig.toml")
    one = ingest([rec], tmp_path / "one", m, IngestConfig(workers=1))
    two = ingest([rec], tmp_path / "two", m, IngestConfig(workers=2))
    assert len(two.ingested) == 4 and [p for p, _ in two.bad] == [p for p, _ in one.bad]
    a, b = Dataset.open(tmp_path / "one"), Dataset.open(tmp_path / "two")
    for table in (S.EPISODES, S.STEPS, S.frames_table("front")):
        key = [S.EPISODE_ID] if table == S.EPISODES else [S.EPISODE_ID, S.STEP]
        assert a.read(table).sort(key).equals(b.read(table).sort(key)), table
    assert a.parts(S.STEPS) == b.parts(S.STEPS)  # deterministic part names, stable order

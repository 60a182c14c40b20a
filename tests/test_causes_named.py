"""Messages name the cause (issue 21): a labels.csv that does not parse names the file, the line and the columns
it needs (never polars' advice about infer_schema_length); a clock that jumps back names the step, the topic and
the size of the jump (never only "no message within 200 ms")."""

from __future__ import annotations

import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core.errors import CarfError
from carf_data.ingest.labels_source import load_csv
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest

CSV_MAPPING = RIG_MAPPING.replace('success = ["metadata", "path"]', 'success = ["metadata", "csv", "path"]')


@pytest.mark.parametrize(("text", "line"), [
    ("file,success\nruns/a.mcap,true\nruns/b.mcap,false,extra,fields\n", 3),
    ("file,success\nruns/a.mcap,true\n\x00\x01garbage\x00\n", 3),
    ('file,success\nruns/a.mcap,"true\nruns/b.mcap,false\n', 2),
])
def test_a_labels_csv_that_does_not_parse_names_the_file_the_line_and_the_columns(tmp_path, text, line):
    rec = tmp_path / "rec"
    (rec / "runs").mkdir(parents=True)
    (rec / "labels.csv").write_text(text)
    cfg = loads_mapping(CSV_MAPPING).labels
    with pytest.raises(CarfError) as e:
        load_csv(rec, cfg)
    msg = str(e.value)
    assert str(rec / "labels.csv") in msg and f"line {line}" in msg, msg
    assert "`file` (or `episode_id`" in msg and "`success`" in msg and "infer_schema" not in msg, msg


def test_a_labels_csv_of_binary_bytes_is_named_as_such(tmp_path):
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "labels.csv").write_bytes(b"\xff\xfe\x00garbage\x9c\x00" * 20)
    with pytest.raises(CarfError, match=r"labels.csv: .*not UTF-8 text.*`file` \(or `episode_id`, or `episode_index`\) and `success`"):
        load_csv(rec, loads_mapping(CSV_MAPPING).labels)


def test_ingest_reports_the_bad_sidecar_as_the_cause(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "runs" / "a.mcap", n=8)
    (rec / "labels.csv").write_text("file,success\nruns/a.mcap,true,oops\n")
    r = ingest([rec], tmp_path / "ds", loads_mapping(CSV_MAPPING))
    assert not r.ingested and len(r.bad) == 1
    assert "labels.csv: line 2 of the labels CSV has 3 field(s), the header 2 (file, success)" in r.bad[0][1]


def test_a_clock_that_jumps_back_is_named_with_the_step_the_topic_and_the_size(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0000.mcap", n=30, state_jump_at=15)
    r = ingest([rec], tmp_path / "ds", loads_mapping(RIG_MAPPING))
    assert not r.ingested and len(r.bad) == 1
    msg = r.bad[0][1]
    # 1 s back, less the 33.3 ms a step moves forward: 966.7 ms before the message that came before it
    assert "clock topic /carf/state jumps back 966.7 ms at step 15, so topic /carf/action has no message" in msg, msg

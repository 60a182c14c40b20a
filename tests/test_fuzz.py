"""Byte-level fuzzing of real MCAP files (the bundled sample and both shared rosbag2 fixtures): every mutant
reads to the original's tables or is refused with carf's own error, except where no CRC of the file reaches
(tests/mcap_fuzz.py says exactly where). Fixed seeds: the same mutants on every run.

The default run reads a few hundred mutants (seconds); `pytest -m slow tests/test_fuzz.py -s` reads 5,000
per file and prints the counts quoted in docs/reliability.md."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap_fuzz import fuzz

from carf_data.ingest.mapping import load_mapping, parse_mapping

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / ".." / "shared" / "fixtures" / "mcap"

CASES = {
    "sample": (ROOT / "samples" / "success" / "pick_lift_0000.mcap", lambda: load_mapping(ROOT / "samples" / "mapping.toml")),
    "cdr_test_0": (FIXTURES / "cdr_test_0.mcap", lambda: parse_mapping(
        {"fields": {"state": "/array_topic.float64_values", "action": "/array_topic.float32_values"}})),
    "talker": (FIXTURES / "talker.mcap", lambda: parse_mapping(
        {"fields": {"state": ["/rosout.level", "/rosout.line", "/rosout.stamp.sec"], "action": "/rosout.stamp.nanosec"}})),
}


def run(name: str, mutants: int, seed: int, tmp_path: Path):
    path, mapping = CASES[name]
    if not path.is_file():
        pytest.skip(f"{path} absent")
    return fuzz(path, mapping(), mutants, seed, tmp_path)


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")  # a mangled float64 -> inf: refused
@pytest.mark.parametrize("name, mutants", [("sample", 200), ("cdr_test_0", 150), ("talker", 150)])
def test_mutants_read_to_the_original_or_are_refused(tmp_path, name, mutants):
    r = run(name, mutants, seed=13, tmp_path=tmp_path)
    assert r.outcomes["wrong"] == 0 and r.outcomes["crash"] == 0, "\n".join(r.failures[:20])
    assert r.outcomes["refused"] > 0 and r.outcomes["same"] > 0  # both kinds of byte were hit
    assert sum(r.outcomes.values()) == mutants


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
@pytest.mark.parametrize("name", list(CASES))
def test_many_mutants(tmp_path, name):
    r = run(name, 5000, seed=2013, tmp_path=tmp_path)
    print(f"\nfuzz {name}: {dict(r.outcomes)}; by operation: { {k: dict(v) for k, v in r.by_operation.items()} }")
    assert r.outcomes["wrong"] == 0 and r.outcomes["crash"] == 0, "\n".join(r.failures[:20])

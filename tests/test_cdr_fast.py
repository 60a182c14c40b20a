"""cdr_fast (a topic's ROS 2 messages decoded at once) and mcap_chunks (chunk records walked directly) give what
mcap's reader and mcap_ros2's decoder give, on generated layouts, every fixture and the fuzz corpus (issue 30)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tomllib
from ingest_fixtures import MSGDEFS, RIG_MAPPING, jpeg, write_json_mcap, write_rig_mcap
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from carf_data.ingest.mapping import load_mapping, parse_mapping
from carf_data.ingest.sources import Unit, cdr_fast, mcap_chunks
from carf_data.ingest.sources import fields as F
from carf_data.ingest.sources import mcap as M

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / ".." / "shared" / "fixtures" / "mcap"

MIXED = """bool flag
byte b
char c
int8 i8
uint16 u16
int32 i32
uint64 u64
float32 f32
string s
float64[3] fixed
int16[] seq
pkg/Inner inner
pkg/Inner[] inners
pkg/Inner[2] pair
string[] names
bool[] bools
uint8[] blob
float32[<=4] bounded
pkg/Empty empty
int64[2] ints
float64 last
================================================================================
MSG: pkg/Inner
string label
float64 v
int32[] xs
================================================================================
MSG: pkg/Empty
"""
MIXED_SPECS = ["flag", "b", "c", "i8", "u16", "i32", "u64", "f32", "fixed", "fixed[1]", "fixed[-1]", "fixed[0:2]",
               "seq", "seq[1:]", "inner.v", "inner.xs", "inner.xs[-2]", "bools", "blob", "blob[3]", "bounded",
               "ints", "last"]


def _mixed(i: int, rng: np.random.Generator) -> dict:
    def inner(k: int) -> dict:
        return {"label": "x" * int(rng.integers(0, 7)), "v": float(rng.normal()), "xs": [k, -k, 2 * k]}

    return {"flag": bool(i % 2), "b": i % 256, "c": -(i % 100), "i8": -5, "u16": 60000 + i, "i32": -(2**31) + i,
            "u64": 2**63 + 12345 * i, "f32": float(np.float32(rng.normal())), "s": "y" * (i % 5),
            "fixed": rng.normal(size=3).tolist(), "seq": [i, -i, 7], "inner": inner(i),
            "inners": [inner(k) for k in range(i % 4)], "pair": [inner(1), inner(2)],
            "names": ["n" * k for k in range(i % 3)], "bools": [True, False, bool(i % 3)],
            "blob": bytes(range(i % 7, i % 7 + 5)), "bounded": [0.5, float(i)], "empty": {},
            "ints": [-(2**62) - i, 2**62 + i], "last": float(rng.normal())}


def _write(path: Path, schema: str, msgdef: str, messages: list[dict]) -> list[bytes]:
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        sid = w.register_msgdef(schema, msgdef)
        for i, m in enumerate(messages):
            w.write_message("/t", sid, m, log_time=i, publish_time=i)
        w.finish()
    with open(path, "rb") as f:
        return [m.data for _s, _c, m in make_reader(f).iter_messages()]


def _library(schema: str, msgdef: str, datas: list[bytes], specs: list[str]) -> dict[str, np.ndarray]:
    from mcap.records import Schema

    decode = DecoderFactory().decoder_for("cdr", Schema(id=1, name=schema, encoding="ros2msg", data=msgdef.encode()))
    msgs = [decode(d) for d in datas]
    out = {}
    for spec in specs:
        get = F.make_getter(F.parse_path(spec))
        out[spec] = F.stack_values([get(m) for m in msgs], spec=spec, path="", episode="")
    return out


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_every_primitive_array_and_nesting_decodes_as_the_library_does(tmp_path):
    rng = np.random.default_rng(0)
    datas = _write(tmp_path / "m.mcap", "pkg/msg/Mixed", MIXED, [_mixed(i, rng) for i in range(40)])
    want = _library("pkg/msg/Mixed", MIXED, datas, MIXED_SPECS)
    targets = [cdr_fast.Target(s, F.parse_path(s)) for s in MIXED_SPECS]
    _blob, got = cdr_fast.decode("pkg/msg/Mixed", MIXED, datas, targets)
    for spec in MIXED_SPECS:
        assert _same(got[spec], want[spec]), spec


@pytest.mark.parametrize("schema, specs", [
    ("sensor_msgs/msg/JointState", ["position", "position[0]", "velocity[1:]", "header.stamp.sec",
                                    "header.stamp.nanosec"]),
    ("std_msgs/msg/Float32MultiArray", ["data", "data[3]", "data[-2:]", "layout.data_offset"]),
    ("geometry_msgs/msg/PoseStamped", ["pose.position.x", "pose.orientation.w", "header.stamp.sec"]),
])
def test_common_ros_types_with_strings_and_arrays_before_the_fields(tmp_path, schema, specs):
    rng = np.random.default_rng(1)
    header = lambda i: {"stamp": {"sec": i, "nanosec": 7 * i}, "frame_id": "f" * (i % 9)}  # noqa: E731
    make = {
        "sensor_msgs/msg/JointState": lambda i: {"header": header(i), "name": ["j"] * (i % 4),
                                                 "position": rng.normal(size=3).tolist(),
                                                 "velocity": rng.normal(size=2).tolist(), "effort": []},
        "std_msgs/msg/Float32MultiArray": lambda i: {
            "layout": {"dim": [{"label": "d" * k, "size": k, "stride": 1} for k in range(i % 3)], "data_offset": i},
            "data": rng.normal(size=5).astype(np.float32).tolist()},
        "geometry_msgs/msg/PoseStamped": lambda i: {"header": header(i), "pose": {
            "position": dict(zip("xyz", rng.normal(size=3).tolist(), strict=True)),
            "orientation": dict(zip("xyzw", rng.normal(size=4).tolist(), strict=True))}},
    }[schema]
    datas = _write(tmp_path / "m.mcap", schema, MSGDEFS[schema], [make(i) for i in range(30)])
    want = _library(schema, MSGDEFS[schema], datas, specs)
    _blob, got = cdr_fast.decode(schema, MSGDEFS[schema], datas, [cdr_fast.Target(s, F.parse_path(s)) for s in specs])
    for spec in specs:
        assert _same(got[spec], want[spec]), spec


@pytest.mark.parametrize("spec, change", [
    ("seq", lambda m, i: m.update(seq=[1] * (1 + i % 2))),  # a vector whose length changes: the library's error
    ("seq[2]", lambda m, i: m.update(seq=[1] * (1 + i % 3))),  # an index out of range in some message
    ("inners", lambda m, i: None),  # a path that ends at an array of messages
    ("s", lambda m, i: None),  # a string
    ("last", lambda m, i: m.update(s="é")),  # not ASCII: the library validates UTF-8
])
def test_what_it_does_not_read_is_left_to_the_library(tmp_path, spec, change):
    rng = np.random.default_rng(2)
    messages = []
    for i in range(6):
        m = _mixed(i, rng)
        change(m, i)
        messages.append(m)
    datas = _write(tmp_path / "m.mcap", "pkg/msg/Mixed", MIXED, messages)
    with pytest.raises(cdr_fast.Unsupported):
        cdr_fast.decode("pkg/msg/Mixed", MIXED, datas, [cdr_fast.Target(spec, F.parse_path(spec))])
    cut = [d[: len(d) // 2] for d in datas]  # a message cut short: the library raises, cdr_fast hands it back
    with pytest.raises(cdr_fast.Unsupported):
        cdr_fast.decode("pkg/msg/Mixed", MIXED, cut, [cdr_fast.Target("last", F.parse_path("last"))])


# ---- whole files: every fixture read both ways ----------------------------------------------------
def _cases(tmp: Path) -> dict[str, tuple[Path, object]]:
    rig = parse_mapping(tomllib.loads(RIG_MAPPING))
    raw = parse_mapping({**tomllib.loads(RIG_MAPPING), "cameras": {"front": "/camera/front/image"}})
    cases = {
        "rig": (write_rig_mcap(tmp / "rig.mcap", n=45, images=[jpeg(i) for i in range(4)]), rig),
        "rig_raw_camera": (write_rig_mcap(tmp / "raw.mcap", n=20, raw_camera=True), raw),
        "json": (write_json_mcap(tmp / "j.mcap"), parse_mapping({"fields": {"state": "/robot.joints",
                                                                            "action": "/robot.cmd.values"}})),
        "sample": (ROOT / "samples" / "success" / "pick_lift_0000.mcap", load_mapping(ROOT / "samples" / "mapping.toml")),
        "cdr_test_0": (FIXTURES / "cdr_test_0.mcap", parse_mapping(
            {"fields": {"state": "/array_topic.float64_values", "action": "/array_topic.float32_values"}})),
        "talker": (FIXTURES / "talker.mcap", parse_mapping(
            {"fields": {"state": ["/rosout.level", "/rosout.line", "/rosout.stamp.sec"],
                        "action": "/rosout.stamp.nanosec"}})),
    }
    return {k: v for k, v in cases.items() if v[0].is_file()}


def _read(path: Path, mapping, fast: bool, monkeypatch) -> tuple[object, list[str]]:
    used: list[str] = []
    real = M._decode_fast

    def spy(file, topic, *a, **k):
        ok = fast and real(file, topic, *a, **k)
        if ok:
            used.append(topic)
        return ok

    monkeypatch.setattr(M, "_decode_fast", spy)
    ep = next(M.SOURCE.read(Unit(path=path, root=path.parent, format="mcap"), mapping))
    monkeypatch.setattr(M, "_decode_fast", real)
    return ep, used


def test_every_fixture_reads_the_same_with_and_without_the_fast_decoder(tmp_path, monkeypatch):
    cases = _cases(tmp_path)
    assert {"rig", "sample"} <= cases.keys()
    fast_topics = {}
    for name, (path, mapping) in cases.items():
        fast, used = _read(path, mapping, True, monkeypatch)
        slow, _ = _read(path, mapping, False, monkeypatch)
        fast_topics[name] = used
        for f in ("timestamps_ns", "state", "action", "gripper_raw", "ee_pos"):
            a, b = getattr(fast, f), getattr(slow, f)
            assert (a is None and b is None) or _same(np.asarray(a), np.asarray(b)), (name, f)
        assert fast.frames.keys() == slow.frames.keys(), name
        for cam, fr in fast.frames.items():
            other = slow.frames[cam]
            assert fr.images == other.images and fr.media_type == other.media_type, (name, cam)
            assert _same(fr.timestamps_ns, other.timestamps_ns), (name, cam)
        assert fast.warnings == slow.warnings and fast.fps == slow.fps and fast.labels == slow.labels, name
    assert len(fast_topics["rig"]) == 5 and fast_topics["json"] == []  # CDR topics fast (camera too), JSON not
    assert "/camera/front/image" not in fast_topics["rig_raw_camera"]  # raw images are encoded one by one


def test_chunk_records_are_the_readers_messages_in_the_readers_order(tmp_path):
    for name, (path, _mapping) in _cases(tmp_path).items():
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            topics = {c.topic for c in summary.channels.values()}
            want = [(c.id, m.sequence, m.log_time, m.publish_time, m.data)
                    for _s, c, m in reader.iter_messages(topics=list(topics), log_time_order=False)]
            got = list(mcap_chunks.iter_messages(f, reader, summary, topics))
        assert got == want and len(got) > 0, name


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
@pytest.mark.parametrize("name", ["sample", "cdr_test_0", "talker"])
def test_fuzz_mutants_have_the_same_outcome_with_and_without_the_fast_decoder(tmp_path, monkeypatch, name):
    from mcap_fuzz import fuzz

    path, mapping = _cases(tmp_path).get(name, (None, None))
    if path is None:
        pytest.skip(f"{name} absent")
    fast = fuzz(path, mapping, 80, 7, tmp_path / "fast")
    monkeypatch.setattr(M, "_decode_fast", lambda *a, **k: False)
    slow = fuzz(path, mapping, 80, 7, tmp_path / "slow")
    assert fast.outcomes == slow.outcomes and fast.by_operation == slow.by_operation
    assert fast.outcomes["wrong"] == 0 and fast.outcomes["crash"] == 0, "\n".join(fast.failures[:10])


def _library_messages(path: Path) -> list[tuple]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = [c.topic for c in reader.get_summary().channels.values()]
        return [(c.id, m.sequence, m.log_time, m.publish_time, m.data)
                for _s, c, m in reader.iter_messages(topics=topics, log_time_order=False)]


def _chunk_messages(path: Path) -> list[tuple]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        return list(mcap_chunks.iter_messages(f, reader, summary, {c.topic for c in summary.channels.values()}))


def _small_chunks_mcap(path: Path, message_index: bool) -> Path:
    """Several chunks (a small chunk size), with or without message index records, by mcap's own writer."""
    from mcap.writer import IndexType, Writer

    index = IndexType.ALL if message_index else IndexType.ALL & ~IndexType.MESSAGE
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=600, index_types=index)
        w.start(profile="", library="carf-tests")
        chans = [w.register_channel(f"/t{k}", "json", w.register_schema(f"s{k}", "jsonschema", b"{}")) for k in range(3)]
        for i in range(120):
            w.add_message(chans[i % 3], log_time=10**9 + i * 10**6, publish_time=10**9 + i * 10**6, sequence=i,
                          data=b'{"x": [' + b"1," * (i % 17) + b"0]}")
        w.finish()
    return path


@pytest.mark.parametrize("message_index", [True, False])
def test_chunk_records_with_and_without_message_indexes(tmp_path, message_index):
    path = _small_chunks_mcap(tmp_path / "c.mcap", message_index)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) > 5
    assert bool(summary.chunk_indexes[0].message_index_offsets) == message_index
    got = _chunk_messages(path)
    assert got == _library_messages(path) and len(got) == 120


@pytest.mark.parametrize("lie", ["half", "shifted", "one_past", "none"])
def test_a_message_index_that_lies_gives_the_readers_messages_all_the_same(tmp_path, monkeypatch, lie):
    """The index is only a hint: offsets left out are found by walking the gaps; offsets off the record chain
    (shifted, or past a record) make the whole chunk be walked. The result is the reader's either way."""
    path = write_rig_mcap(tmp_path / "rig.mcap", n=45, images=[jpeg(i) for i in range(4)])
    real = mcap_chunks._index_hint
    calls = []

    def lying(f, index):
        hint = real(f, index)
        assert hint is not None and len(hint) > 10  # the writer's index is there and read
        calls.append(len(hint))
        return {"half": hint[::2], "shifted": hint + 1, "one_past": np.append(hint, hint[-1] + 3),
                "none": None}[lie]

    monkeypatch.setattr(mcap_chunks, "_index_hint", lying)
    assert _chunk_messages(path) == _library_messages(path) and calls

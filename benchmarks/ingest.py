"""Benchmark `carf ingest` against the bare mcap reader decoding the same messages, and its peak RSS.

    python benchmarks/ingest.py                       # 200 episodes: time ratio + peak RSS
    python benchmarks/ingest.py --rss-episodes 2000   # also peak RSS at 2000 episodes (generated once)
    python benchmarks/ingest.py --crc                 # only the cost of MCAP CRC validation (issue 13)
    python benchmarks/ingest.py --compare-workers 2   # also `carf ingest --workers 2` against --workers 1
    python benchmarks/ingest.py --rlds                # only RLDS: `carf ingest` against the bare TFRecord reader

Episodes: 300 steps of 10-D state and 7-D action at 30 Hz, a gripper JointState, one 96x96 JPEG camera at
10 Hz, as ROS 2 MCAP written with mcap_ros2's writer (tests/ingest_fixtures.py). Generated once under
--data and reused. The baseline iterates and decodes every message of every file with
``mcap.reader`` + ``mcap_ros2.decoder.DecoderFactory`` in this process; ingest runs as the real CLI
(``carf ingest --workers 1``) in a subprocess, so its time includes start-up, hashing, alignment,
validation and Parquet writing; and once more through the Python API (``carf_data.ingest.stage.ingest``) in
a bare subprocess, to separate the CLI's start-up (it imports every stage's module) from ingest itself. Each is run ``--repeat`` times, alternating, and the best time of each
is reported (the machine may be shared). Peak RSS is the ingest subprocess's ``ru_maxrss`` (``os.wait4``).
Targets: bare decode / ingest >= 3 (issue 30: carf decodes the mapped fields of a topic at once,
``sources/cdr_fast.py``, and walks the chunks' records itself, ``sources/mcap_chunks.py``; it was ingest / bare
decode <= 1.5 in issue 2); RSS(2000) / RSS(200) <= 1.2. The new floor is printed too: every message of the
mapped topics read out of its chunk (decompressed, CRC-checked, the records walked by ``mcap_chunks``) and
nothing decoded, in this process; ingest / floor is what carf pays beyond reading the bytes. The machine's load
average (``os.getloadavg``) before and after is printed with the ratios. Measured 2026-12-18 14:45 after the batched parts,
200 episodes, load about 3.5 on 2 shared cores: bare decode / ingest 2.80x wall, 2.76x CPU through the CLI (short of
3x; 3.9x / 3.5x through the API, without the CLI's start-up); ingest / floor 4.3 (CPU); docs/scale.md, "Fast paths".
2026-12-25, after Typer's help formatter left the start-up (981eb1f), load about 6: the start-up 0.30 s CPU instead of
0.41-0.43, bare decode / ingest 2.41-3.48x CPU through the CLI (2.28-2.34x before, same session; docs/scale.md).
With ``--compare-workers N`` the CLI also runs with ``--workers N`` in the same alternation, and the
speed-up wall(1) / wall(N) and the CPU ratio cpu(N) / cpu(1) are printed with the load average before
and after (issue 14: N = 2 must beat 1 on 2 otherwise quiet cores; on a loaded machine the wall times
measure the neighbours, the CPU ratio is what the extra processes cost).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

MAPPING = """
[clock]
topic = "/carf/state"
max_staleness_ms = 200
[fields]
state = "/carf/state.data"
action = "/carf/action.data"
gripper = "/gripper/joint_states.position[0]"
[gripper]
open = 0.04
closed = 0.0
[cameras]
front = "/camera/front/image/compressed"
[labels]
success = ["path"]
"""


def generate(folder: Path, episodes: int, steps: int) -> Path:
    """Write ``episodes`` recordings into ``folder`` (skipped if a complete set is already there)."""
    from ingest_fixtures import jpeg, write_rig_mcap

    marker = folder / f".complete-{episodes}x{steps}"
    if marker.exists():
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    images = [jpeg(i * 25, size=96) for i in range(10)]
    t = time.perf_counter()
    for i in range(episodes):
        sub = "success" if i % 3 else "failure"
        write_rig_mcap(folder / sub / f"ep_{i:05d}.mcap", ep=i, n=steps, hz=30.0, camera_every=3, images=images,
                       skip_topics=("/ee_pose",))
    marker.write_text("")
    print(f"generated {episodes} episodes in {time.perf_counter() - t:.1f} s -> {folder}", file=sys.stderr)
    return folder


def bare_decode(folder: Path) -> tuple[float, float, int]:
    """Wall and CPU seconds to iterate and decode every message of every file with the bare mcap reader."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    files = sorted(folder.rglob("*.mcap"))
    t, c = time.perf_counter(), time.process_time()
    n = 0
    for p in files:
        with open(p, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _schema, _channel, _message, _decoded in reader.iter_decoded_messages():
                n += 1
    return time.perf_counter() - t, time.process_time() - c, n


def floor_read(folder: Path) -> tuple[float, float]:
    """Wall and CPU seconds of the bare fast decode: every message of the mapped topics read out of every file's
    chunks (``mcap_chunks``: decompressed, CRC-checked, the records found) and the mapped fields decoded at once
    (``cdr_fast``: state, action, the gripper's position, the camera's bytes and format), in this process. No
    alignment, validation, tables or Parquet: what carf cannot do without."""
    import tomllib
    from mcap.reader import make_reader

    from carf_data.ingest.sources import cdr_fast, mcap_chunks
    from carf_data.ingest.sources.fields import parse_path

    fields = tomllib.loads(MAPPING)["fields"]
    wanted: dict[str, list] = {}
    for spec in fields.values():
        topic, rest = spec.split(".", 1)
        wanted.setdefault(topic, []).append(cdr_fast.Target(spec, parse_path(rest, spec)))
    cam = tomllib.loads(MAPPING)["cameras"]["front"]
    wanted[cam] = [cdr_fast.Target(k, parse_path(k, k), "raw") for k in ("data", "format")]
    files = sorted(folder.rglob("*.mcap"))
    t, c = time.perf_counter(), time.process_time()
    for p in files:
        with open(p, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            got = mcap_chunks.read_messages(f, reader, summary, set(wanted))
            for cid, ch in summary.channels.items():
                if ch.topic in wanted:
                    idx = np.flatnonzero(got.channel == cid)
                    schema = summary.schemas[ch.schema_id]
                    cdr_fast.decode_at(schema.name, schema.data.decode(), got.buf, got.start[idx], got.stop[idx],
                                       wanted[ch.topic])
    return time.perf_counter() - t, time.process_time() - c


_API = ("import sys; from carf_data.ingest.stage import IngestConfig, ingest; from carf_data.ingest.mapping import load_mapping; "
        "r = ingest([sys.argv[1]], sys.argv[2], load_mapping(sys.argv[3]), IngestConfig(workers=int(sys.argv[4]))); "
        "sys.exit(1 if r.bad else 0)")


def run_ingest(folder: Path, out: Path, mapping: Path | None, workers: int, api: bool = False) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds (user + system, with its workers) and peak RSS (bytes) of `carf ingest`
    (``api``: of ``carf_data.ingest.stage.ingest`` in a bare Python subprocess, without the CLI's start-up;
    ``mapping`` None: none, for LeRobot folders)."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "carf_cli.app", "ingest", str(folder), "--out", str(out),
           *(["--mapping", str(mapping)] if mapping else []), "--workers", str(workers)]
    if api:
        cmd = [sys.executable, "-c", _API, str(folder), str(out), str(mapping), str(workers)]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"ingest failed: {proc.stderr.read().decode()[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss * 1024  # Linux reports KiB


def crc_cost(folder: Path, repeat: int) -> dict[str, float]:
    """Best CPU seconds to decode every message of every file with the bare reader without CRC checks, and with
    the checks carf runs (summary + data-section CRC in ``mcap_check``, each chunk's CRC in the reader). CPU
    time, not wall: on a shared machine it is the steadier measure of work done in this process."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from carf_data.ingest.sources import mcap_check

    files = sorted(folder.rglob("*.mcap"))

    def decode(check: bool) -> float:
        t = time.process_time()
        for p in files:
            with open(p, "rb") as f:
                if check:
                    mcap_check.check_crcs(f, p)
                    f.seek(0)
                reader = make_reader(f, validate_crcs=check, decoder_factories=[DecoderFactory()])
                if check:
                    mcap_check.check_chunk_index(reader.get_summary(), p)
                for _item in reader.iter_decoded_messages(log_time_order=False):
                    pass
        return time.process_time() - t

    best = {"off": float("inf"), "on": float("inf")}
    for _ in range(repeat):  # alternate, keep each one's best (the machine may be shared)
        best["off"] = min(best["off"], decode(False))
        best["on"] = min(best["on"], decode(True))
    return best


# ---- the other formats (issue 25 item 9): `carf ingest` against each format's bare reader, same run ----------
# Each case writes ``n`` recordings with the writers the tests judge ingest against (tests/test_*_ingest.py: h5py,
# pyarrow in LeRobot's layouts, zarr, rosbags' own writers) under --data, once, and returns (folder, mapping text or
# None, bare reader). The bare reader reads in this process what the mapping maps, with the format's library.

HDF5_MAPPING = """
[source]
task = "lift"
fps = 20
[fields]
state = ["obs/robot0_joint_pos", "obs/robot0_gripper_qpos[0:1]"]
action = "actions"
gripper = "obs/robot0_gripper_qpos[0]"
ee_pos = "obs/robot0_eef_pos"
[gripper]
open = 0.04
closed = 0.0
[cameras]
agentview = "obs/agentview_image"
[labels]
success = ["mask"]
"""


LEROBOT_MAPPING = """
[source]
format = "lerobot"
[fields]
state = "observation.state"
action = "action"
"""


def _written(folder: Path, n: int, write) -> Path:
    marker = folder / f".complete-{n}"
    if not marker.exists():
        shutil.rmtree(folder, ignore_errors=True)
        for i in range(n):
            write(folder, i)
        marker.write_text("")
    return folder


def case_hdf5(data: Path, n: int) -> tuple[Path, str | None, object]:
    """n robomimic files of 3 demos of 300 steps (8x8 images), h5py reading every mapped array."""
    import h5py
    from test_hdf5_ingest import write_robomimic

    folder = _written(data / f"hdf5_{n}", n, lambda f, i: write_robomimic(f / f"lift_{i:04d}.hdf5",
                                                                           lengths=(300, 300, 300)))

    def bare() -> None:
        keys = ("obs/robot0_joint_pos", "obs/robot0_gripper_qpos", "actions", "obs/robot0_eef_pos",
                "obs/agentview_image")
        for p in sorted(folder.glob("*.hdf5")):
            with h5py.File(p, "r") as f:
                for demo in f["data"].values():
                    for k in keys:
                        demo[k][()]
                f["mask/success"][()], f["mask/failed"][()]
    return folder, HDF5_MAPPING, bare


def case_lerobot(data: Path, n: int, version: str) -> tuple[Path, str | None, object]:
    """n LeRobot datasets (v3.0: 2 data files of 3 episodes; v2.1: 3 episode files), pyarrow reading every data
    file."""
    import pyarrow.parquet as pq

    if version == "v3.0":
        from test_lerobot_ingest import write_lerobot as write
    else:
        from test_lerobot_v21_ingest import write_v21 as write
    folder = _written(data / f"lerobot_{version}_{n}", n, lambda f, i: write(f / f"set_{i:04d}"))

    def bare() -> None:
        for p in sorted(folder.glob("*/data/**/*.parquet")):
            pq.read_table(p)
    return folder, LEROBOT_MAPPING, bare


def case_zarr(data: Path, n: int) -> tuple[Path, str | None, object]:
    """n replay buffers of 3 episodes (Blosc, one chunk per 16x16 image), zarr reading every array."""
    import zarr
    from test_zarr_ingest import MAPPING as ZARR_MAPPING
    from test_zarr_ingest import write_buffer

    folder = _written(data / f"zarr_{n}", n, lambda f, i: write_buffer(f / ("success" if i % 2 else "failure")
                                                                       / f"buf_{i:04d}.zarr"))
    mapping = ZARR_MAPPING.format(extra="").replace('success = ["csv", "path"]\ncsv = "labels.csv"',
                                                    'success = ["path"]')

    def bare() -> None:
        for p in sorted(folder.rglob("*.zarr")):
            root = zarr.open_group(str(p), mode="r")
            for k in ("state", "action", "robot0_gripper_width", "img"):
                root["data"][k][:]
            root["meta"]["episode_ends"][:]
    return folder, mapping, bare


def case_rosbag(data: Path, n: int, kind: str) -> tuple[Path, str | None, object]:
    """n bags (``db3``: rosbag2 SQLite folders; ``bag``: ROS 1) of 24 steps, rosbags' AnyReader deserialising
    every message."""
    from rosbags.highlevel import AnyReader
    from test_rosbag_ingest import MAPPING as BAG_MAPPING
    from test_rosbag_ingest import write_bag, write_db3

    if kind == "db3":
        folder = _written(data / f"db3_{n}", n, lambda f, i: write_db3(f / f"ep_{i:04d}", i))
        bags = lambda: sorted(p for p in folder.iterdir() if p.is_dir())  # noqa: E731
    else:
        folder = _written(data / f"bag_{n}", n, lambda f, i: write_bag(f / f"ep_{i:04d}.bag", i))
        bags = lambda: sorted(folder.glob("*.bag"))  # noqa: E731

    def bare() -> None:
        for p in bags():
            with AnyReader([p]) as r:
                for conn, _t, raw in r.messages():
                    r.deserialize(raw, conn.msgtype)
    return folder, BAG_MAPPING.format(extra=""), bare


def other_formats(data: Path, n: int, repeat: int) -> list[dict[str, object]]:
    """Per format: the best wall and CPU seconds of its bare reader (this process) and of `carf ingest` (CLI, a
    subprocess) on the same files, alternating; ratios and the load average before and after."""
    cases = {"hdf5": lambda: case_hdf5(data, n), "lerobot_v3": lambda: case_lerobot(data, n, "v3.0"),
             "lerobot_v2.1": lambda: case_lerobot(data, n, "v2.1"), "zarr": lambda: case_zarr(data, n),
             "rosbag_db3": lambda: case_rosbag(data, n, "db3"), "rosbag_bag": lambda: case_rosbag(data, n, "bag")}
    rows = []
    for name, make in cases.items():
        try:
            folder, mapping_text, bare = make()
        except ImportError as e:
            print(f"{name}: skipped ({e})")
            continue
        mapping = None
        if mapping_text is not None:
            mapping = data / f"{name}.toml"
            mapping.write_text(mapping_text)
        load_before = os.getloadavg()[0]
        best = {"bare": float("inf"), "bare_cpu": float("inf"), "wall": float("inf"), "cpu": float("inf")}
        for _ in range(repeat):
            t, c = time.perf_counter(), time.process_time()
            bare()
            b, bc = time.perf_counter() - t, time.process_time() - c
            w, wc, _rss = run_ingest(folder, data / f"ds_{name}", mapping, 1)
            for k, v in zip(best, (b, bc, w, wc), strict=True):
                best[k] = min(best[k], v)
        row = {"format": name, "files": n, **{f"{k}_s": round(v, 3) for k, v in best.items()},
               "ingest_over_bare_wall": round(best["wall"] / best["bare"], 2),
               "ingest_over_bare_cpu": round(best["cpu"] / best["bare_cpu"], 2),
               "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}
        rows.append(row)
        print(f"{name}: bare reader {best['bare']:.2f} s wall / {best['bare_cpu']:.2f} s CPU, carf ingest "
              f"{best['wall']:.2f} s wall / {best['cpu']:.2f} s CPU for {n} recordings; ingest / bare: wall "
              f"{row['ingest_over_bare_wall']:.1f}, CPU {row['ingest_over_bare_cpu']:.1f}; load average "
              f"{load_before:.1f} before, {row['load_after']:.1f} after, {os.cpu_count()} cores")
    return rows


def cli_startup() -> tuple[float, float]:
    """Wall and CPU seconds of `carf --version`: the start-up every `carf` command pays (imports of all stages)."""
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "--version"], stdout=subprocess.DEVNULL)
    _pid, _status, usage = os.wait4(proc.pid, 0)
    return time.perf_counter() - t, usage.ru_utime + usage.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rss-episodes", type=int, default=0, help="also measure peak RSS at this many episodes")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--compare-workers", type=int, default=0, metavar="N",
                    help="also run `carf ingest --workers N` and report its speed-up over --workers 1")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each; the best time of each is reported")
    ap.add_argument("--data", type=Path, default=Path("/tmp/carf_bench_ingest"))
    ap.add_argument("--crc", action="store_true", help="only measure CRC validation's cost against decoding")
    ap.add_argument("--formats", type=int, default=0, metavar="N",
                    help="also `carf ingest` on N recordings of each other format against its bare reader")
    ap.add_argument("--only-formats", action="store_true", help="only the other formats (with --formats N)")
    ap.add_argument("--quick", action="store_true", help="20 MCAP episodes, 8 recordings per other format, 1 run")
    ap.add_argument("--rlds", action="store_true", help="only RLDS: carf ingest against the bare TFRecord reader")
    args = ap.parse_args()
    if args.rlds:
        return rlds_case(args)
    if args.quick:
        args.episodes, args.repeat, args.formats = 20, 1, args.formats or 8
    if args.only_formats:
        args.data.mkdir(parents=True, exist_ok=True)
        print(json.dumps({"formats": other_formats(args.data, args.formats or 8, args.repeat)}))
        return
    mapping = args.data / "bench.toml"
    args.data.mkdir(parents=True, exist_ok=True)
    mapping.write_text(MAPPING)

    small = generate(args.data / f"rec_{args.episodes}", args.episodes, args.steps)
    if args.crc:
        c = crc_cost(small, max(args.repeat, 3))
        print(f"decode every message of {args.episodes} episodes: {c['off']:.2f} s CPU without CRC checks, "
              f"{c['on']:.2f} s CPU with carf's (summary, data section, every chunk); ratio {c['on'] / c['off']:.3f}")
        print(json.dumps({"episodes": args.episodes, "steps": args.steps, "decode_cpu_s": round(c["off"], 3),
                          "decode_with_crc_cpu_s": round(c["on"], 3), "crc_ratio": round(c["on"] / c["off"], 3)}))
        return
    # Alternate the two and keep each one's best run: the machine may be shared, and noise only adds time.
    # CPU seconds are reported next to wall seconds: on a loaded machine they are the steadier measure.
    best = {k: float("inf") for k in ("bare", "bare_cpu", "floor", "floor_cpu", "wall", "cpu", "start", "start_cpu",
                                      "api", "api_cpu", "wall_n", "cpu_n")}
    rss = 0
    load_before = os.getloadavg()[0]
    for _ in range(args.repeat):
        b, bc, messages = bare_decode(small)
        fl, flc = floor_read(small)
        w, wc, r = run_ingest(small, args.data / "ds", mapping, args.workers)
        st, stc = cli_startup()
        a, ac, _ = run_ingest(small, args.data / "ds_api", mapping, args.workers, api=True)
        wn, wnc = (run_ingest(small, args.data / "ds_n", mapping, args.compare_workers)[:2] if args.compare_workers
                   else (float("inf"), float("inf")))
        for k, v in zip(best, (b, bc, fl, flc, w, wc, st, stc, a, ac, wn, wnc), strict=True):
            best[k] = min(best[k], v)
        rss = max(rss, r)
    load_after = os.getloadavg()[0]
    if not args.compare_workers:
        best.pop("wall_n"), best.pop("cpu_n")
    bare, wall, startup = best["bare"], best["wall"], best["start"]
    result = {"episodes": args.episodes, "steps": args.steps, "messages": messages, "workers": args.workers,
              "repeat": args.repeat, **{f"{k}_s": round(v, 2) for k, v in best.items()},
              "ratio_wall": round(wall / bare, 3), "ratio_cpu": round(best["cpu"] / best["bare_cpu"], 3),
              "speedup_wall": round(bare / wall, 3), "speedup_cpu": round(best["bare_cpu"] / best["cpu"], 3),
              "ratio_floor_wall": round(wall / best["floor"], 3), "ratio_floor_cpu": round(best["cpu"] / best["floor_cpu"], 3),
              "load_before": round(load_before, 2), "load_after": round(load_after, 2),
              "ratio_cpu_without_startup": round((best["cpu"] - best["start_cpu"]) / best["bare_cpu"], 3),
              "ratio_api_wall": round(best["api"] / bare, 3), "ratio_api_cpu": round(best["api_cpu"] / best["bare_cpu"], 3),
              "peak_rss_mib": round(rss / 2**20, 1)}
    print(f"bare decode: {bare:.2f} s wall / {best['bare_cpu']:.2f} s CPU for {messages} messages; floor (the bare fast "
          f"decode: mcap_chunks + cdr_fast of the mapped fields): {best['floor']:.2f} s wall / {best['floor_cpu']:.2f} s CPU")
    print(f"carf ingest --workers {args.workers}: {wall:.2f} s wall / {best['cpu']:.2f} s CPU "
          f"(CLI start-up alone {startup:.2f} s / {best['start_cpu']:.2f} s CPU); peak RSS {rss / 2**20:.0f} MiB")
    print(f"ingest through the Python API (no CLI start-up): {best['api']:.2f} s wall / {best['api_cpu']:.2f} s CPU")
    print(f"ratio ingest / bare decode: CLI wall {result['ratio_wall']:.2f}, CLI CPU {result['ratio_cpu']:.2f}, "
          f"CLI CPU without start-up {result['ratio_cpu_without_startup']:.2f}, API wall {result['ratio_api_wall']:.2f}, "
          f"API CPU {result['ratio_api_cpu']:.2f}")
    print(f"speed-up bare decode / ingest: CLI wall {result['speedup_wall']:.2f}x, CLI CPU {result['speedup_cpu']:.2f}x "
          f"(target >= 3); ingest / new floor: CLI wall {result['ratio_floor_wall']:.2f}, CLI CPU "
          f"{result['ratio_floor_cpu']:.2f}; load average {load_before:.1f} before, {load_after:.1f} after, "
          f"{os.cpu_count()} cores")
    if args.compare_workers:
        n = args.compare_workers
        result.update(compare_workers=n, speedup_wall=round(wall / best["wall_n"], 3),
                      ratio_cpu_workers=round(best["cpu_n"] / best["cpu"], 3), load_before=round(load_before, 2),
                      load_after=round(load_after, 2), cores=os.cpu_count())
        print(f"carf ingest --workers {n}: {best['wall_n']:.2f} s wall / {best['cpu_n']:.2f} s CPU; speed-up over "
              f"--workers {args.workers} {result['speedup_wall']:.2f}x wall (target > 1 on a quiet machine), CPU ratio "
              f"{result['ratio_cpu_workers']:.2f}; load average {load_before:.1f} before, {load_after:.1f} after, "
              f"{os.cpu_count()} cores")
    if args.rss_episodes:
        big = generate(args.data / f"rec_{args.rss_episodes}", args.rss_episodes, args.steps)
        wall_big, _cpu_big, rss_big = run_ingest(big, args.data / "ds_big", mapping, args.workers)
        result.update({"rss_episodes": args.rss_episodes, "ingest_big_s": round(wall_big, 1),
                       "peak_rss_big_mib": round(rss_big / 2**20, 1), "rss_ratio": round(rss_big / rss, 3)})
        print(f"peak RSS: {rss / 2**20:.0f} MiB at {args.episodes} episodes, {rss_big / 2**20:.0f} MiB at "
              f"{args.rss_episodes} ({wall_big:.0f} s); ratio {rss_big / rss:.2f} (target <= 1.2)")
    if args.formats:
        result["formats"] = other_formats(args.data, args.formats, args.repeat)
    print(json.dumps(result))


# ---- RLDS / TFDS builder folders (issue 25) -------------------------------------------------------
RLDS_MAPPING = """
[source]
format = "rlds"
fps = 15
[fields]
state = "steps/observation/state"
action = "steps/action"
gripper = "steps/observation/state[7]"
[cameras]
front = "steps/observation/image"
[labels]
success = ["path"]
"""
RLDS_PER_SHARD = 25


def rlds_generate(folder: Path, episodes: int, steps: int) -> Path:
    """A TFDS builder folder of ``episodes`` RLDS episodes (the layout and features of
    tests/fixtures/rlds, written by tfds; here framed by carf's ``rlds_records`` so that no TensorFlow is needed):
    8-D state, 7-D action, one 96x96 JPEG per step, language, reward; 25 episodes a shard."""
    import copy

    import numpy as np
    from ingest_fixtures import jpeg

    from carf_data.ingest.sources import rlds_records as R

    marker = folder / f".complete-{episodes}x{steps}"
    if marker.exists():
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    builder = folder / "carf_rlds" / "1.0.0"
    builder.mkdir(parents=True)
    fixture = ROOT / "tests" / "fixtures" / "rlds" / "carf_rlds" / "1.0.0"
    feats = json.loads((fixture / "features.json").read_text())
    obs = feats["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]["observation"]
    obs["featuresDict"]["features"]["image"]["image"]["shape"]["dimensions"] = ["96", "96", "3"]
    obs["featuresDict"]["features"].pop("wrist_image")
    (builder / "features.json").write_text(json.dumps(feats))
    images = [jpeg(i * 25, size=96) for i in range(10)]
    rng = np.random.default_rng(0)
    shards = [list(range(i, min(i + RLDS_PER_SHARD, episodes))) for i in range(0, episodes, RLDS_PER_SHARD)]
    for k, eps in enumerate(shards):
        with open(builder / f"carf_rlds-train.tfrecord-{k:05d}-of-{len(shards):05d}", "wb") as f:
            for i in eps:
                flag = [1] + [0] * (steps - 1)
                f.write(R.frame(R.encode_example({
                    "steps/observation/state": ("float", rng.normal(size=steps * 8).astype(np.float32)),
                    "steps/observation/image": ("bytes", [images[t % 10] for t in range(steps)]),
                    "steps/action": ("float", rng.normal(size=steps * 7).astype(np.float32)),
                    "steps/reward": ("float", [0.0] * (steps - 1) + [float(i % 3 != 0)]),
                    "steps/discount": ("float", [1.0] * steps),
                    "steps/is_first": ("int64", flag), "steps/is_last": ("int64", flag[::-1]),
                    "steps/is_terminal": ("int64", flag[::-1]),
                    "steps/language_instruction": ("bytes", [b"put the cup in the bin"] * steps),
                    "episode_metadata/file_path": ("bytes", [f"/r2d2/{'success' if i % 3 else 'failure'}/ep_{i}/"
                                                             "trajectory.h5".encode()]),
                    "episode_metadata/is_episode_successful": ("int64", [int(i % 3 != 0)]),
                })))
    info = copy.deepcopy(json.loads((fixture / "dataset_info.json").read_text()))
    info["splits"][0]["shardLengths"] = [str(len(e)) for e in shards]
    (builder / "dataset_info.json").write_text(json.dumps(info))
    marker.write_text("")
    return folder


def rlds_bare(folder: Path) -> tuple[float, float, int]:
    """Wall and CPU seconds to read every record (framing and CRC-32C) and parse its Example with protobuf."""
    from carf_data.ingest.sources import rlds_records as R

    t, c = time.perf_counter(), time.process_time()
    n = 0
    for p in sorted(folder.rglob("*.tfrecord-*")):
        for _at, data in R.records(p):
            R.parse_example(data, path=str(p), record=n)
            n += 1
    return time.perf_counter() - t, time.process_time() - c, n


def rlds_case(args: argparse.Namespace) -> None:
    """`carf ingest` of an RLDS builder folder against the bare reader (the best of --repeat runs each)."""
    folder = rlds_generate(args.data / f"rlds_{args.episodes}", args.episodes, args.steps)
    mapping = args.data / "bench_rlds.toml"
    mapping.write_text(RLDS_MAPPING)
    best = {k: float("inf") for k in ("bare", "bare_cpu", "wall", "cpu", "api", "api_cpu")}
    load_before = os.getloadavg()[0]
    for _ in range(args.repeat):
        b, bc, n = rlds_bare(folder)
        w, wc, _rss = run_ingest(folder, args.data / "ds_rlds", mapping, args.workers)
        a, ac, _rss = run_ingest(folder, args.data / "ds_rlds_api", mapping, args.workers, api=True)
        for k, v in zip(best, (b, bc, w, wc, a, ac), strict=True):
            best[k] = min(best[k], v)
    load_after = os.getloadavg()[0]
    result = {"format": "rlds", "episodes": n, "steps": args.steps, "repeat": args.repeat,
              **{f"{k}_s": round(v, 2) for k, v in best.items()}, "ratio_wall": round(best["wall"] / best["bare"], 3),
              "ratio_cpu": round(best["cpu"] / best["bare_cpu"], 3),
              "ratio_api_cpu": round(best["api_cpu"] / best["bare_cpu"], 3), "load_before": round(load_before, 2),
              "load_after": round(load_after, 2)}
    print(f"RLDS bare read (framing, CRC-32C, protobuf): {best['bare']:.2f} s wall / {best['bare_cpu']:.2f} s CPU "
          f"for {n} episodes; carf ingest --workers {args.workers}: {best['wall']:.2f} s wall / {best['cpu']:.2f} s "
          f"CPU (through the Python API, no CLI start-up: {best['api']:.2f} s / {best['api_cpu']:.2f} s CPU); ratio "
          f"ingest / bare: wall {result['ratio_wall']:.2f}, CPU {result['ratio_cpu']:.2f}, API CPU "
          f"{result['ratio_api_cpu']:.2f}; load average "
          f"{load_before:.1f} before, {load_after:.1f} after")
    print(json.dumps(result))


if __name__ == "__main__":
    main()

"""Benchmark of `carf export --format lerobot`: seconds per export against the exporter before issue 30 and a
floor, measured in the same run.

    python benchmarks/export.py                          # 100 successes + 100 failures x 300 steps, 64x64 JPEG
    python benchmarks/export.py --episodes 800 --repeats 1
    python benchmarks/export.py --episodes 40 --steps 150 --size 8

Four things run on the same dataset, alternating, ``--repeats`` times each (median reported):

- **export**: ``carf_data.export.lerobot.export_lerobot``, this tree;
- **old**: the same function as it was at ``--old`` (default ``a238e81``, main before issue 30): its
  ``lerobot.py``, ``lerobot_stats.py`` and ``selection.py`` are read from git history into temporary modules
  (nothing of it is kept in ``src/``): per episode, feature and dimension a 5000-bin ``np.histogram``, Pillow
  opening every frame for its size, a per-episode fold of the statistics;
- **floor**: what any exporter pays: read the exported steps and the camera table and write the same frames
  (state, action, the image bytes of every step) to one Parquet file with pyarrow, no statistics;
- **write**: pyarrow alone writing the export's own Parquet tables (data, meta/episodes, tasks, provenance), read
  back into memory beforehand: the part of an export that is writing once every number is known.

Both exports must hold the same things (``same_export``, checked after each pair): the same files, the same
numbers in each JSON file and the same table (values, types, metadata) in each Parquet file, leaving out what the
old exporter did not write (the ``carf.label_source`` column with its feature and stats, the output marker,
``meta/carf.json``). A data file's bytes are not compared: since issue 30 the export writes it from whole columns,
not one Arrow chunk per episode, so its pages can fall elsewhere. Printed: each time, the ratios old / export (the
speed-up; issue 30's target is >= 5 at 800 episodes), export / floor and export / write, and the machine's load
average (``os.getloadavg``) before and after: the machine is shared, so only ratios from one run mean anything.
With and without the camera.

Measured 2026-12-18, 800 episodes (2 cores shared with ~8 developers, load 8-26): old/export 12.2x with the
camera, 4.2x without (the files compared byte for byte, before label_source). After the second pass, the same day,
``--data DIR --camera no --repeats 1`` on the same 800-episode dataset (docs/scale.md, "Fast paths"):

    camera no : export 26.09 s (3789 episodes, 168000 frames, 6,439 frames/s), floor 3.47 s, export/floor 7.5x, pyarrow writing the export's tables 5.65 s, export/write 4.6x; old 667.11 s, old/export 25.6x (the same export); load 13.6 -> 18.5 (1-min), 13.3 -> 16.2 (5-min)

With the camera, 2026-12-25, ``--data DIR --camera yes --repeats 1`` on an 800-episode dataset, a quiet machine:

    camera yes: export 15.53 s (3789 episodes, 168000 frames, 10,816 frames/s), floor 0.37 s, export/floor 41.6x, pyarrow writing the export's tables 0.25 s, export/write 63.4x; old 92.02 s, old/export 5.9x (the same export); load 0.5 -> 0.9 (1-min), 0.9 -> 0.9 (5-min)
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from carf_data.core import schema as S  # noqa: E402
from carf_data.export.lerobot import ExportConfig, export_lerobot  # noqa: E402


def make(path: Path, episodes: int, steps: int, size: int):
    import dataset_factory
    from export_factory import make_scored

    small = dataset_factory.tiny_jpeg
    dataset_factory.tiny_jpeg = lambda value, size_=size: small(value, size_)  # the camera's image size
    try:
        return make_scored(path, n_success=episodes // 2, n_failed=episodes - episodes // 2, num_steps=steps,
                           changes=(steps // 2,), camera_every=1)
    finally:
        dataset_factory.tiny_jpeg = small


def old_exporter(rev: str) -> types.ModuleType:
    """``carf_data/export/lerobot.py`` as it was at ``rev``, with that revision's stats and selection modules."""
    def load(name: str, rel: str, replace: dict[str, str]) -> types.ModuleType:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:src/carf_data/export/{rel}"], check=True,
                             capture_output=True, text=True).stdout
        for a, b in replace.items():
            assert a in src, f"{rel} at {rev} has no {a!r}"
            src = src.replace(a, b)
        mod = types.ModuleType(name)
        mod.__file__ = f"{rev}:{rel}"
        sys.modules[name] = mod
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)
        return mod

    load("_old_lerobot_stats", "lerobot_stats.py", {})
    load("_old_selection", "selection.py", {})
    return load("_old_lerobot", "lerobot.py", {
        "from carf_data.export import lerobot_stats as stats\n": "import _old_lerobot_stats as stats\n",
        "from carf_data.export import selection\n": "import _old_selection as selection\n"})


def baseline(ds, out: Path, camera: bool) -> float:
    t0 = time.perf_counter()
    st = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP, S.STATE, S.ACTION])
    if camera:
        fr = ds.read(S.frames_table("front"), [S.EPISODE_ID, S.STEP, S.IMAGE])
        st = st.join(fr, on=[S.EPISODE_ID, S.STEP], how="left")
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(st.to_arrow(), out / "frames.parquet", compression="snappy")
    return time.perf_counter() - t0


def write_floor(out: Path, tmp: Path) -> float:
    """Seconds pyarrow alone takes to write the export's own Parquet tables (data, meta/episodes, tasks, ...),
    already in memory, with the export's compression: what is left of an export once every number is known."""
    tables = {p.relative_to(out): pq.read_table(p) for p in out.rglob("*.parquet")}
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    for rel, table in tables.items():
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, tmp / rel, compression="snappy")
    return time.perf_counter() - t0


LABEL_SOURCE = "carf.label_source"  # added to the export after the old exporter (a238e81): left out of the check
PLACEMENT = ("data/chunk_index", "data/file_index")  # meta/episodes' columns naming the data file of an episode


def _without_label_source(obj):
    if isinstance(obj, dict):
        return {k: _without_label_source(v) for k, v in obj.items() if LABEL_SOURCE not in k}
    if isinstance(obj, list):
        return [_without_label_source(v) for v in obj]
    return obj


def _table(path: Path, drop: bool):
    import json

    t = pq.read_table(path)
    meta = dict(t.schema.metadata or {})
    if drop:
        t = t.drop_columns([c for c in t.column_names if LABEL_SOURCE in c])
        if b"huggingface" in meta:
            meta[b"huggingface"] = json.dumps(_without_label_source(json.loads(meta[b"huggingface"])))
    return t.replace_schema_metadata(None), {k: json.loads(v) if k == b"huggingface" else v for k, v in meta.items()}


def same_export(new: Path, old: Path) -> str | None:
    """None when the two exports hold the same things, else what differs. The same files; each JSON file the same
    numbers (floats exactly) and each Parquet file the same table (values, types, metadata), leaving out what the
    old exporter did not write: the ``carf.label_source`` column with its feature and stats, the output marker
    ``.carf-output.json``, and ``meta/carf.json`` (the source folder, the label-source codes). Whether a Parquet
    file's pages fall in the same places is not compared (the export writes each data file from whole columns).
    Nor is where a data file ends: the ``carf.label_source`` column counts towards the 100 MB a data file may hold,
    so with the camera an episode can fall in the next file. The data files are compared as one table, in order,
    and meta/episodes without the columns that place an episode in a file (PLACEMENT)."""
    import json

    import pyarrow as pa

    skip = {".carf-output.json", "carf.json"}
    fn = {p.relative_to(new) for p in new.rglob("*") if p.is_file() and p.name not in skip}
    fo = {p.relative_to(old) for p in old.rglob("*") if p.is_file() and p.name not in skip}
    if fn != fo:
        return f"files {sorted(map(str, fn ^ fo))}"
    drop = LABEL_SOURCE not in (old / "meta/info.json").read_text()
    data = sorted(r for r in fn if r.parts[0] == "data" and r.suffix == ".parquet")
    parts_new = [_table(new / r, drop) for r in data]
    parts_old = [_table(old / r, False) for r in data]
    if not (pa.concat_tables([t for t, _ in parts_new]).equals(pa.concat_tables([t for t, _ in parts_old]))
            and [m for _, m in parts_new] == [m for _, m in parts_old]):
        return "the data files (as one table)"
    for rel in sorted(fn - set(data)):
        if rel.suffix == ".json":
            a = json.loads((new / rel).read_text())
            if (_without_label_source(a) if drop else a) != json.loads((old / rel).read_text()):
                return str(rel)
        elif rel.suffix == ".parquet":
            (ta, ma), (tb, mb) = _table(new / rel, drop), _table(old / rel, False)
            if rel.parts[:2] == ("meta", "episodes"):
                ta, tb = (t.drop_columns([c for c in PLACEMENT if c in t.column_names]) for t in (ta, tb))
            if not (ta.equals(tb) and ma == mb):
                return str(rel)
        elif (new / rel).read_bytes() != (old / rel).read_bytes():
            return str(rel)
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=64, help="camera image side in pixels")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--old", default="a238e81", help="the git revision of the exporter to compare with")
    ap.add_argument("--no-old", action="store_true", help="skip the old exporter (it takes ~10x as long)")
    ap.add_argument("--camera", choices=("both", "yes", "no"), default="both", help="export with the camera, "
                    "without it, or both (in that order)")
    ap.add_argument("--data", type=Path, help="keep the scored dataset here (made when absent, reused when present: "
                                               "its size is the one it was made with)")
    args = ap.parse_args()
    old = None if args.no_old else old_exporter(args.old)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        if args.data is not None and (args.data / "carf.json").exists():
            from carf_data.core.store import Dataset

            ds = Dataset.open(args.data)
            print(f"dataset: {args.data} (made earlier; {len(ds.read(S.EPISODES))} episodes)", flush=True)
        else:
            ds = make(args.data or tmp / "ds", args.episodes, args.steps, args.size)
            print(f"dataset: {args.episodes} episodes x {args.steps} steps, {args.size}x{args.size} JPEG per step, "
                  f"scored in {time.perf_counter() - t0:.1f} s", flush=True)
        for camera in {"both": (True, False), "yes": (True,), "no": (False,)}[args.camera]:
            times: dict[str, list[float]] = {"export": [], "old": [], "floor": [], "write": []}
            load0 = os.getloadavg()
            for _ in range(args.repeats):
                shutil.rmtree(tmp / "out", ignore_errors=True)
                t = time.perf_counter()
                r = export_lerobot(ds, tmp / "out", ExportConfig(cameras=None if camera else ()))
                times["export"].append(time.perf_counter() - t)
                if old is not None:
                    shutil.rmtree(tmp / "out_old", ignore_errors=True)
                    t = time.perf_counter()
                    old.export_lerobot(ds, tmp / "out_old", old.ExportConfig(cameras=None if camera else ()))
                    times["old"].append(time.perf_counter() - t)
                    differs = same_export(tmp / "out", tmp / "out_old")
                    if differs:
                        raise SystemExit(f"the two exports differ: {differs}")
                shutil.rmtree(tmp / "base", ignore_errors=True)
                times["floor"].append(baseline(ds, tmp / "base", camera))
                times["write"].append(write_floor(tmp / "out", tmp / "write"))
            load1 = os.getloadavg()
            e, b, w = (float(np.median(times[k])) for k in ("export", "floor", "write"))
            line = (f"camera {'yes' if camera else 'no '}: export {e:.2f} s ({r.episodes} episodes, {r.frames} frames, "
                    f"{r.frames / e:,.0f} frames/s), floor {b:.2f} s, export/floor {e / b:.1f}x, pyarrow writing "
                    f"the export's tables {w:.2f} s, export/write {e / w:.1f}x")
            if times["old"]:
                o = float(np.median(times["old"]))
                line += f"; old {o:.2f} s, old/export {o / e:.1f}x (the same export)"
            print(f"{line}; load {load0[0]:.1f} -> {load1[0]:.1f} (1-min), {load0[1]:.1f} -> {load1[1]:.1f} (5-min)",
                  flush=True)


if __name__ == "__main__":
    main()

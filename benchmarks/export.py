"""Benchmark of `carf export --format lerobot`: seconds per export against the exporter before issue 30 and a
floor, measured in the same run.

    python benchmarks/export.py                          # 100 successes + 100 failures x 300 steps, 64x64 JPEG
    python benchmarks/export.py --episodes 800 --repeats 1
    python benchmarks/export.py --episodes 40 --steps 150 --size 8

Three things run on the same dataset, alternating, ``--repeats`` times each (median reported):

- **export**: ``carf_data.export.lerobot.export_lerobot``, this tree;
- **old**: the same function as it was at ``--old`` (default ``a238e81``, main before issue 30): its
  ``lerobot.py``, ``lerobot_stats.py`` and ``selection.py`` are read from git history into temporary modules
  (nothing of it is kept in ``src/``): per episode, feature and dimension a 5000-bin ``np.histogram``, Pillow
  opening every frame for its size, a per-episode fold of the statistics;
- **floor**: what any exporter pays: read the exported steps and the camera table and write the same frames
  (state, action, the image bytes of every step) to one Parquet file with pyarrow, no statistics.

Both exports must write the same files, byte for byte (checked after each pair). Printed: each time, the ratios
old / export (the speed-up; issue 30's target is >= 5 at 800 episodes) and export / floor, and the machine's load
average (``os.getloadavg``) before and after: the machine is shared, so only ratios from one run mean anything.
With and without the camera.

Measured 2026-12-18, 800 episodes (2 cores shared with ~8 developers, load 8-26): old/export 12.2x with the
camera, 4.2x without; the same files both ways (docs/scale.md, "Fast paths").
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


def same_files(a: Path, b: Path) -> bool:
    fa = {p.relative_to(a): p.read_bytes() for p in a.rglob("*") if p.is_file() and p.name != "carf.json"}
    fb = {p.relative_to(b): p.read_bytes() for p in b.rglob("*") if p.is_file() and p.name != "carf.json"}
    return fa == fb  # meta/carf.json names the source folder only, identical too


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=64, help="camera image side in pixels")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--old", default="a238e81", help="the git revision of the exporter to compare with")
    ap.add_argument("--no-old", action="store_true", help="skip the old exporter (it takes ~10x as long)")
    args = ap.parse_args()
    old = None if args.no_old else old_exporter(args.old)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        ds = make(tmp / "ds", args.episodes, args.steps, args.size)
        print(f"dataset: {args.episodes} episodes x {args.steps} steps, {args.size}x{args.size} JPEG per step, "
              f"scored in {time.perf_counter() - t0:.1f} s", flush=True)
        for camera in (True, False):
            times: dict[str, list[float]] = {"export": [], "old": [], "floor": []}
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
                    if not same_files(tmp / "out", tmp / "out_old"):
                        raise SystemExit("the two exports differ")
                shutil.rmtree(tmp / "base", ignore_errors=True)
                times["floor"].append(baseline(ds, tmp / "base", camera))
            load1 = os.getloadavg()
            e, b = float(np.median(times["export"])), float(np.median(times["floor"]))
            line = (f"camera {'yes' if camera else 'no '}: export {e:.2f} s ({r.episodes} episodes, {r.frames} frames, "
                    f"{r.frames / e:,.0f} frames/s), floor {b:.2f} s, export/floor {e / b:.1f}x")
            if times["old"]:
                o = float(np.median(times["old"]))
                line += f"; old {o:.2f} s, old/export {o / e:.1f}x (same files)"
            print(f"{line}; load {load0[0]:.1f} -> {load1[0]:.1f} (1-min), {load0[1]:.1f} -> {load1[1]:.1f} (5-min)",
                  flush=True)


if __name__ == "__main__":
    main()

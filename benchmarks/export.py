"""Benchmark of `carf export --format lerobot`: seconds per export against a baseline measured in the same run.

    python benchmarks/export.py                          # 100 successes + 100 failures x 300 steps, 64x64 JPEG
    python benchmarks/export.py --episodes 40 --steps 150 --size 8

The baseline is the floor any exporter pays: read the exported steps and the camera table and write the same
frames (state, action, the image bytes of every step) to one Parquet file with pyarrow, no statistics. The
ratio export / baseline is the price of LeRobot's layout: per-episode statistics (histogram quantiles of every
feature, ~100 images decoded per episode and camera, as LeRobot computes them), the per-image size check and
the episode metadata. Reported with and without the camera.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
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


def baseline(ds, out: Path, camera: bool) -> float:
    t0 = time.perf_counter()
    st = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP, S.STATE, S.ACTION])
    if camera:
        fr = ds.read(S.frames_table("front"), [S.EPISODE_ID, S.STEP, S.IMAGE])
        st = st.join(fr, on=[S.EPISODE_ID, S.STEP], how="left")
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(st.to_arrow(), out / "frames.parquet", compression="snappy")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=64, help="camera image side in pixels")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        ds = make(tmp / "ds", args.episodes, args.steps, args.size)
        print(f"dataset: {args.episodes} episodes x {args.steps} steps, {args.size}x{args.size} JPEG per step, "
              f"scored in {time.perf_counter() - t0:.1f} s")
        for camera in (True, False):
            exp, base = [], []
            for _ in range(args.repeats):
                shutil.rmtree(tmp / "out", ignore_errors=True)
                t = time.perf_counter()
                r = export_lerobot(ds, tmp / "out", ExportConfig(cameras=None if camera else ()))
                exp.append(time.perf_counter() - t)
                shutil.rmtree(tmp / "base", ignore_errors=True)
                base.append(baseline(ds, tmp / "base", camera))
            e, b = float(np.median(exp)), float(np.median(base))
            print(f"camera {'yes' if camera else 'no '}: export {e:.2f} s ({r.episodes} episodes, {r.frames} frames, "
                  f"{r.frames / e:,.0f} frames/s), baseline {b:.2f} s, ratio {e / b:.1f}x")


if __name__ == "__main__":
    main()

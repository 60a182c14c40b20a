"""Start-up of the `carf` command: `carf --help` and a one-episode `carf view --rrd`, against another revision.

    python benchmarks/startup.py                     # this tree against a238e81 (main before issue 30)
    python benchmarks/startup.py --against HEAD~3 --runs 7

Each command runs ``--runs`` times in a fresh interpreter, this tree and the other revision alternating (the
other revision's ``src/`` and ``cli/`` are exported with ``git archive`` into a temporary folder and put first on
``PYTHONPATH``, so the same interpreter and packages run both); the median wall time of each is printed with the
machine's load average (``os.getloadavg``), and the modules of torch, rerun, matplotlib and polars each imports.
The one-episode view is of a 4-episode scored dataset built by ``tests/export_factory.py``.

Measured 2026-12-18 (2 cores shared with ~8 developers, load 12-18): `carf --help` 0.55 of a238e81's time,
the one-episode view 0.92 (docs/scale.md, "Fast paths").
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

HEAVY = ("torch", "rerun", "matplotlib", "polars")
_PROBE = ("import sys, runpy; sys.argv = ['carf'] + sys.argv[1:]\n"
          "try:\n    runpy.run_module('carf_cli.app', run_name='__main__')\n"
          "except SystemExit:\n    pass\n"
          f"sys.stderr.write('HEAVY ' + ' '.join(m for m in {HEAVY!r} if m in sys.modules) + '\\n')")


def export_revision(rev: str, into: Path) -> Path:
    """``src/`` and ``cli/`` of ``rev`` under ``into``, importable (``carf_cli`` is the ``cli`` folder)."""
    into.mkdir(parents=True)
    archive = into / "rev.tar"
    with open(archive, "wb") as f:
        subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src", "cli"], stdout=f, check=True)
    with tarfile.open(archive) as t:
        t.extractall(into, filter="data")
    (into / "pkgs").mkdir()
    os.symlink(into / "cli", into / "pkgs" / "carf_cli")
    return into


def run(args: list[str], tree: Path | None) -> tuple[float, str]:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(tree / "src"), str(tree / "pkgs")])
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _PROBE, *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    heavy = [ln for ln in p.stderr.splitlines() if ln.startswith("HEAVY")]
    if p.returncode != 0 or not heavy:
        raise SystemExit(f"`carf {' '.join(args)}` failed: {p.stderr[-2000:]}")
    return wall, heavy[-1][6:] or "(none)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", default="a238e81", help="the git revision to compare with")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = export_revision(args.against, tmp / "old")
        from export_factory import make_scored

        ds = make_scored(tmp / "ds", n_success=2, n_failed=2, num_steps=60, changes=(30,))
        commands = {"--help": ["--help"],
                    "view, 1 episode": ["view", str(ds.path), "--rrd", str(tmp / "rrd"), "--episode", "failure/ep_002"]}
        for name, cmd in commands.items():
            times: dict[str, list[float]] = {"this tree": [], args.against: []}
            heavy = {}
            load0 = os.getloadavg()[0]
            for _ in range(args.runs):
                for label, tree in (("this tree", None), (args.against, old)):
                    shutil.rmtree(tmp / "rrd", ignore_errors=True)
                    wall, heavy[label] = run(cmd, tree)
                    times[label].append(wall)
            load1 = os.getloadavg()[0]
            new, base = sorted(times["this tree"])[len(times["this tree"]) // 2], sorted(times[args.against])[args.runs // 2]
            print(f"carf {name}: this tree {new:.2f} s (imports {heavy['this tree']}), {args.against} {base:.2f} s "
                  f"(imports {heavy[args.against]}), ratio {new / base:.2f}; median of {args.runs}, "
                  f"load {load0:.1f} -> {load1:.1f}")


if __name__ == "__main__":
    main()

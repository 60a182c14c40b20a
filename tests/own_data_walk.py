"""Walk the README's "Your own recordings" on the three kinds of data of issue 24 and write the transcript
to docs/own-data.md: the commands and what they print, as they ran (nothing typed by hand).

    python tests/own_data_walk.py [WORKDIR]     # default: a temporary folder

The recordings come from tests/own_data_fixtures.py (mcap's writer, h5py); the edits a user makes to the
draft are scripted here and shown as the lines changed. Takes a few minutes on two cores.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from own_data_fixtures import write_franka_mcap, write_lift_hdf5, write_sidecar  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HEAD, TAIL = 14, 26  # lines of a long output kept from its start and its end (warnings and notices come last)


def run(cwd: Path, cmd: str, out: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "100", "NO_COLOR": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run(shlex.split(cmd), cwd=cwd, capture_output=True, text=True, env=env, timeout=1200)
    lines = (res.stdout + res.stderr).rstrip().splitlines()
    shown = lines if len(lines) <= HEAD + TAIL else \
        lines[:HEAD] + [f"[... {len(lines) - HEAD - TAIL} lines left out]"] + lines[-TAIL:]
    out += ["```console", f"$ {cmd}", *shown] + ([f"[exit status {res.returncode}]"] if res.returncode else []) + ["```", ""]
    return res


def edit(path: Path, changes: list[tuple[str, str]], out: list[str], why: str) -> None:
    """Apply regex replacements to a draft, and show the lines as they were and as they are."""
    text = path.read_text()
    shown = []
    for pattern, new in changes:
        m = re.search(pattern, text, re.M)
        if m is None:
            raise SystemExit(f"{path}: no line matches {pattern!r}")
        shown += [f"- {line}" for line in m.group(0).splitlines()] + [f"+ {line}" for line in new.splitlines()]
        text = text[:m.start()] + new + text[m.end():]
    path.write_text(text)
    out += [f"{why}:", "", "```diff", *shown, "```", ""]


def franka(work: Path, out: list[str]) -> None:
    rec = work / "teleop"
    for i in range(4):
        write_franka_mcap(rec / f"episode_{i}.mcap", ep=i)
    out += ["## 1. Four Franka teleop JSON MCAPs (no failed episode)", "",
            "`/robot_state` (joint positions, all-zero velocities and efforts, `cartesian_position`, gripper), "
            "`/vr_controller` (four booleans, among them `success` and `failure`), `/action.data` float[7], and a "
            "`/tf` whose first message is stamped 0.", ""]
    run(work, "carf inspect teleop/episode_0.mcap teleop/episode_1.mcap teleop/episode_2.mcap teleop/episode_3.mcap", out)
    run(work, "carf inspect teleop/episode_0.mcap teleop/episode_1.mcap teleop/episode_2.mcap teleop/episode_3.mcap "
              "--draft-mapping franka.toml", out)
    out += ["The draft as written:", "", "```toml", *(work / "franka.toml").read_text().rstrip().splitlines(), "```", ""]
    edit(work / "franka.toml", [(r'^task = .*$', 'task = "franka_pick"'),
                                (r'^success = \["path"\]\n(.*\n){2}# all = "success".*$', 'all = "success"')], out,
         "The CHECK lines a user edits: the task's name, and the labels (every episode of this set succeeded)")
    run(work, "carf ingest teleop --out franka_ds --mapping franka.toml", out)
    run(work, "carf label franka_ds", out)
    run(work, "carf score franka_ds", out)
    run(work, "carf audit franka_ds", out)
    run(work, "carf info franka_ds --episodes", out)


def lift(work: Path, out: list[str], sidecar: bool) -> None:
    name = "lift_failed" if sidecar else "lift"
    rec = work / name
    write_lift_hdf5(rec / "lift.hdf5", n_demos=10, n=60)
    if sidecar:
        write_sidecar(rec / "labels.csv", {f"lift/demo_{i}": i not in (3, 7) for i in range(1, 11)})
        out += ["## 3. The same HDF5 with two demos marked failed in a CSV sidecar", "",
                "`lift_failed/labels.csv`: columns `episode_id, success`; `lift/demo_3` and `lift/demo_7` failed.", ""]
    else:
        out += ["## 2. A simulator's robomimic-style HDF5 of a Panda lift (10 demos, `env` = Lift)", ""]
    run(work, f"carf inspect {name}/lift.hdf5", out)
    run(work, f"carf inspect {name}/lift.hdf5 --draft-mapping {name}.toml", out)
    out += ["The draft as written:", "", "```toml", *(work / f"{name}.toml").read_text().rstrip().splitlines(), "```", ""]
    if sidecar:
        edit(work / f"{name}.toml", [(r'^all = "success".*\n(.*\n)# success = \["csv"\]\n# csv = "labels.csv"$',
                                      'success = ["csv"]\ncsv = "labels.csv"')], out,
             "The labels from the sidecar instead of `all = \"success\"`")
    ds = f"{name}_ds"
    run(work, f"carf ingest {name} --out {ds} --mapping {name}.toml", out)
    run(work, f"carf label {ds}", out)
    run(work, f"carf score {ds}", out)
    run(work, f"carf audit {ds}", out)
    run(work, f"carf view {ds} --rrd {name}_views", out)
    if not sidecar:
        run(work, f"carf view {ds} --rrd {name}_views --include-success", out)
    res = run(work, f"carf info {ds} --episodes", out)
    if sidecar:
        run(work, f"carf annotate {ds} 0000_lift_demo_3 20:40 failure_critical", out)
        run(work, f"carf annotate {ds} lift/demo_3 20:40 failure_critical --note 'drops the cube'", out)
        run(work, f"carf score {ds}", out)
        run(work, f"carf train {ds} --method carf --holdout-fraction 0.2 --out {name}_runs/carf --steps 200", out)
        run(work, f"carf eval {name}_runs/carf --dataset {ds}", out)
        run(work, f"carf export {ds} --format lerobot --out {name}_lerobot", out)
    del res


SUMMARY = """## What the walk shows (issue 24, item by item)

1. `carf view` writes the recordings of datasets whose failed episodes record no failure_step (section 3)
   and of all-success data with `--include-success` (section 2); `--screenshot` pauses at the middle of
   the g series there instead of failing.
2. The Franka draft maps `action` to `/action.data` float[7], keeps `/vr_controller`'s booleans (among
   them `success` and `failure`) out of state and action and lists the outcome-like ones under
   `[labels]`, leaves the all-zero velocities and efforts out of `state` with the reason, offers
   `cartesian_position[0:3]` as `ee_pos` (a CHECK), and names the evidence of every field.
3. On all-success data `carf score` and `carf audit` say there is no failed episode and what that leaves
   them able to tell, and give held-out recall and false alarm with the number of samples and a Wilson
   interval.
4. The HDF5's `env` attribute is the task (`task = "Lift"` in the draft, and read by ingest); the MCAP
   draft has a `task =` CHECK line; `carf export` runs to the end.
5. `carf info DS --episodes` lists the ids; `carf annotate` given the viewer's recording name says which
   id it stands for.
6. At 80 / 100 columns topic names, field paths and the audit's headers are whole; four files with the
   same topics are one table.
7. `--help` shows flags without a value, arguments in capitals and one default style
   (`tests/test_cli_conventions.py`).
8. `carf inspect` flags the constant fields and the `/tf` topic stamped 0; ingest warns about an episode
   whose whole action or state is constant.

9. A policy trained on these recordings is evaluated offline: `carf train DS --holdout-fraction 0.2`
   leaves a fifth of the successful and of the failed episodes out, and `carf eval RUN --dataset DS`
   gives the action RMSE on them and, on the failed ones, the RMSE at failure-critical vs progressive
   chunks (docs/method.md, "Offline evaluation on recorded episodes": what it does and does not predict);
   section 3 trains with `--holdout-fraction 0.2` and runs `carf eval RUN --dataset DS` (10 demos, 200
   steps: a smoke run of the commands, not a policy worth measuring).
"""


def main() -> None:
    work = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="carf-own-data-"))
    work.mkdir(parents=True, exist_ok=True)
    out = ["# Your own recordings, walked through (issue 24)", "",
           "The README's \"Your own recordings\" section run on three kinds of data a new user brings, as "
           "`tests/own_data_walk.py` ran it (files written by `tests/own_data_fixtures.py` with mcap's writer and "
           "h5py; every output below is pasted by that script, at 100 columns, long outputs cut at "
           f"their first {HEAD} and last {TAIL} lines). `carf view` is run with `--rrd` (no display here), and "
           "`--screenshot` needs a Vulkan driver, which the walk does not assume (`tests/test_viewer.py` checks the "
           "step it pauses at on a dataset without a failure_step, and takes a real screenshot where "
           "`mesa-vulkan-drivers` is installed). Regenerate: `python tests/own_data_walk.py`.", "",
           "The mappings below, as this walk wrote them, name no objects (`[fields] objects`), so `carf label` makes "
           "the paper's gripper flips only and `carf score` observes state and gripper; a mapping that names the "
           "objects gets carf's default, `flip,object_offset` with the object-aware state ([method.md](method.md) "
           "§2.7; `carf label --kinds flip` keeps the paper's setup).", ""]
    franka(work, out)
    lift(work, out, sidecar=False)
    lift(work, out, sidecar=True)
    out.append(SUMMARY)
    text = "\n".join(out).replace(str(work) + "/", "").replace(str(work), ".") + "\n"
    (ROOT / "docs" / "own-data.md").write_text(text)
    print(f"wrote {ROOT / 'docs' / 'own-data.md'} (work folder {work})")


if __name__ == "__main__":
    main()

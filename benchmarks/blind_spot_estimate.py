"""The estimated blind spot (`carf score`, issue 27) checked against the recorded failure steps.

Per task, small `carf sim record` datasets (continue mode, no camera; successes, injected failures of
every mode, natural failures) are ingested once; per set of synthetic kinds, a copy is relabelled and
scored with the defaults (`carf_data.score.stage.score_dataset`, which estimates the blind spot by
holding out each kind in turn). The truth is what the estimate stands in for: the post-failure
progressive rate of the scorer in use over the real failures' recorded ``failure_step``
(``failure_position``; the scorer never trained on a real failure). Printed per (task, kinds): the
estimate, the truth (all modes, and the worst mode), each held-out kind's rate, and the cost (seconds
of the scorer in use, seconds of the K held-out scorers).

    python benchmarks/blind_spot_estimate.py [--work /tmp/blind_spot_estimate] [--tasks pick_lift,pick_place]
                                             [--kinds action_kinds,object_offset,all] [--epochs 3]

Recordings and ingested datasets are cached under --work (delete it to re-record). The JSON of every
row is written to --work/results.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import torch
from machine import machine_line  # benchmarks/machine.py (run as python benchmarks/X.py)

from carf_data.core.store import Dataset
from carf_data.label import synthetic_kinds as SK
from carf_data.label.stage import LabelConfig, label_dataset
from carf_data.score import blind_spot as bs
from carf_data.score import failure_position as fp
from carf_data.score.stage import ScoreConfig, score_dataset

# Episodes per task: successes, injected failures (split over the task's modes), natural failures, seed.
RECORD = {"pick_lift": (24, 16, 6, 1000), "pick_place": (24, 20, 6, 2000), "sequence": (16, 20, 6, 3000)}
ACTIONS = (SK.FLIP, SK.ACTION_OFFSET, SK.TIME_SHIFT, SK.REPLAY)
KIND_SETS = {  # name -> kinds (object_offset takes the objects the recording's mapping names)
    "action_kinds": ACTIONS,
    "object_offset": (SK.FLIP, SK.OBJECT_OFFSET),
    "all": ACTIONS + (SK.OBJECT_OFFSET,),
}


def _carf(*args: str) -> None:
    carf = Path(sys.executable).with_name("carf")  # the console script of this environment
    subprocess.run([str(carf), *args], check=True, stdout=subprocess.DEVNULL)


def prepare(work: Path, task: str) -> Path:
    rec, base = work / "rec" / task, work / "ingested" / task
    n_ok, n_fail, n_natural, seed = RECORD[task]
    if not (rec / "mapping.toml").is_file():
        _carf("sim", "record", "--task", task, "--success", str(n_ok), "--failures", str(n_fail), "--natural",
              str(n_natural), "--seed", str(seed), "--no-images", "--out", str(rec))
    if not (base / "carf.json").is_file():
        _carf("ingest", str(rec), "--mapping", str(rec / "mapping.toml"), "--out", str(base))
    return base


def run(base: Path, work: Path, task: str, name: str, epochs: int) -> dict:
    path = work / "runs" / task / f"{name}_e{epochs}"
    if path.exists():
        shutil.rmtree(path)
    shutil.copytree(base, path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        label_dataset(Dataset.open(path), LabelConfig(kinds=KIND_SETS[name]))  # objects: from the mapping
    r = score_dataset(Dataset.open(path), ScoreConfig(blind_spot_epochs=epochs))
    est = r.metrics[bs.KEY]
    modes = {m: v[fp.AFTER][fp.S.PROGRESSIVE] for m, v in (r.failure_position or {}).get("modes", {}).items()
             if fp.AFTER in v and m != fp.ALL_MODES}
    worst = max(modes.items(), key=lambda kv: kv[1]) if modes else (None, None)
    return {"task": task, "kinds": name, "epochs": epochs, "estimate": est.get(bs.ESTIMATE),
            "per_kind": {k: v[fp.S.PROGRESSIVE] for k, v in est.get("kinds", {}).items()},
            "truth": (r.failure_position or {}).get(fp.HEADLINE), "truth_modes": modes, "worst_mode": worst[0],
            "worst_truth": worst[1], "train_seconds": r.metrics.get("train_seconds"),
            "blind_spot_seconds": est.get("seconds"), "false_alarm": r.metrics.get("false_alarm")}


def _f(v, d: int = 2) -> str:
    return "–" if v is None else f"{v:.{d}f}"


def report(rows: list[dict]) -> str:
    lines = ["| task | kinds | estimated blind spot (held-out kinds) | truth: post-failure progressive, all modes | "
             "worst mode | per held-out kind | scorer s | K held-out scorers s (epochs) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        per = ", ".join(f"{k} {_f(v)}" for k, v in r["per_kind"].items())
        lines.append(f"| {r['task']} | {r['kinds']} | {_f(r['estimate'], 3)} | {_f(r['truth'], 3)} | "
                     f"{r['worst_mode']} {_f(r['worst_truth'])} | {per} | {_f(r['train_seconds'], 1)} | "
                     f"{_f(r['blind_spot_seconds'], 1)} ({r['epochs']}) |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/blind_spot_estimate"))
    ap.add_argument("--tasks", default="pick_lift,pick_place")
    ap.add_argument("--kinds", default=",".join(KIND_SETS))
    ap.add_argument("--epochs", default=str(bs.EPOCHS), help="comma-separated held-out scorer epochs to compare")
    args = ap.parse_args()
    print(machine_line(), flush=True)
    torch.set_num_threads(1)
    rows = []
    for task in args.tasks.split(","):
        base = prepare(args.work, task)
        for name in args.kinds.split(","):
            for epochs in (int(e) for e in args.epochs.split(",")):
                rows.append(run(base, args.work, task, name, epochs))
                print(report(rows[-1:]).splitlines()[-1], flush=True)
    (args.work / "results.json").write_text(json.dumps(rows, indent=1))
    print(report(rows))


if __name__ == "__main__":
    main()

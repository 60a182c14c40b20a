"""The scorer's blind spot (issue 16) and its remedies, measured on held-out failures.

For each task (pick_lift, pick_place, sequence) the script records successful episodes, failures
of every injected mode and natural failures of a near-miss expert with `carf sim record` (continue
mode, `--natural`; camera frames 96 x 96 at 10 Hz), ingests them once, and then, per
remedy, relabels a copy (`carf_data.label.stage.label_dataset`) and scores it with the default thresholds
(`carf_data.score.stage.score_dataset`), then audits it (`carf_data.audit.stage.audit_dataset`). The scorer
never sees a real failure: every failed episode is held out, and its recorded ``failure_step`` is
the truth. Reported per remedy, relative to the baseline (flips only) measured in the same run:

- post-failure progressive rate (``failure_position``): all modes, per mode, and pooled over the
  *held-out modes* (every (task, mode) except pick_lift / offset, the case the remedies were designed
  on, as measured in the issue);
- failure-critical recall per mode (first failure-critical chunk within H steps of the failure step);
- false alarms on the held-out successful episodes (g <= tau2; the audit's budget is 0.05), and the
  progressive false alarm of held-out chunks;
- the same post-failure rate at the pair `carf audit` recommends;
- scorer training time (seconds, on this machine, in this run).

Remedies (REMEDIES below): the paper's flips (baseline); the action kinds of `carf label --kinds`;
object_offset (shifts of 1-3 spreads); the object-aware state (`carf score --object-state`); both; object_offset
with smaller shifts too (SHIFTS, `carf label --object-shift`: wide_offset, 0.25-3, alone and with the object
state, carf's default where the mapping names the objects, issue 27; near_offset+state, 0.25-1); all of them;
all five kinds without the object state (all_kinds); the camera encoder (`carf score --camera front`) alone and with all the others. Every remedy names its
kinds and object state explicitly, so the defaults of `carf label` / `carf score` do not enter.

    python benchmarks/blind_spot.py [--work /tmp/blind_spot] [--tasks pick_lift,pick_place,sequence,sample]
                                    [--remedies baseline,...] [--seeds 0] [--small] [--no-images]
                                    [--no-blind-spot]

``--tasks metaworld/pick-place-v3`` (METAWORLD; run from the MetaWorld environment, `.ci/metaworld`'s
``.venv-metaworld``) adds MetaWorld's pick-place with its injected modes (no natural failures: MetaWorld's
reactive policies record no failure step for them); merge its results.json with the others' (--merge).
``--small`` records fewer episodes (RECORD_SMALL) without camera frames (no camera remedies then);
``--no-images`` records RECORD's episodes without camera frames (the same episodes, no camera remedies);
the task ``sample`` is the bundled sample (``samples/``, ingested with ``samples/mapping.toml``), reported
beside the tasks but left out of the all-task summary. The objects are the ones each recording's mapping
names (``[fields] objects``), as `carf label` takes them by default. ``--no-blind-spot`` skips the
estimated blind spot (K extra scorers per run).

Recordings and ingested datasets are cached under --work (delete it to re-record). The tasks are
independent: run them side by side with one --work each and print one report with --merge.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from carf_data.audit.stage import AuditConfig, audit_dataset
from carf_data.core.store import Dataset
from carf_data.label import synthetic_kinds as SK
from carf_data.label.stage import LabelConfig, label_dataset
from carf_data.score import failure_position as fp
from carf_data.score.config import ScorerConfig
from carf_data.score.stage import ScoreConfig, score_dataset

# Episodes per task: successes, injected failures (split evenly over the task's modes by the recorder),
# natural failures (a near-miss expert's own, `--natural`), seed.
RECORD = {"pick_lift": (40, 30, 10, 1000), "pick_place": (30, 30, 10, 2000), "sequence": (20, 24, 8, 3000)}
# MetaWorld (its own environment: mujoco 3.3.0, `.ci/metaworld`): injected modes only, since its reactive policies'
# natural failures record no failure step to measure against. Run it from that environment with --tasks.
METAWORLD = {"metaworld/pick-place-v3": (30, 24, 0, 4000)}
RECORD_SMALL = {"pick_lift": (24, 16, 6, 1000), "pick_place": (24, 20, 6, 2000), "sequence": (16, 20, 6, 3000)}
SAMPLE = "sample"  # the bundled sample (pick_lift, 40 successes, 16 failures with their failure steps)
SAMPLES = Path(__file__).resolve().parents[1] / "samples"
BUDGET = AuditConfig().false_alarm_budget  # carf audit's default false-alarm budget
DESIGN = {("pick_lift", "offset")}  # the case the remedies were designed on; every other (task, mode) is held out
ACTIONS = (SK.FLIP, SK.ACTION_OFFSET, SK.TIME_SHIFT, SK.REPLAY)
CAMERA = "front"  # the sim's camera (96 x 96 JPEG at 10 Hz)
# remedy -> (synthetic kinds, object-aware state, camera)
REMEDIES = {
    "baseline": ((SK.FLIP,), False, None),
    "action_kinds": (ACTIONS, False, None),
    "object_offset": ((SK.FLIP, SK.OBJECT_OFFSET), False, None),
    "object_state": ((SK.FLIP,), True, None),
    "object_offset+state": ((SK.FLIP, SK.OBJECT_OFFSET), True, None),
    "all": (ACTIONS + (SK.OBJECT_OFFSET,), True, None),
    "all_kinds": (ACTIONS + (SK.OBJECT_OFFSET,), False, None),
    "wide_offset": ((SK.FLIP, SK.OBJECT_OFFSET), False, None),
    "wide_offset+state": ((SK.FLIP, SK.OBJECT_OFFSET), True, None),
    "near_offset+state": ((SK.FLIP, SK.OBJECT_OFFSET), True, None),
    "camera": ((SK.FLIP,), False, CAMERA),
    "all+camera": (ACTIONS + (SK.OBJECT_OFFSET,), True, CAMERA),
}

# remedy -> object_offset's shift (carf label --object-shift), in spreads; every other remedy keeps the 1-3 it was
# measured with (LEGACY_OBJECT_SHIFT), so that no default enters. wide_offset+state is carf's default since issue 27
# item 5 (0.25-3: smaller shifts too, for misses of a few cm); near_offset+state the smaller shifts alone.
SHIFTS = {"wide_offset": (0.25, 3.0), "wide_offset+state": (0.25, 3.0), "near_offset+state": (0.25, 1.0)}


def _folder(task: str) -> str:
    """A task's folder under --work ("metaworld/pick-place-v3" -> "metaworld+pick-place-v3")."""
    return task.replace("/", "+")


def _carf(*args: str) -> None:
    carf = Path(sys.executable).with_name("carf")  # the console script of this environment
    subprocess.run([str(carf), *args], check=True, stdout=subprocess.DEVNULL)


def prepare(work: Path, task: str, small: bool = False, images: bool = True) -> Path:
    """Record (once) and ingest (once) a task's episodes; returns the ingested dataset folder."""
    rec, base = work / "rec" / _folder(task), work / "ingested" / _folder(task)
    if task == SAMPLE:
        rec = SAMPLES
    elif not (rec / "mapping.toml").is_file():
        n_ok, n_fail, n_natural, seed = {**RECORD, **METAWORLD, **(RECORD_SMALL if small else {})}[task]
        _carf("sim", "record", "--task", task, "--success", str(n_ok), "--failures", str(n_fail), "--natural",
              str(n_natural), "--seed", str(seed), *(["--no-images"] if small or not images else []), "--out", str(rec))
    if not (base / "carf.json").is_file():
        _carf("ingest", str(rec), "--mapping", str(rec / "mapping.toml"), "--out", str(base))
    return base


def run(base: Path, work: Path, task: str, remedy: str, seed: int, blind_spot: bool = True) -> dict:
    kinds, object_state, cam = REMEDIES[remedy]
    path = work / "runs" / _folder(task) / f"{remedy}_s{seed}"
    if path.exists():
        shutil.rmtree(path)
    shutil.copytree(base, path)
    ds = Dataset.open(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # kinds and object state given explicitly (not the defaults); objects: those the mapping names
        label_dataset(ds, LabelConfig(kinds=kinds, object_shift=SHIFTS.get(remedy, SK.LEGACY_OBJECT_SHIFT)))
    ds = Dataset.open(path)
    r = score_dataset(ds, ScoreConfig(scorer=replace(ScorerConfig(), seed=seed), object_state=object_state,
                                      camera=cam, blind_spot=blind_spot))
    a = audit_dataset(Dataset.open(path), out=path / "audit")
    m = r.metrics
    return {"task": task, "remedy": remedy, "seed": seed, "position": r.failure_position,
            "position_recommended": a.failure_position.get("recommended"),
            "false_alarm": m.get("false_alarm"), "progressive_false_alarm": m.get("progressive_false_alarm"),
            "recall_synthetic": m.get("recall"), "val_mse_success": m.get("val_mse_success"),
            "train_seconds": m.get("train_seconds"), "train_chunks": m.get("train_chunks"),
            "false_alarm_recommended": next(iter(a.recommended.values())).get("false_alarm"),
            "estimated_blind_spot": (m.get("blind_spot") or {}).get("estimated_blind_spot")}


def collect(work: Path) -> list[dict]:
    """The results of every finished run under ``work/runs`` (task/remedy_s<seed>), rebuilt from their
    carf.json: for a run cut short before it wrote results.json."""
    out = []
    for task_dir in sorted((work / "runs").glob("*")):
        for run_dir in sorted(task_dir.glob("*_s*")):
            man = json.loads((run_dir / "carf.json").read_text())
            audit = man.get("metrics", {}).get("audit")
            if audit is None or man.get("stages", {}).get("score") is None:
                continue  # not finished
            remedy, seed = run_dir.name.rsplit("_s", 1)
            m = man["metrics"]["score"]
            out.append({"task": task_dir.name.replace("+", "/"), "remedy": remedy, "seed": int(seed),
                        "position": man["stages"]["score"].get(fp.KEY),
                        "position_recommended": audit.get(fp.KEY, {}).get("recommended"),
                        "false_alarm": m.get("false_alarm"), "progressive_false_alarm": m.get("progressive_false_alarm"),
                        "recall_synthetic": m.get("recall"), "val_mse_success": m.get("val_mse_success"),
                        "train_seconds": m.get("train_seconds"), "train_chunks": m.get("train_chunks"),
                        "false_alarm_recommended": next(iter(audit["recommended"].values())).get("false_alarm"),
                        "estimated_blind_spot": (m.get("blind_spot") or {}).get("estimated_blind_spot")})
    order = {r: i for i, r in enumerate(REMEDIES)}
    tasks = [*RECORD, *METAWORLD, SAMPLE]
    return sorted(out, key=lambda r: (tasks.index(r["task"]), order.get(r["remedy"], 99), r["seed"]))


def _after(position: dict | None, mode: str) -> tuple[float | None, int]:
    per = (position or {}).get("modes", {}).get(mode, {}).get(fp.AFTER)
    return (None, 0) if per is None else (per["progressive"], per["chunks"])


def _held_out_rate(rows: list[dict], key: str = "position") -> float | None:
    """Post-failure progressive rate pooled (chunk-weighted) over the held-out (task, mode) pairs."""
    num = den = 0.0
    for r in rows:
        for mode in (r[key] or {}).get("modes", {}):
            if mode == fp.ALL_MODES or (r["task"], mode) in DESIGN:
                continue
            rate, n = _after(r[key], mode)
            if rate is not None:
                num, den = num + rate * n, den + n
    return num / den if den else None


def _f(v, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def report(results: list[dict]) -> str:
    remedies = list(dict.fromkeys(r["remedy"] for r in results))
    tasks = list(dict.fromkeys(r["task"] for r in results))
    lines = ["## Post-failure progressive rate (lower is better) and failure-critical recall per mode", "",
             "| task | mode | " + " | ".join(remedies) + " |", "| --- | --- |" + " --- |" * len(remedies)]
    by = {(r["task"], r["remedy"]): [x for x in results if x["task"] == r["task"] and x["remedy"] == r["remedy"]]
          for r in results}

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    for task in tasks:
        modes = sorted({m for r in results if r["task"] == task for m in (r["position"] or {}).get("modes", {})},
                       key=lambda m: (m == fp.ALL_MODES, m))
        for mode in modes:
            cells = []
            for rem in remedies:
                rs = by.get((task, rem), [])
                rate = mean([_after(r["position"], mode)[0] for r in rs])
                rec = mean([(r["position"] or {}).get("modes", {}).get(mode, {}).get("recall") for r in rs])
                cells.append(f"{_f(rate)} / {_f(rec)}")
            tag = " (design)" if (task, mode) in DESIGN else ""
            lines.append(f"| {task} | {mode}{tag} | " + " | ".join(cells) + " |")
    lines += ["", "Cells: post-failure progressive rate / failure-critical recall, at the default thresholds.", "",
              "## Per task: held-out modes, false alarms, training time", "",
              "| task | remedy | post-failure progressive, held-out modes (vs baseline) | same at the audit's pair | "
              "false alarm on held-out successes (budget 0.05) | progressive false alarm | scorer training s | "
              "estimated blind spot (no failure step used) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for task in tasks:
        base = _held_out_rate(by.get((task, "baseline"), []))
        for rem in remedies:
            rs = by.get((task, rem), [])
            if not rs:
                continue
            rate = _held_out_rate(rs)
            ratio = f" ({rate / base:.2f}x)" if rate is not None and base else ""
            lines.append(f"| {task} | {rem} | {_f(rate, 3)}{ratio} | {_f(_held_out_rate(rs, 'position_recommended'), 3)} "
                         f"| {_f(mean([r['false_alarm'] for r in rs]), 3)} "
                         f"| {_f(mean([r['progressive_false_alarm'] for r in rs]), 3)} "
                         f"| {_f(mean([r['train_seconds'] for r in rs]), 1)} "
                         f"| {_f(mean([r.get('estimated_blind_spot') for r in rs]), 3)} |")
    sim = [r for r in results if r["task"] != SAMPLE]  # the sample is pick_lift again: reported, not pooled
    lines += ["", "## Summary per remedy (all simulated tasks; false alarms: worst task, mean over seeds)", "",
              "| remedy | held-out modes: post-failure progressive (vs baseline) | same at the audit's pair | "
              "worst false alarm over tasks (budget 0.05) | within budget on every task | "
              "worst false alarm at the audit's pair |",
              "| --- | --- | --- | --- | --- | --- |"]
    base_rate = _held_out_rate([r for r in sim if r["remedy"] == "baseline"])
    for rem in remedies:
        rs = [r for r in sim if r["remedy"] == rem]
        if not rs:
            continue
        rate = _held_out_rate(rs)
        fa = max(mean([r["false_alarm"] or 0.0 for r in rs if r["task"] == t]) or 0.0 for t in tasks if t != SAMPLE
                 and any(r["task"] == t for r in rs))
        fa_rec = max(mean([r["false_alarm_recommended"] or 0.0 for r in rs if r["task"] == t]) or 0.0
                     for t in tasks if t != SAMPLE and any(r["task"] == t for r in rs))
        ratio = f" ({rate / base_rate:.2f}x)" if rate is not None and base_rate else ""
        lines.append(f"| {rem} | {_f(rate, 3)}{ratio} | {_f(_held_out_rate(rs, 'position_recommended'), 3)} | "
                     f"{_f(fa, 3)} | {'yes' if fa <= BUDGET else 'no'} | {_f(fa_rec, 3)} |")
    samp = [r for r in results if r["task"] == SAMPLE]
    if samp:
        lines += ["", "## The bundled sample (all its failures; targets of issue 27: <= 0.10 overall, <= 0.15 offset, "
                      "false alarm <= 0.05)", "",
                  "| remedy | post-failure progressive, all modes | offset mode | same at the audit's pair (all / "
                  "offset) | false alarm on held-out successes | at the audit's pair | estimated blind spot |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for rem in remedies:
            rs = [r for r in samp if r["remedy"] == rem]
            if not rs:
                continue
            cell = {k: _f(mean([_after(r[k], m)[0] for r in rs])) for k in ("position", "position_recommended")
                    for m in (fp.ALL_MODES,)}
            off = {k: _f(mean([_after(r[k], "offset")[0] for r in rs])) for k in ("position", "position_recommended")}
            lines.append(f"| {rem} | {cell['position']} | {off['position']} | {cell['position_recommended']} / "
                         f"{off['position_recommended']} | {_f(mean([r['false_alarm'] for r in rs]), 3)} | "
                         f"{_f(mean([r['false_alarm_recommended'] for r in rs]), 3)} | "
                         f"{_f(mean([r.get('estimated_blind_spot') for r in rs]), 3)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/blind_spot"))
    ap.add_argument("--tasks", default=",".join([*RECORD, SAMPLE]))
    ap.add_argument("--small", action="store_true", help="record RECORD_SMALL's episodes, without camera frames")
    ap.add_argument("--no-images", action="store_true", help="record RECORD's episodes without camera frames")
    ap.add_argument("--no-blind-spot", action="store_true", help="skip the estimated blind spot (K extra scorers)")
    ap.add_argument("--remedies", default=",".join(REMEDIES))
    ap.add_argument("--seeds", default="0", help="scorer seeds, comma-separated")
    ap.add_argument("--merge", type=Path, nargs="*", help="only print the report of these results.json files "
                                                           "(runs of different --tasks, e.g. run side by side)")
    ap.add_argument("--collect", action="store_true", help="only print the report of the finished runs under "
                                                           "--work/runs (a run cut short)")
    args = ap.parse_args()
    if args.collect:
        print(report(collect(args.work)))
        return
    if args.merge:
        print(report([r for p in args.merge for r in json.loads(p.read_text())]))
        return
    for remedy in args.remedies.split(","):
        if (args.small or args.no_images) and REMEDIES[remedy][2] is not None:
            raise SystemExit(f"--small and --no-images record no camera frames: remedy {remedy} needs them")
    torch.set_num_threads(1)
    work = args.work
    results = []
    t0 = time.perf_counter()
    for task in args.tasks.split(","):
        base = prepare(work, task, args.small, images=not args.no_images)
        for remedy in args.remedies.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                r = run(base, work, task, remedy, seed, blind_spot=not args.no_blind_spot)
                results.append(r)
                (work / "results.json").write_text(json.dumps(results, indent=1))  # kept if the run is cut short
                print(f"{task} {remedy} seed {seed}: post-failure progressive "
                      f"{_f((r['position'] or {}).get(fp.HEADLINE), 3)}, false alarm {_f(r['false_alarm'], 3)}, "
                      f"train {_f(r['train_seconds'], 1)} s", flush=True)
    (work / "results.json").write_text(json.dumps(results, indent=1))
    print()
    print(report(results))
    print(f"(whole run {time.perf_counter() - t0:.0f} s; results in {work / 'results.json'})")


if __name__ == "__main__":
    main()

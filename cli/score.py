"""`carf score DS` (scorer, importance, segment classes) and `carf audit DS` (threshold calibration)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from carf_cli import common
from carf_data.score.config import TAU1_SCALE, TAU2_SCALE

_HELP = {
    "tau1": "Progressive if g >= tau1 (default: {c1:g} / K, K = subtasks of the task's successful episodes).",
    "tau2": "Failure-critical if g <= tau2 (default: -{c2:g} / K).",
    "retrain": "Train the scorer even if the one in DS/scorer/ matches the inputs and config.",
    "epochs": "Scorer training epochs.",
    "lr": "AdamW learning rate.",
    "batch_size": "Training batch size (chunks).",
    "hidden": "Width of the scorer's two hidden layers.",
    "val_share": "Share of successful episodes (with their synthetic variants) held out for validation and detection.",
    "seed": "Seed of the held-out split and of training.",
    "gripper": "Append the gripper state to the observation (so the scorer sees synthetic gripper flips).",
    "object_state": "Append each object's position minus the end effector's to the observation (the objects "
                    "`carf label` recorded: the mapping's [fields] objects or --objects; needs ee_pos). Default: on "
                    "where the dataset's synthetic kinds include object_offset (carf label's default where the objects "
                    "are known), else off; `carf label --kinds flip` and --no-object-state are the paper's setup.",
    "drop_ambiguous": "Leave out of scorer training the synthetic chunks after a flipped window, whose inputs equal "
                      "the source episode's but whose label is 0 (--keep-ambiguous: train on them, as the paper).",
    "camera": "The scorer also sees this camera's frames, through a small image encoder trained with it "
              "(decoded to 32 x 32; see docs/method.md §2).",
    "blind_spot": "Estimate the blind spot without a recorded failure: hold out each synthetic kind in turn, train a "
                  "scorer on the others and report the share of that kind's post-perturbation chunks it calls "
                  "progressive (one extra scorer per kind; nothing to do with a single kind, e.g. flips only).",
    "blind_spot_epochs": "Training epochs of each held-out-kind scorer of --blind-spot.",
    "view": "After scoring, open the segments in the Rerun viewer.",
    "rrd": "After scoring, write the Rerun recordings (one .rrd per episode + dataset.rrd) to this folder.",
    "serve": "After scoring, serve the recording in the Rerun web viewer.",
    "include_success": "Include the successful episodes in the view.",
    "name": "Name of the recording (default: from the thresholds).",
    "json": "Print the result as JSON on stdout (warnings in metrics.warnings; the progress bar stays on stderr).",
    "ray": "Run the scorer's inference as Ray tasks, one per group of episodes: 'local' starts Ray on this machine, "
           "'auto' joins this machine's cluster, or a cluster address (ray://head:10001). Training stays here. "
           "Needs carf[ray]; DS must be a path every node sees (docs/scale.md).",
}


# The formula's constants come from carf_data.score.config (defined once there).
_HELP["tau1"] = _HELP["tau1"].format(c1=TAU1_SCALE)
_HELP["tau2"] = _HELP["tau2"].format(c2=TAU2_SCALE)


def _f(v) -> str:
    return "–" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def register(app: typer.Typer) -> None:
    """Add `score` and `audit` to the carf app."""
    from carf_data.audit.config import AuditConfig
    from carf_data.score.config import ScoreConfig, ScorerConfig

    d = ScorerConfig()
    a = AuditConfig()

    @app.command("score")
    def score(
        ds: Annotated[Path, typer.Argument(help="The labelled dataset folder (see `carf label`).")],
        tau1: Annotated[float | None, typer.Option(help=_HELP["tau1"])] = ScoreConfig.tau1,
        tau2: Annotated[float | None, typer.Option(help=_HELP["tau2"])] = ScoreConfig.tau2,
        retrain: Annotated[bool, typer.Option("--retrain", help=_HELP["retrain"])] = False,
        epochs: Annotated[int, typer.Option(help=_HELP["epochs"])] = d.epochs,
        lr: Annotated[float, typer.Option(help=_HELP["lr"])] = d.lr,
        batch_size: Annotated[int, typer.Option(help=_HELP["batch_size"])] = d.batch_size,
        hidden: Annotated[int, typer.Option(help=_HELP["hidden"])] = d.hidden,
        val_share: Annotated[float, typer.Option(help=_HELP["val_share"])] = d.val_share,
        seed: Annotated[int, typer.Option(help=_HELP["seed"])] = d.seed,
        gripper: Annotated[bool, typer.Option("--gripper/--no-gripper", help=_HELP["gripper"])] = ScoreConfig.use_gripper,
        drop_ambiguous: Annotated[bool, typer.Option("--drop-ambiguous/--keep-ambiguous", help=_HELP["drop_ambiguous"])] = (
            ScoreConfig.drop_ambiguous_synthetic),
        object_state: Annotated[bool | None, typer.Option("--object-state/--no-object-state", help=_HELP["object_state"],
                                                          show_default=False)] = ScoreConfig.object_state,
        camera: Annotated[str | None, typer.Option(help=_HELP["camera"])] = ScoreConfig.camera,
        blind_spot: Annotated[bool, typer.Option("--blind-spot/--no-blind-spot", help=_HELP["blind_spot"])] = (
            ScoreConfig.blind_spot),
        blind_spot_epochs: Annotated[int, typer.Option(help=_HELP["blind_spot_epochs"])] = ScoreConfig.blind_spot_epochs,
        view: Annotated[bool, typer.Option("--view", help=_HELP["view"])] = False,
        rrd: Annotated[Path | None, typer.Option(help=_HELP["rrd"])] = None,
        serve: Annotated[bool, typer.Option("--serve/--no-serve", help=_HELP["serve"])] = False,
        include_success: Annotated[bool, typer.Option("--include-success", help=_HELP["include_success"])] = False,
        name: Annotated[str | None, typer.Option(help=_HELP["name"])] = None,
        ray: Annotated[str | None, typer.Option("--ray", metavar="ADDRESS", help=_HELP["ray"])] = ScoreConfig.ray,
        as_json: Annotated[bool, typer.Option("--json", help=_HELP["json"])] = False,
    ) -> None:
        """Train (or reuse) the progress scorer, score every action chunk, and split failed episodes into
        progressive / failure-critical / indeterminate segments. Changing only --tau1/--tau2 re-classifies
        the stored scores without running the scorer."""
        from carf_data.core.errors import CarfError
        from carf_data.core.store import Dataset
        from carf_data.score.stage import score_dataset

        with common.user_errors():
            if epochs < 1 or batch_size < 1 or hidden < 1 or lr <= 0 or blind_spot_epochs < 1:
                raise CarfError("--epochs, --blind-spot-epochs, --batch-size and --hidden must be >= 1 and --lr > 0")
            if not 0 <= val_share < 1:
                raise CarfError(f"--val-share must lie in [0, 1), got {val_share}")
            config = ScoreConfig(scorer=ScorerConfig(horizon=d.horizon, hidden=hidden, lr=lr, weight_decay=d.weight_decay,
                                                     batch_size=batch_size, epochs=epochs, val_share=val_share, seed=seed),
                                 tau1=tau1, tau2=tau2, use_gripper=gripper, drop_ambiguous_synthetic=drop_ambiguous,
                                 object_state=object_state, camera=camera, ray=ray, blind_spot=blind_spot,
                                 blind_spot_epochs=blind_spot_epochs)
            dataset = Dataset.open(ds)
            if rrd is not None:  # checked before the scorer runs: a folder carf did not write is refused, not emptied
                from carf_data.core.outputs import claim

                claim(rrd, "view", "--rrd")
            with common.progress_bar(transient=True) as bar:
                result = score_dataset(dataset, config, retrain=retrain, progress=bar)
            if as_json:
                _print_json({"dataset": str(ds), "result": result.path, "trained": result.trained,
                             "classes": result.summary.to_dicts(), "thresholds": result.thresholds,
                             "metrics": result.metrics, "failure_position": result.failure_position,
                             "notices": result.notices, "outputs": result.outputs})
            else:
                _print_score(ds, result)
            if view or rrd is not None or serve:
                from carf_data import view as viewer

                shown = viewer.show(dataset, rrd=rrd, serve=serve, include_success=include_success, name=name,
                                    tau1=None, tau2=None)
                common.console.print(escape(shown.message), highlight=False, soft_wrap=True)

    @app.command("audit")
    def audit(
        ds: Annotated[Path, typer.Argument(help="A scored dataset folder (see `carf score`).")],
        budget: Annotated[float, typer.Option(help="Largest false-alarm rate accepted for the recommended pair.")] =
        a.false_alarm_budget,
        out: Annotated[Path | None, typer.Option(help="Folder for report.md and the plots (default DS/audit).")] = None,
        apply: Annotated[bool, typer.Option("--apply", help="Re-classify the scores with the recommended pair "
                                                            "(one pair for all tasks; no retraining).")] = False,
        target: Annotated[str, typer.Option("--target", help="What the recommended pair optimises: detection "
                                            "(held-out recall) or annotations (Cohen's kappa with `carf annotate`'s "
                                            "classes), both under the false-alarm budget.")] = a.target,
        as_json: Annotated[bool, typer.Option("--json", help=_HELP["json"])] = False,
    ) -> None:
        """Sweep tau1 and tau2: class fractions, held-out recall and false-alarm rate for each pair, a
        histogram of g per K, and a recommended pair under a false-alarm budget. Writes report.md + PNGs."""
        from carf_data.audit.stage import AuditConfig, audit_dataset
        from carf_data.core.store import Dataset

        with common.user_errors():
            dataset = Dataset.open(ds)
            result = audit_dataset(dataset, AuditConfig(false_alarm_budget=budget, target=target), out)
            if as_json:
                _print_json({"dataset": str(ds), "recommended": result.recommended, "in_use": result.current,
                             "annotated": result.annotated, "failure_position": result.failure_position,
                             "blind_spot": result.blind_spot,
                             "notices": result.notices, "report": str(result.report),
                             "plots": [str(p) for p in result.plots], "sweep": result.table.to_dicts()})
            else:
                _print_audit(ds, result, budget)
            if apply:
                from carf_data.core.errors import CarfError
                from carf_data.score.stage import apply_thresholds

                pairs = {(r["tau1"], r["tau2"]) for r in result.recommended.values()}
                if len(pairs) != 1:
                    raise CarfError(f"the tasks have different recommended pairs ({len(pairs)})", path=str(ds),
                                    hint="apply them one at a time with `carf score DS --tau1 .. --tau2 ..`")
                tau1, tau2 = pairs.pop()
                applied = apply_thresholds(dataset, tau1, tau2)
                if not as_json:
                    _print_score(ds, applied)


def _print_json(obj: dict) -> None:
    import json

    common.console.print_json(json.dumps(obj, default=str))


def _print_score(path: Path, r) -> None:
    out = common.console
    if r.path == "unchanged":
        out.print(f"scores of {escape(str(path))} are current (same inputs, scorer and thresholds): nothing written; "
                  "--retrain retrains", highlight=False)
    elif r.path == "reclassified":
        out.print(f"thresholds or annotations changed: re-classified the stored scores in {r.seconds:.2f} s "
                  "(scorer not run)", highlight=False)
    elif r.trained:
        out.print(f"trained the scorer in {_f(r.metrics.get('train_seconds'))} s", highlight=False)
    else:
        out.print("reused the trained scorer in DS/scorer/ (same inputs and config)", highlight=False)
    table = Table(title=f"carf score {escape(str(path))}")
    table.add_column("class")
    table.add_column("chunks", justify="right")
    table.add_column("episodes", justify="right")
    for row in r.summary.iter_rows(named=True):
        table.add_row(row["class"], str(row["chunks"]), str(row["episodes"]))
    out.print(table)
    m = r.metrics
    for task, th in r.thresholds.items():
        out.print(f"task {escape(task or '(none)')}: K = {th['K']}, tau1 = {th['tau1']:.4g}, tau2 = {th['tau2']:.4g}",
                  highlight=False)
    out.print(f"validation MSE {_f(m.get('val_mse'))} (a constant predictor: {_f(m.get('constant_mse'))}; held-out "
              f"successful episodes alone: {_f(m.get('val_mse_success'))} vs {_f(m.get('constant_mse_success'))}); "
              f"held-out recall {_f(m.get('recall'))}, false alarm {_f(m.get('false_alarm'))}; "
              f"recall on real failures with a failure_step {_f(m.get('real_recall'))} "
              f"({m.get('real_failures_with_step', 0)} episodes)", highlight=False)
    _print_position(r.failure_position, f"carf score {path}: classes before / spanning / after the failure_step")
    _print_blind_spot(m.get("blind_spot"))
    for n in r.notices:
        out.print(f"[yellow]notice:[/] {escape(n)}", highlight=False)
    for w in m.get("warnings") or []:
        common.err_console.print(f"[bold red]warning:[/] {escape(w)}", highlight=False, soft_wrap=True)
    _print_annotations(m.get("annotations") or {})
    o = r.outputs
    out.print(f"wrote {escape(o['scores'])}, {escape(o['segments'])}, {escape(o['curated'])}; scorer in "
              f"{escape(o['scorer'])}; metrics in carf.json; calibrate with `carf audit {escape(str(path))}`",
              highlight=False)


def _print_position(summary: dict | None, title: str) -> None:
    """The failure-position table (carf_data.score.failure_position) and its headline line."""
    from carf_data.score import failure_position as fp

    out = common.console
    if summary:
        table = Table(title=escape(title))
        for c in ("failure mode", "position", "chunks", "prog.", "crit.", "indet.", "recall"):
            table.add_column(c, justify="left" if c in ("failure mode", "position") else "right",
                             no_wrap=c == "failure mode", overflow="fold")
        for mode, per in summary["modes"].items():
            for i, pos in enumerate(p for p in fp.POSITIONS if p in per):
                v = per[pos]
                table.add_row(escape(mode) if i == 0 else "", pos, str(v["chunks"]),
                              *[_f(v[c]) for c in fp.FAILED_CLASSES], _f(per.get("recall")) if i == 0 else "")
        out.print(table)
    out.print(escape(fp.headline(summary)), highlight=False)


def _blind_spot_line(summary: dict | None) -> str:
    """The estimated blind spot (carf_data.score.blind_spot): its line, and its cost when it was measured."""
    from carf_data.score import blind_spot as bs

    line = bs.headline(summary)
    if summary and summary.get(bs.ESTIMATE) is not None and summary.get("seconds") is not None:
        line += (f"; {len(summary['kinds'])} held-out scorers of {summary['epochs']} epochs, "
                 f"{summary['seconds']:.1f} s")
    return line


def _print_blind_spot(summary: dict | None) -> None:
    common.console.print(escape(_blind_spot_line(summary)), highlight=False)


def _kappa(v) -> str:
    """Kappa, or why there is none: it is undefined when person and pair use one and the same class."""
    return "– (one class on both sides)" if v is None else _f(v)


def _print_annotations(a: dict) -> None:
    """What `carf annotate`'s corrections did to `curated` (nothing printed without annotations)."""
    if not a.get("annotations"):
        return
    common.console.print(f"annotations: {a['annotations']} applied to `curated`, {a['chunks']} chunk(s) labelled by a "
                         f"person, {a['changed']} of them differ from the scorer", highlight=False)
    if a.get("unmatched"):
        ids = ", ".join(f"#{i}" for i in a["unmatched"][:10])
        common.console.print(f"[yellow]warning:[/] annotation(s) {ids} name episodes that were not scored (re-ingested "
                             "or removed?): check them with `carf annotate DS --list`", highlight=False)


_AUDIT_HEADERS = {"progressive": "prog.", "failure_critical": "crit.", "indeterminate": "indet.",
                  "false_alarm": "false alarm", "progressive_false_alarm": "prog. false alarm"}


def _print_audit(path: Path, r, budget: float) -> None:
    out = common.console
    cols = ["tau1", "tau2", "progressive", "failure_critical", "indeterminate", "recall", "false_alarm",
            "progressive_false_alarm"]
    for task, rec in r.recommended.items():
        cur = r.current[task]
        table = Table(title=f"carf audit {escape(str(path))}: task {escape(task or '(none)')} (K = {rec['K']})")
        table.add_column("")
        for c in cols:  # short headers: an 80-column terminal shows all of them (folded, never cut)
            table.add_column(_AUDIT_HEADERS.get(c, c.replace("_", " ")), justify="right", overflow="fold")
        for row in r.table.filter(r.table["task"] == task).iter_rows(named=True):
            mark = ""
            if abs(row["tau1"] - rec["tau1"]) < 1e-9 and abs(row["tau2"] - rec["tau2"]) < 1e-9:
                mark = "★"
            if abs(row["tau1"] - cur["tau1"]) < 1e-9 and abs(row["tau2"] - cur["tau2"]) < 1e-9:
                mark += "•"
            table.add_row(mark, *[_f(row[c]) for c in cols], style="bold" if "★" in mark else None)
        out.print(table)
        out.print("prog. / crit. / indet.: shares of the failed episodes' chunks called progressive / "
                  "failure-critical / indeterminate", highlight=False)
        out.print(f"• in use: tau1 {_f(cur['tau1'])}, tau2 {_f(cur['tau2'])} (recall {_f(cur.get('recall'))}, "
                  f"false alarm {_f(cur.get('false_alarm'))})", highlight=False)
        out.print(f"★ recommended (false-alarm budget {budget:g}): tau1 {_f(rec['tau1'])}, tau2 {_f(rec['tau2'])} "
                  f"(recall {_f(rec.get('recall'))}, false alarm {_f(rec.get('false_alarm'))})", highlight=False)
        n = r.annotated.get(task, {}).get("chunks", 0)
        if n:
            out.print(f"agreement with {n} annotated chunk(s) in {r.annotated[task]['episodes']} episode(s): kappa "
                      f"{_kappa(cur.get('kappa'))} in use, {_kappa(rec.get('kappa'))} recommended (share of chunks "
                      f"agreed: {_f(cur.get('agreement'))} / {_f(rec.get('agreement'))})", highlight=False)
    if any(r.failure_position.values()):
        for name, summ in r.failure_position.items():
            _print_position(summ, f"carf audit {path}: pair {name}, classes before / spanning / after the failure_step")
    blind = {name: summ for name, summ in (r.blind_spot or {}).items() if summ is not None}
    if blind and all(summ.get("estimated_blind_spot") is None for summ in blind.values()):
        out.print(escape(_blind_spot_line(next(iter(blind.values())))), highlight=False)  # why: once
    else:
        for name, summ in blind.items():
            out.print(f"pair {name}: " + escape(_blind_spot_line(summ)), highlight=False)
    for n in r.notices:
        out.print(f"[yellow]notice:[/] {escape(n)}", highlight=False)
    out.print(f"report: {escape(str(r.report))} with {len(r.plots)} plot(s)", highlight=False)
    if len(r.recommended) == 1:
        rec = next(iter(r.recommended.values()))
        out.print(f"apply: carf score {escape(str(path))} --tau1 {rec['tau1']:g} --tau2 {rec['tau2']:g}", highlight=False)

"""`carf experiment run|calibrate|report CONFIG`: the paper's comparison as one resumable command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from carf_cli import common


def register(app: typer.Typer) -> None:
    """Add `carf experiment ...` to the carf app."""
    exp_app = typer.Typer(name="experiment", no_args_is_help=True,
                          help="Fair, resumable comparisons of the training methods (the paper's Table II / III).")

    def _run(config: Path, jobs: int, what: str, limit: int | None, task: list[str] | None = None,
             setting: list[str] | None = None, rerun_stale: bool = False, dry_run: bool = False,
             ray: str | None = None, as_json: bool = False) -> None:
        from carf_train.experiment.config import load
        from carf_train.experiment.runner import run_experiment

        exp = load(config)
        with common.progress_bar() as bar:
            out = run_experiment(exp, jobs=jobs, what=what, progress=bar,
                                 say=lambda s: bar.console.print(s, highlight=False), limit=limit,
                                 tasks=tuple(task or ()), settings=tuple(setting or ()), rerun_stale=rerun_stale,
                                 dry_run=dry_run, ray=ray)
        if as_json:
            from dataclasses import asdict

            common.print_json({"config": str(config), "what": what, "results": str(exp.results), "dry_run": dry_run,
                               **asdict(out)})
            if out.failed:
                raise typer.Exit(1)
            return
        if dry_run:
            for label in out.planned:
                common.console.print(f"  would do: {label}", highlight=False)
            return
        common.console.print(f"{len(out.done)} job(s) done, {len(out.skipped)} skipped (finished), "
                             f"{len(out.failed)} failed, in {out.seconds:.0f} s; records under {exp.results}")
        if out.failed:
            for label, msg in out.failed:
                common.err_console.print(f"failed: {label}: {msg}", highlight=False)
            raise typer.Exit(1)

    @exp_app.command("run")
    def run_cmd(
        config: Annotated[Path, typer.Argument(help="The experiment file (TOML), e.g. experiments/pick_place.toml.")],
        jobs: Annotated[int, typer.Option("--jobs", "-j", help="Jobs in parallel (one CPU core each).")] = 1,
        limit: Annotated[int | None, typer.Option(help="Run at most this many unfinished jobs.")] = None,
        task: Annotated[list[str] | None, typer.Option(help="Only this task (repeatable), e.g. the MetaWorld "
                                                       "tasks from the environment that has MetaWorld.")] = None,
        setting: Annotated[list[str] | None, typer.Option(help="Only this setting: continue or stop (repeatable).")] = None,
        rerun_stale: Annotated[bool, typer.Option("--rerun-stale", help="Also redo the finished records that are "
                                                  "stale: trained on another dataset, or with a training "
                                                  "configuration TrainConfig no longer resolves to.")] = False,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Say what would run and how long it would take "
                                              "(from the recorded run times); run nothing.")] = False,
        ray: Annotated[str | None, typer.Option("--ray", metavar="ADDRESS", help="Run the jobs as Ray tasks, one "
                                                "per run (local, auto, or a cluster address); the experiment "
                                                "file and its results must be on paths every node sees.")] = None,
        as_json: Annotated[bool, typer.Option("--json", help=common.JSON_HELP)] = False,
    ) -> None:
        """Record, label and score every dataset, train every method at every seed and evaluate it; finished
        records are skipped, so a killed run continues where it stopped."""
        _run(config, jobs, "runs", limit, task, setting, rerun_stale, dry_run, ray, as_json)

    @exp_app.command("calibrate")
    def calibrate_cmd(
        config: Annotated[Path, typer.Argument(help="The experiment file (TOML).")],
        jobs: Annotated[int, typer.Option("--jobs", "-j", help="Jobs in parallel.")] = 1,
        task: Annotated[list[str] | None, typer.Option(help="Only this task (repeatable).")] = None,
        rerun_stale: Annotated[bool, typer.Option("--rerun-stale", help="Also redo stale calibration records.")] = False,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Say what would run; run nothing.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help=common.JSON_HELP)] = False,
    ) -> None:
        """success_only at each of a task's `calibrate` success counts (training seed 0), evaluated on the
        calibration scenes (calibration_seed, disjoint from the test scenes): choose the regime."""
        _run(config, jobs, "calibration", None, task, None, rerun_stale, dry_run, as_json=as_json)

    @exp_app.command("report")
    def report_cmd(
        config: Annotated[Path, typer.Argument(help="The experiment file (TOML).")],
        out: Annotated[Path | None, typer.Option("--out", "-o", help="Markdown file. (default: <results>/<name>.md)")] = None,
        as_json: Annotated[bool, typer.Option("--json", help="Print the report's paths and its Markdown as one "
                                              "JSON object on stdout.")] = False,
    ) -> None:
        """The tables (success rates, relative change, Wilson intervals, seed spread, paired tests, repulsion
        activity) as Markdown, and the figure as PNG, from the records."""
        from carf_train.experiment.config import load
        from carf_train.experiment.report import write_report

        exp = load(config)
        md, png = write_report(exp, out)
        if as_json:
            common.print_json({"config": str(config), "markdown": str(md), "figure": str(png), "report": md.read_text()})
            return
        typer.echo(md.read_text())  # plain: Markdown that a terminal's width must not fold
        common.console.print(f"wrote {md} and {png}")

    app.add_typer(exp_app, name="experiment")

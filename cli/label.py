"""`carf label DS`: subtasks from the gripper, progress labels, synthetic failures."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from carf_cli import common
from carf_data.label.config import OBJECT_KINDS, PAPER_KINDS
from carf_data.label.synthetic_kinds import KINDS

_HELP = {
    "beta": "Curvature of the progress ramp, phi(r) = (e^(beta r) - 1)/(e^beta - 1), eq. (3).",
    "t0": "Length in steps of the ramp at the end of each subtask (shorter subtasks ramp over their whole length).",
    "close_threshold": "Hysteresis: the gripper counts as closed once its 0..1 signal reaches this.",
    "open_threshold": "Hysteresis: ... and as open again once it falls to this.",
    "min_dwell": "Seconds: a gripper state held for less than this is chatter and moves no boundary (a state held at "
                 "least this long stays); converted to steps with each episode's own step rate.",
    "rescale": "Stretch each episode's gripper range to 0..1 before thresholding (a grasp on a wide object reads as closed).",
    "min_swing": "An episode whose gripper moves less than this (0..1) has no state change: K = 1.",
    "variants": "Synthetic failures per successful episode (0: none).",
    "perturbations": "Flipped gripper windows per synthetic variant.",
    "width": "Steps per flipped window.",
    "seed": "Seed of the synthetic perturbations.",
    "kinds": "Comma-separated synthetic failure kinds, --variants of each: " + ", ".join(KINDS) + " (flip: the "
             "paper's gripper flips; object_offset needs the objects). Default: " + ",".join(OBJECT_KINDS) + " where "
             "the objects are known (the mapping's [fields] objects, or --objects), else " + ",".join(PAPER_KINDS) +
             "; --kinds " + ",".join(PAPER_KINDS) + " is the paper's setup. See docs/method.md §1 and §2.7.",
    "objects": "Comma-separated state index of each object's x (x, y, z follow), e.g. 4 or 4,11,18: for the "
               "object_offset kind and `carf score --object-state`.",
    "object_shift": "object_offset's shift, MIN,MAX in units of the object's horizontal spread over the successful "
                    "steps (a random direction, uniform in [MIN, MAX]).",
}


def register(app: typer.Typer) -> None:
    """Add this module's commands to the carf app."""
    from carf_data.label.config import LabelConfig
    d = LabelConfig()

    @app.command("label")
    def label(
        ds: Annotated[Path, typer.Argument(help="The dataset folder (made by `carf ingest`).")],
        beta: Annotated[float, typer.Option(help=_HELP["beta"])] = d.beta,
        t0: Annotated[int, typer.Option("--t0", help=_HELP["t0"])] = d.t0,
        close_threshold: Annotated[float, typer.Option(help=_HELP["close_threshold"])] = d.close_threshold,
        open_threshold: Annotated[float, typer.Option(help=_HELP["open_threshold"])] = d.open_threshold,
        min_dwell: Annotated[float, typer.Option(help=_HELP["min_dwell"])] = d.min_dwell,
        rescale: Annotated[bool, typer.Option("--rescale/--no-rescale", help=_HELP["rescale"])] = d.rescale,
        min_swing: Annotated[float, typer.Option(help=_HELP["min_swing"])] = d.min_swing,
        variants: Annotated[int, typer.Option(help=_HELP["variants"])] = d.variants,
        perturbations: Annotated[int, typer.Option(help=_HELP["perturbations"])] = d.perturbations,
        width: Annotated[int, typer.Option(help=_HELP["width"])] = d.width,
        seed: Annotated[int, typer.Option(help=_HELP["seed"])] = d.seed,
        kinds: Annotated[str, typer.Option(help=_HELP["kinds"], show_default=False)] = ",".join(d.kinds or ()),
        objects: Annotated[str, typer.Option(help=_HELP["objects"])] = ",".join(map(str, d.objects)),
        object_shift: Annotated[str, typer.Option(help=_HELP["object_shift"])] = ",".join(map(str, d.object_shift)),
        force: Annotated[bool, typer.Option("--force", help="Relabel even if the labels are current.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout.")] = False,
    ) -> None:
        """Split every episode into subtasks at gripper changes, label the progress of successful ones
        (equations (1)-(3) of the paper) and make synthetic failures from them."""
        from carf_data.core.errors import CarfError
        from carf_data.core.store import Dataset
        from carf_data.label.stage import (
            PHASES,
            LabelConfig,
            NoGripperChangeWarning,
            NoGripperWarning,
            label_dataset,
        )
        from carf_data.label.synthetic_kinds import parse_kinds

        with common.user_errors():
            try:
                kind_names = parse_kinds(kinds) if kinds.strip() else None  # None: the default of the objects
                object_idx = tuple(int(x) for x in objects.split(",") if x.strip())
                shift = tuple(float(x) for x in object_shift.split(","))
                if len(shift) != 2:
                    raise ValueError(f"--object-shift takes MIN,MAX (got {object_shift!r})")
            except ValueError as e:
                raise CarfError(f"--kinds / --objects / --object-shift: {e}", hint="see `carf label --help`") from None
            config = LabelConfig(beta=beta, t0=t0, close_threshold=close_threshold, open_threshold=open_threshold,
                                 min_dwell=min_dwell, rescale=rescale, min_swing=min_swing, variants=variants,
                                 perturbations=perturbations, width=width, seed=seed, kinds=kind_names,
                                 objects=object_idx, object_shift=shift)
            dataset = Dataset.open(ds)
            with common.progress_bar(transient=True) as bar, warnings.catch_warnings():
                # The K = 1 warning is printed below from the summary, in one line.
                warnings.simplefilter("ignore", NoGripperChangeWarning)
                warnings.simplefilter("ignore", NoGripperWarning)
                task = bar.add_task("label", total=len(PHASES))
                summary = label_dataset(dataset, config, force=force,
                                        on_phase=lambda name: bar.update(task, advance=1, description=f"label: {name}"))
            if as_json:
                common.console.print_json(json.dumps({**summary.to_json(), "skipped": summary.skipped}))
            else:
                _print_summary(ds, summary, config, (dataset.stage("label") or {}).get("config", {}).get("kinds"))


def _print_summary(path: Path, s, config, kinds: list[str] | None = None) -> None:
    from carf_data.label.stage import no_change_message, no_gripper_message

    out = common.console
    if s.skipped:
        out.print(f"labels of {escape(str(path))} are current (same config and inputs): nothing written; --force relabels",
                  highlight=False)
    table = Table(title=f"carf label {escape(str(path))}", show_header=False)
    table.add_column("", style="bold")
    table.add_column("", justify="right")
    table.add_row("episodes", str(s.episodes))
    table.add_row("labelled (successful)", str(s.labelled))
    table.add_row("failed (subtasks only)", str(s.failed))
    if s.unknown:
        table.add_row("success unknown (subtasks only)", str(s.unknown))
    table.add_row("steps", str(s.steps))
    table.add_row("label rows", str(s.label_rows))
    table.add_row("synthetic variants", str(s.variants))
    if kinds:
        table.add_row("synthetic kinds", ",".join(kinds))
    table.add_row("synthetic rows (perturbed)", f"{s.synthetic_rows} ({s.perturbed_steps})")
    out.print(table)
    hist = Table(title="subtasks per episode (K)")
    hist.add_column("K", justify="right")
    hist.add_column("episodes", justify="right")
    for k, n in sorted(s.k_histogram.items()):
        hist.add_row(str(k), str(n))
    out.print(hist)
    if s.no_gripper:
        common.err_console.print(f"[yellow]warning:[/] {escape(no_gripper_message(s))}", highlight=False, soft_wrap=True)
    if s.no_change:
        common.err_console.print(f"[yellow]warning:[/] {escape(no_change_message(s, config))}", highlight=False,
                                 soft_wrap=True)

"""`carf annotate DS ...`: a person's classes for step ranges of failed episodes (see carf_data.annotate.annotations)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from carf_cli import common
from carf_data.core import schema as S

_HELP = {
    "episode": "The failed episode's episode_id, as `carf info DS --episodes` lists it (lift/demo_1, not the "
               "viewer's recording name 0000_lift_demo_1).",
    "range": "Steps START:END, half-open like a Python slice (34:54 is steps 34..53); START: runs to the end.",
    "cls": f"The class: {', '.join(S.ANNOTATION_CLASSES)}.",
    "note": "Why (shown in the viewer's events).",
    "author": "Who (default: $CARF_AUTHOR, else the login name).",
    "list": "List the annotations (also what `carf annotate DS` alone does).",
    "remove": "Remove the annotation with this id (repeatable).",
    "json": "Print the rows added, removed or listed as JSON on stdout.",
    "import": "Add every row of a CSV or Parquet file: episode_id, start_step, end_step (exclusive), class, "
              "and optionally note, author. All rows or none.",
}


def register(app: typer.Typer) -> None:
    """Add this module's commands to the carf app."""

    @app.command("annotate")
    def annotate(
        ds: Annotated[Path, typer.Argument(help="The dataset folder.")],
        episode: Annotated[str | None, typer.Argument(help=_HELP["episode"], show_default=False)] = None,
        steps: Annotated[str | None, typer.Argument(metavar="START:END", help=_HELP["range"], show_default=False)] = None,
        cls: Annotated[str | None, typer.Argument(metavar="CLASS", help=_HELP["cls"], show_default=False)] = None,
        note: Annotated[str | None, typer.Option("--note", help=_HELP["note"])] = None,
        author: Annotated[str | None, typer.Option("--author", help=_HELP["author"])] = None,
        list_: Annotated[bool, typer.Option("--list", help=_HELP["list"])] = False,
        remove: Annotated[list[int] | None, typer.Option("--remove", metavar="ID", help=_HELP["remove"])] = None,
        import_: Annotated[Path | None, typer.Option("--import", metavar="FILE", help=_HELP["import"])] = None,
        as_json: Annotated[bool, typer.Option("--json", help=_HELP["json"])] = False,
    ) -> None:
        """Correct the scorer: give a step range of a failed episode a class. `carf score` applies the
        annotations to `curated` (the latest wins where they overlap), `carf train` trains on them,
        `carf audit` measures the thresholds' agreement with them, `carf view` shows them."""
        from carf_data.annotate import annotations
        from carf_data.core.errors import CarfError
        from carf_data.core.store import Dataset

        with common.user_errors():
            dataset = Dataset.open(ds)
            adding = episode is not None
            actions = sum([adding, bool(remove), import_ is not None])
            if actions > 1:
                raise CarfError("give one of: EPISODE START:END CLASS, --remove ID, --import FILE")
            if adding and (steps is None or cls is None):
                raise CarfError("an annotation needs EPISODE START:END CLASS",
                                hint=f"e.g. carf annotate {ds} {episode} 34:54 failure_critical --note 'slips here'")
            if adding:
                start, end = annotations.parse_range(steps)
                rows = annotations.add(dataset, episode, start, end, cls, note=note, author=author)
            elif remove:
                rows = annotations.remove(dataset, list(remove))
            elif import_ is not None:
                rows = annotations.import_rows(dataset, import_, author=author)
            else:
                rows = annotations.read(dataset)
            if as_json:
                import json

                what = "added" if adding else "removed" if remove else "imported" if import_ is not None else "listed"
                common.console.print_json(json.dumps({what: rows.to_dicts()}, default=str))
                return
            if adding:
                _print_rows(rows, "added")
            elif remove:
                _print_rows(rows, "removed")
            elif import_ is not None:
                common.console.print(f"imported {len(rows)} annotation(s) from {escape(str(import_))}", highlight=False)
            if actions:
                common.console.print(f"apply them: carf score {escape(str(ds))}, with the options it last ran with "
                                     "(re-classifies the stored scores; the scorer is not run)", highlight=False)
            if list_ or not actions:
                from carf_data.annotate import reviews

                _print_rows(annotations.read(dataset), "annotations of " + str(ds))
                common.console.print(reviews.summary_line(reviews.counts(dataset)), highlight=False)


def _print_rows(rows, title: str) -> None:
    table = Table(title=escape(f"{title} ({len(rows)})"))
    for c in ("id", "episode", "steps", "class", "author", "time", "note"):
        table.add_column(c)
    for r in rows.iter_rows(named=True):
        table.add_row(str(r[S.ANNOTATION_ID]), escape(r[S.EPISODE_ID]), f"{r[S.START_STEP]}:{r[S.END_STEP]}",
                      r[S.CLASS], escape(r[S.AUTHOR]), r[S.TIME].strftime("%Y-%m-%d %H:%M"), escape(r[S.NOTE] or ""))
    common.console.print(table)

"""`carf ingest`, `carf inspect`, `carf info`: recordings in, a dataset out, and what is in either."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from carf_cli.common import console, err_console, progress_bar
from carf_data.ingest import IngestConfig

_DEFAULTS = IngestConfig()
_SHOWN = 10  # warning lines printed (--json lists them all)


def ingest_cmd(
    src: Annotated[list[Path], typer.Argument(help="Recordings: .mcap / .hdf5 files, LeRobot v3 folders, or folders "
                                                   "of them.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory (created if absent).")],
    mapping: Annotated[Path | None, typer.Option("--mapping", "-m", help="Mapping TOML (see docs/mapping.md). "
                                                 "Optional for LeRobot folders.")] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", min=1, help="Parallel reader processes.")] = _DEFAULTS.workers,
    skip_bad: Annotated[bool, typer.Option("--skip-bad", help="Exit 0 even if some recordings are bad (they are "
                                           "reported and left out either way).")] = _DEFAULTS.skip_bad,
    prune: Annotated[bool, typer.Option("--prune", help="Drop the episodes of recordings that are no longer under "
                                        "SRC.")] = _DEFAULTS.prune,
    ray: Annotated[str | None, typer.Option("--ray", metavar="ADDRESS", help="Read the recordings as Ray tasks, "
                                            "one per file: 'local' starts Ray on this machine (127.0.0.1 only), "
                                            "'auto' joins this machine's cluster, or a cluster address (ray://head:"
                                            "10001). Needs carf[ray]; SRC and --out must be paths every node sees "
                                            "(docs/scale.md).")] = _DEFAULTS.ray,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON on stdout.")] = False,
) -> None:
    """Turn recordings into a Parquet dataset; re-running ingests only new or changed files."""
    from carf_data.errors import CarfError
    from carf_data.ingest import ingest
    from carf_data.mapping import lerobot_default, load_mapping
    from carf_data.sources import detect

    if mapping is not None:
        m = load_mapping(mapping)
    elif all(p.is_dir() and detect(p) == "lerobot" for p in src):
        m = lerobot_default()
    else:
        raise CarfError("a mapping file is needed for MCAP and HDF5 recordings",
                        hint="pass --mapping rig.toml; `carf inspect FILE` lists the field paths (docs/mapping.md)")
    if not m.fields.action and m.source.format != "lerobot":
        err_console.print("[yellow]warning:[/] the mapping names no action: steps.action will be empty "
                          "(fine for viewing, not for training)", highlight=False)
    cfg = IngestConfig(workers=workers, skip_bad=skip_bad, prune=prune, ray=ray)
    with progress_bar() as bar:
        task = bar.add_task("ingest", total=None)
        report = ingest(src, out, m, cfg, on_start=lambda n: bar.update(task, total=n),
                        on_unit=lambda _p: bar.advance(task))
    if as_json:
        console.print_json(json.dumps(report.to_dict()))
    else:
        console.print(
            f"ingested {len(report.ingested)} file(s) ({report.episodes_added} episodes, {report.steps_added} steps), "
            f"{report.unchanged} unchanged, {len(report.bad)} bad"
            + (f", {len(report.removed)} removed" if report.removed else "") + f" -> {out}"
            + ("" if report.changed else " (dataset unchanged)")
        )
        if report.unlabeled:
            shown = ", ".join(report.unlabeled[:5]) + (" ..." if len(report.unlabeled) > 5 else "")
            err_console.print(f"[yellow]warning:[/] {len(report.unlabeled)} episode(s) have no success label "
                              f"(success = null): {escape(shown)}", highlight=False)
    for w in report.warnings[:_SHOWN]:
        err_console.print(f"[yellow]warning:[/] {escape(w)}", highlight=False, soft_wrap=True)
    if len(report.warnings) > _SHOWN:
        err_console.print(f"[yellow]warning:[/] ... and {len(report.warnings) - _SHOWN} more (--json lists them all)",
                          highlight=False)
    for cause, others in _grouped(report.bad):
        more = f" (the same in {len(others)} more file(s): {', '.join(others[:3])}{' ...' if len(others) > 3 else ''})"
        err_console.print(f"[bold red]bad:[/] {escape(cause)}{escape(more) if others else ''}", highlight=False,
                          soft_wrap=True)
    if report.bad and not skip_bad:
        raise typer.Exit(1)


def _grouped(bad: list[tuple[str, str]]) -> list[tuple[str, list[str]]]:
    """Bad files whose causes are the same but for the file and episode: one line each cause, the others named."""
    groups: dict[str, tuple[str, list[str]]] = {}
    for path, cause in bad:
        rest = cause[len(path):] if cause.startswith(path) else cause
        key = re.sub(r"^: episode [^:]*: ", ": ", rest)
        if key in groups:
            groups[key][1].append(path)
        else:
            groups[key] = (cause, [])
    return list(groups.values())


def inspect_cmd(
    file: Annotated[Path, typer.Argument(help="An .mcap or .hdf5 file, or a LeRobot v3 folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
) -> None:
    """List topics (or keys), schema names, message counts and field paths, to write a mapping with."""
    from carf_data.sources import inspect_path

    info = inspect_path(file)
    if as_json:
        console.print_json(json.dumps(info, default=str))
        return
    if info["format"] == "mcap":
        t = Table(title=str(file))
        for c in ("topic", "schema", "encoding", "messages"):
            t.add_column(c)
        for tp in info["topics"]:
            t.add_row(escape(tp["topic"]), escape(tp["schema"]), tp["encoding"], str(tp["messages"]))
        console.print(t)
        f = Table(title="field paths (of a sample message)")
        f.add_column("path")
        f.add_column("type")
        for tp in info["topics"]:
            for p, d in tp["fields"]:
                f.add_row(escape(p), escape(d))
            if tp["note"]:
                f.add_row(escape(tp["topic"]), escape(f"({tp['note']})"))
        console.print(f)
        for name, meta in info["metadata"].items():
            console.print(f"metadata {name!r}: {meta}", highlight=False)
    else:
        t = Table(title=f"{file} ({info['format']})")
        t.add_column("path")
        t.add_column("type")
        for p, d in info["fields"]:
            t.add_row(escape(p), escape(d))
        console.print(t)
        for k, v in info.get("notes", {}).items():
            console.print(f"{k}: {v}", highlight=False)


def info_cmd(
    ds: Annotated[Path, typer.Argument(help="A carf dataset directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Print a summary of a dataset: episodes, labels, steps, dimensions, cameras, stages."""
    from carf_data.info import summary
    from carf_data.store import Dataset

    s = summary(Dataset.open(ds))
    if as_json:
        console.print_json(json.dumps(s))
        return
    t = Table(title=str(ds), show_header=False)
    t.add_column("key", style="bold")
    t.add_column("value")
    for k, v in s.items():
        if k == "path":
            continue
        if isinstance(v, dict):
            v = ", ".join(f"{a}: {b}" for a, b in v.items()) or "-"
        t.add_row(k, escape(str(v)))
    console.print(t)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the carf app."""
    app.command("ingest")(ingest_cmd)
    app.command("inspect")(inspect_cmd)
    app.command("info")(info_cmd)

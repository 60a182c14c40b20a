"""`carf ingest`, `carf inspect`, `carf info`: recordings in, a dataset out, and what is in either."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from carf_cli.common import console, err_console, progress_bar, user_errors
from carf_data.ingest.stage import IngestConfig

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
    from carf_data.core.errors import CarfError
    from carf_data.ingest.mapping import lerobot_default, load_mapping
    from carf_data.ingest.sources import detect
    from carf_data.ingest.stage import ingest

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
            hint = f"; {report.unlabeled_hint}" if report.unlabeled_hint else ""
            err_console.print(f"[yellow]warning:[/] {len(report.unlabeled)} episode(s) have no success label "
                              f"(success = null): {escape(shown + hint)}", highlight=False, soft_wrap=True)
    warned = _grouped([(w.split(": ", 1)[0], w) for w in report.warnings])
    for text, others in warned[:_SHOWN]:
        more = f" (the same in {len(others)} more file(s))" if others else ""
        err_console.print(f"[yellow]warning:[/] {escape(text + more)}", highlight=False, soft_wrap=True)
    if len(warned) > _SHOWN:
        err_console.print(f"[yellow]warning:[/] ... and {len(warned) - _SHOWN} more (--json lists them all)",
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
    files: Annotated[list[Path], typer.Argument(help="One or more .mcap or .hdf5 files, or a LeRobot v3 folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
    draft_mapping: Annotated[Path | None, typer.Option(
        "--draft-mapping", help="Write a commented draft mapping (TOML) guessed from the files to this path "
                                "('-': stdout); check the lines marked CHECK before ingesting.")] = None,
) -> None:
    """Per topic (or key): message count, rate and duration; per field of a sample of messages: type, min / max,
    array length (flagging lengths that vary within or across the files); metadata records. To write a mapping with."""
    with user_errors():
        _inspect(files, as_json, draft_mapping)


def _inspect(files: list[Path], as_json: bool, draft_mapping: Path | None) -> None:
    from carf_data.core.errors import CarfError
    from carf_data.core.store import atomic_write_bytes
    from carf_data.ingest.draft import draft_mapping as make_draft
    from carf_data.ingest.sources import inspect_paths

    found = inspect_paths(files)
    if draft_mapping is not None:
        if len({i["format"] for i in found["files"]}) > 1:
            raise CarfError("--draft-mapping needs files of one format", hint="inspect the MCAP and HDF5 files apart")
        text = make_draft(found["files"], found["varying"])
        if str(draft_mapping) == "-":
            console.out(text, end="", highlight=False)
            return
        if draft_mapping.exists():
            raise CarfError("already exists; the draft never overwrites a file", path=str(draft_mapping),
                            hint="pass another path, or delete it first")
        if not draft_mapping.parent.is_dir():
            raise CarfError("the folder of --draft-mapping does not exist", path=str(draft_mapping))
        atomic_write_bytes(draft_mapping, text.encode())
        err_console.print(f"wrote the draft mapping {escape(str(draft_mapping))}; check the lines marked CHECK, then "
                          f"`carf ingest SRC --mapping {escape(str(draft_mapping))} --out DS`", highlight=False)
        return
    if as_json:
        console.print_json(json.dumps(found, default=str))
        return
    for info in found["files"]:
        _print_inspect(info)
    for v in found["varying"]:
        sides = "; ".join(f"length {n} in {', '.join(Path(f).name for f in fs[:4])}"
                          + (f" and {len(fs) - 4} more" if len(fs) > 4 else "") for n, fs in v["lengths"].items())
        err_console.print(f"[yellow]warning:[/] field {escape(v['field'])} varies in length: {escape(sides)}",
                          highlight=False, soft_wrap=True)


def _print_inspect(info: dict) -> None:
    from carf_data.ingest.sources.field_stats import describe_range

    if info["format"] == "mcap":
        t = Table(title=info["path"])
        for c in ("topic", "schema", "encoding", "messages", "rate (Hz)", "duration (s)"):
            t.add_column(c)
        for tp in info["topics"]:
            rate, dur = tp.get("rate_hz"), tp.get("duration_s")
            t.add_row(escape(tp["topic"]), escape(tp["schema"]), tp["encoding"], str(tp["messages"]),
                      f"{rate:.4g}" if rate else "-", f"{dur:.4g}" if dur is not None else "-")
        console.print(t)
        f = Table(title="field paths (ranges over a sample of messages)")
        f.add_column("path")
        f.add_column("type")
        f.add_column("range")
        for tp in info["topics"]:
            stats = {s["path"]: s for s in tp.get("stats", [])}
            for p, d in tp["fields"]:
                f.add_row(escape(p), escape(d), escape(describe_range(stats[p])) if p in stats else "")
            if tp["note"]:
                f.add_row(escape(tp["topic"]), escape(f"({tp['note']})"), "")
        console.print(f)
        for name, meta in info["metadata"].items():
            console.print(f"metadata {name!r}: {meta}", highlight=False)
    else:
        t = Table(title=f"{info['path']} ({info['format']})")
        t.add_column("path")
        t.add_column("type")
        t.add_column("range")
        stats = {s["path"]: s for s in info.get("stats", [])}
        for p, d in info["fields"]:
            t.add_row(escape(p), escape(d), escape(describe_range(stats[p])) if p in stats else "")
        console.print(t)
        for k, v in info.get("notes", {}).items():
            console.print(f"{k}: {v}", highlight=False)


def info_cmd(
    ds: Annotated[Path, typer.Argument(help="A carf dataset directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Print a summary of a dataset: episodes, labels, steps, dimensions, cameras, stages."""
    from carf_data.core.info import summary
    from carf_data.core.store import Dataset

    dataset = Dataset.open(ds)
    s = summary(dataset)
    if s.get("failed"):
        from carf_data.annotate import reviews

        s["reviewed"] = reviews.counts(dataset)  # corrected / accepted / open failed episodes (`carf review`)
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

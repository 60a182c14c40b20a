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
from carf_data.ingest.config import IngestConfig

_DEFAULTS = IngestConfig()
_SHOWN = 10  # warning lines printed (--json lists them all)


def ingest_cmd(
    src: Annotated[list[str], typer.Argument(help="Recordings: .mcap / .hdf5 / .bag / .db3 files, LeRobot "
                                                  "folders, Zarr stores, or folders of them; or URLs on object "
                                                  "storage (s3://bucket/prefix, gs://..., any fsspec URL; needs "
                                                  "carf[storage]), read in place (docs/mapping.md).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory (created if absent).")],
    mapping: Annotated[Path | None, typer.Option("--mapping", "-m", help="Mapping TOML (see docs/mapping.md). "
                                                 "Optional for LeRobot folders.")] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Parallel reader processes.")] = _DEFAULTS.workers,
    skip_bad: Annotated[bool, typer.Option("--skip-bad", help="Exit 0 even if some recordings are bad (they are "
                                           "reported and left out either way).")] = _DEFAULTS.skip_bad,
    prune: Annotated[bool, typer.Option("--prune", help="Drop the episodes of recordings that are no longer under "
                                        "SRC.")] = _DEFAULTS.prune,
    ray: Annotated[str | None, typer.Option("--ray", metavar="ADDRESS", help="Read the recordings as Ray tasks, "
                                            "one per file: 'local' starts Ray on this machine (127.0.0.1 only), "
                                            "'auto' joins this machine's cluster, or a cluster address (ray://head:"
                                            "10001). Needs carf[ray]; SRC and --out must be paths every node sees "
                                            "(docs/scale.md).")] = _DEFAULTS.ray,
    storage_option: Annotated[list[str] | None, typer.Option(
        "--storage-option", metavar="KEY=VALUE", help="An fsspec option for URL sources (repeatable), e.g. "
        "endpoint_url=http://127.0.0.1:9000 or anon=true; a dotted key nests (client_kwargs.region_name=eu-west-1). "
        "Credentials are better left to the backend's environment variables (docs/mapping.md).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON on stdout.")] = False,
) -> None:
    """Turn recordings into a Parquet dataset; re-running ingests only new or changed files."""
    from carf_data.core.errors import CarfError
    from carf_data.ingest.mapping import lerobot_default, load_mapping
    from carf_data.ingest.remote import is_url, storage_options
    from carf_data.ingest.sources import detect
    from carf_data.ingest.stage import ingest

    srcs: list[str | Path] = [s if is_url(s) else Path(s) for s in src]
    options = storage_options(storage_option or [])
    if mapping is not None:
        m = load_mapping(mapping)
    elif all(isinstance(p, Path) and p.is_dir() and detect(p) == "lerobot" for p in srcs):
        m = lerobot_default()
    else:
        raise CarfError("a mapping file is needed for all but LeRobot recordings",
                        hint="pass --mapping rig.toml; `carf inspect FILE` lists the field paths (docs/mapping.md)")
    if not m.fields.action and m.source.format != "lerobot":
        err_console.print("[yellow]warning:[/] the mapping names no action: steps.action will be empty "
                          "(fine for viewing, not for training)", highlight=False)
    cfg = IngestConfig(workers=workers, skip_bad=skip_bad, prune=prune, ray=ray, storage_options=options)
    with progress_bar() as bar:
        task = bar.add_task("ingest", total=None)
        report = ingest(srcs, out, m, cfg, on_start=lambda n: bar.update(task, total=n),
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
    files: Annotated[list[Path], typer.Argument(help="One or more .mcap, .hdf5, .bag or .db3 files, or a LeRobot folder or a "
                                                   "Zarr store.")],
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
    from carf_data.ingest.sources.inspect_summary import groups

    for info in groups(found["files"]):
        _print_inspect(info)
    for flag in found["flags"]:
        err_console.print(f"[yellow]warning:[/] {escape(flag)}", highlight=False, soft_wrap=True)
    for v in found["varying"]:
        sides = "; ".join(f"length {n} in {', '.join(Path(f).name for f in fs[:4])}"
                          + (f" and {len(fs) - 4} more" if len(fs) > 4 else "") for n, fs in v["lengths"].items())
        err_console.print(f"[yellow]warning:[/] field {escape(v['field'])} varies in length: {escape(sides)}",
                          highlight=False, soft_wrap=True)


def _key_column(table: Table, name: str, values: list[str]) -> None:
    """A column of names a user copies (topics, field paths): as wide as its longest value while the
    terminal allows, folded (never cut with an ellipsis) beyond that."""
    longest = max((len(v) for v in values), default=len(name))
    table.add_column(name, overflow="fold", no_wrap=longest <= console.width - 40)


def _range_of(v) -> str:
    if isinstance(v, list):
        return f"{v[0]:.4g}" if v[0] == v[1] else f"{v[0]:.4g}..{v[1]:.4g}"
    return f"{v:.4g}"


def _print_inspect(info: dict) -> None:
    from carf_data.ingest.sources.field_stats import describe_range

    files = info.get("files")
    title = (f"{len(files)} files with the same {'topics' if 'topics' in info else 'keys'}: "
             + ", ".join(Path(f).name for f in files[:3]) + (f" and {len(files) - 3} more" if len(files) > 3 else "")
             + " (messages and durations: ranges over the files; rate: the median)") if files else info["path"]
    if "topics" in info:  # MCAP and ROS bags
        t = Table(title=escape(title))
        _key_column(t, "topic", [tp["topic"] for tp in info["topics"]])
        t.add_column("schema (encoding)", overflow="fold")
        for c in ("messages", "rate (Hz)", "seconds"):
            t.add_column(c, overflow="fold", justify="right")
        for tp in info["topics"]:
            rate, dur, n = tp.get("rate_hz"), tp.get("duration_s"), tp["messages"]
            t.add_row(escape(tp["topic"]), escape(f"{tp['schema']} ({tp['encoding']})"),
                      _range_of(n) if isinstance(n, list) else str(n),
                      f"{rate:.4g}" if rate else "-", _range_of(dur) if dur is not None else "-")
        console.print(t)
        f = Table(title="field paths (ranges over a sample of messages" + (" of every file)" if files else ")"))
        _key_column(f, "path", [p for tp in info["topics"] for p, _ in tp["fields"]])
        f.add_column("type", overflow="fold")
        f.add_column("range", overflow="fold")
        for tp in info["topics"]:
            stats = {s["path"]: s for s in tp.get("stats", [])}
            for p, d in tp["fields"]:
                f.add_row(escape(p), escape(d), escape(describe_range(stats[p])) if p in stats else "")
            if tp["note"]:
                f.add_row(escape(tp["topic"]), escape(f"({tp['note']})"), "")
        console.print(f)
        for name, meta in info["metadata"].items():
            console.print(f"metadata {name!r}: {meta}", highlight=False, soft_wrap=True)
        for k, v in info.get("notes", {}).items():
            console.print(escape(f"{k}: {v}"), highlight=False, soft_wrap=True)
    else:
        t = Table(title=escape(title if files else f"{info['path']} ({info['format']})"))
        _key_column(t, "path", [p for p, _ in info["fields"]])
        t.add_column("type", overflow="fold")
        t.add_column("range", overflow="fold")
        stats = {s["path"]: s for s in info.get("stats", [])}
        for p, d in info["fields"]:
            t.add_row(escape(p), escape(d), escape(describe_range(stats[p])) if p in stats else "")
        console.print(t)
        for k, v in info.get("notes", {}).items():
            console.print(escape(f"{k}: {v}"), highlight=False, soft_wrap=True)


def info_cmd(
    ds: Annotated[Path, typer.Argument(help="A carf dataset directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    episodes: Annotated[bool, typer.Option("--episodes", help="List every episode: its id (what `carf annotate` "
                                           "and `carf view --episode` take), success, steps, K, annotations.")] = False,
) -> None:
    """Print a summary of a dataset: episodes, labels, steps, dimensions, cameras, stages."""
    from carf_data.core.info import episode_rows, summary
    from carf_data.core.store import Dataset

    with user_errors():
        dataset = Dataset.open(ds)
        s = summary(dataset)
        if s.get("failed"):
            from carf_data.annotate import reviews

            s["reviewed"] = reviews.counts(dataset)  # corrected / accepted / open failed episodes (`carf review`)
        rows = episode_rows(dataset) if episodes else None
    if as_json:
        console.print_json(json.dumps(s if rows is None else {**s, "episode_list": rows}, default=str))
        return
    if rows is not None:
        _print_episodes(ds, rows)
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


def _print_episodes(ds: Path, rows: list[dict]) -> None:
    from carf_data.core import schema as S

    t = Table(title=f"episodes of {escape(str(ds))} ({len(rows)})")
    t.add_column("episode_id", overflow="fold", no_wrap=False, min_width=12)
    for c in ("task", "success", "steps", "K", "failure_step", "annotations"):
        t.add_column(c, justify="left" if c == "task" else "right", overflow="fold")
    for r in rows:
        succ = {True: "yes", False: "no", None: "-"}[r[S.SUCCESS]]
        t.add_row(escape(r[S.EPISODE_ID]), escape(str(r[S.TASK] or "-")), succ, str(r[S.NUM_STEPS]),
                  "-" if r["K"] is None else str(r["K"]), "-" if r[S.FAILURE_STEP] is None else str(r[S.FAILURE_STEP]),
                  f"{r['annotations']} ({r['annotated_steps']} steps)" if r["annotations"] else "0")
    console.print(t)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the carf app."""
    app.command("ingest")(ingest_cmd)
    app.command("inspect")(inspect_cmd)
    app.command("info")(info_cmd)

"""`carf export DS --format lerobot --out DIR`: the curated episodes as a dataset another tool trains on."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from carf_cli import common
from carf_data.core import schema as S
from carf_data.export.config import DEFAULT_KEEP, ExportConfig

FORMATS = ("lerobot",)
_D = ExportConfig()


def export_cmd(
    ds: Annotated[Path, typer.Argument(help="A scored dataset folder (see `carf score`).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The folder to write (created; see --overwrite).")],
    fmt: Annotated[str, typer.Option("--format", help=f"Output format: {', '.join(FORMATS)}.")] = FORMATS[0],
    keep: Annotated[str, typer.Option(help=f"Comma-separated classes to export, of {', '.join(S.CLASSES)}. Each "
                                      "maximal run of kept steps becomes one episode: successful episodes whole, "
                                      "the progressive segments of failed ones.")] = ",".join(DEFAULT_KEEP),
    progressive_weight: Annotated[float | None, typer.Option(
        help="Weight of the progressive class in carf.weight (default: the paper's lambda1).")] = None,
    min_length: Annotated[int, typer.Option(help="Leave out exported episodes shorter than this many steps.")] =
    _D.min_length,
    camera: Annotated[list[str] | None, typer.Option(help="Export this camera (repeatable; default: all).")] = None,
    no_cameras: Annotated[bool, typer.Option("--no-cameras", help="Export no camera images.")] = False,
    fps: Annotated[int | None, typer.Option(help="Frames per second of the export (default: the rounded median "
                                            "of the episodes').")] = _D.fps,
    task: Annotated[str | None, typer.Option(help="Task string for episodes that have none.")] = _D.task,
    robot_type: Annotated[str | None, typer.Option(help="robot_type recorded in meta/info.json.")] = _D.robot_type,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier export in --out (only once the "
                                            "new one is complete).")] = _D.overwrite,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
) -> None:
    """Export successful episodes and the progressive segments of failed ones (or the classes --keep names),
    with per-frame carf.class, carf.importance and carf.weight, in a format LeRobot loads (docs/export.md)."""
    from carf_data.core.errors import CarfError
    from carf_data.core.store import Dataset
    from carf_data.export.lerobot import export_lerobot

    with common.user_errors():
        if fmt not in FORMATS:
            raise CarfError(f"unknown --format {fmt!r}", hint=f"choose from {', '.join(FORMATS)}")
        if no_cameras and camera:
            raise CarfError("--camera and --no-cameras contradict each other", hint="pass one of them")
        classes = tuple(c.strip() for c in keep.split(",") if c.strip())
        cfg = ExportConfig(keep=classes, progressive_weight=progressive_weight, min_length=min_length,
                           cameras=() if no_cameras else (tuple(camera) if camera else None), fps=fps, task=task,
                           robot_type=robot_type, overwrite=overwrite)
        dataset = Dataset.open(ds)
        with common.progress_bar(transient=True) as bar:
            job = bar.add_task("export", total=None)
            r = export_lerobot(dataset, out, cfg, on_episode=lambda done, total: bar.update(job, completed=done,
                                                                                             total=total))
        if as_json:
            import dataclasses
            import json

            common.console.print_json(json.dumps(dataclasses.asdict(r), default=str))
            return
        shares = ", ".join(f"{c} {r.class_frames[c]}" for c in S.CLASSES if c in r.class_frames)
        common.console.print(
            f"exported {r.episodes} episodes ({r.frames} frames: {shares}) at {r.fps} fps, "
            f"{len(r.tasks)} task(s), cameras: {', '.join(r.cameras) or 'none'} -> {escape(str(out))} "
            f"in {r.seconds:.1f} s", highlight=False, soft_wrap=True)
        for n in r.notices:
            common.err_console.print(f"[yellow]warning:[/] {escape(n)}", highlight=False, soft_wrap=True)
        common.console.print(f"load it with LeRobotDataset(\"local/{escape(out.name)}\", root=\"{escape(str(out))}\") "
                             "(docs/export.md)", highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    """Add `export` to the carf app."""
    app.command("export")(export_cmd)

"""`carf view DS`: the segment viewer in Rerun (the same view `carf score --view` opens)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from carf_cli import common
from carf_data.view.config import DEFAULTS as _CFG  # cheap: the package imports rerun only when used

_HELP = {
    "rrd": "Write the view's recordings to this folder (one .rrd per episode + dataset.rrd) and open nothing.",
    "serve": "Start the web viewer on 127.0.0.1 and print its address (it keeps running; stop it with kill).",
    "include_success": "Show successful episodes too (their progress label beside the prediction).",
    "tau1": "Re-classify from the stored g with this tau1 (g >= tau1: progressive); no scorer run.",
    "tau2": "Re-classify from the stored g with this tau2 (g <= tau2: failure-critical); no scorer run.",
    "episode": "Show only this episode (repeatable).",
    "name": "Name of the view: folder DS/views/<name>/ (default: from the thresholds, 'tau1=<tau1>_tau2=<tau2>').",
    "web_port": "With --serve: the web viewer's port on 127.0.0.1.",
    "grpc_port": "With --serve: the port the recordings are served from (gRPC) on 127.0.0.1.",
    "screenshot": "Also save a PNG of the default layout of the first episode (headless viewer; needs Vulkan).",
    "json": common.JSON_HELP,
}


def register(app: typer.Typer) -> None:
    """Add this module's commands to the carf app."""

    @app.command("view")
    def view(
        ds: Annotated[Path, typer.Argument(help="The dataset folder (scored by `carf score`).")],
        rrd: Annotated[Path | None, typer.Option("--rrd", help=_HELP["rrd"])] = None,
        serve: Annotated[bool, typer.Option("--serve/--no-serve", help=_HELP["serve"])] = False,
        include_success: Annotated[bool, typer.Option("--include-success", help=_HELP["include_success"])] = False,
        tau1: Annotated[float | None, typer.Option("--tau1", help=_HELP["tau1"])] = None,
        tau2: Annotated[float | None, typer.Option("--tau2", help=_HELP["tau2"])] = None,
        episode: Annotated[list[str] | None, typer.Option("--episode", help=_HELP["episode"])] = None,
        name: Annotated[str | None, typer.Option("--name", help=_HELP["name"])] = None,
        screenshot: Annotated[Path | None, typer.Option("--screenshot", help=_HELP["screenshot"])] = None,
        web_port: Annotated[int, typer.Option("--web-port", help=_HELP["web_port"])] = _CFG.web_port,
        grpc_port: Annotated[int, typer.Option("--grpc-port", help=_HELP["grpc_port"])] = _CFG.grpc_port,
        as_json: Annotated[bool, typer.Option("--json", help=_HELP["json"])] = False,
    ) -> None:
        """Inspect the segments of failed episodes in Rerun: importance g with the thresholds, the
        class of every chunk, progress, gripper, camera and the 3D path; one recording per episode."""
        from carf_data import view as viewer
        from carf_data.core.store import Dataset

        with common.user_errors():
            dataset = Dataset.open(ds)
            with common.progress_bar(transient=True) as bar:
                task = bar.add_task("view: episodes", total=None)
                result = viewer.show(dataset, rrd=rrd, serve=serve, include_success=include_success, name=name,
                                     tau1=tau1, tau2=tau2, episodes=episode or None,
                                     on_episode=lambda i, n: bar.update(task, completed=i, total=n),
                                     cfg=replace(_CFG, web_port=web_port, grpc_port=grpc_port))
            if not as_json:
                common.console.print(escape(result.message), highlight=False, soft_wrap=True)
            png = viewer.screenshot(result.path, screenshot) if screenshot is not None else None
            if as_json:
                common.print_json({"dataset": str(ds), "message": result.message, "path": result.path,
                                   "recordings": result.recordings, "url": result.url, "pid": result.pid,
                                   "screenshot": png})
            elif png is not None:
                common.console.print(f"screenshot: {escape(str(png))}", highlight=False)

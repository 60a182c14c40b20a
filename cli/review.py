"""`carf review DS`: the review page on 127.0.0.1 (see carf_data.review)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from carf_cli import common
from carf_data.review.config import DEFAULTS as _CFG  # cheap: no server, no polars

_HELP = {
    "port": "The port on 127.0.0.1 (0: any free port).",
    "author": "Who marks (default: $CARF_AUTHOR, else the login name).",
    "open": "Open the page in the default browser.",
    "json": "Print the page's address (and who marks) as one JSON object on stdout, then serve.",
}


def register(app: typer.Typer) -> None:
    """Add this module's commands to the carf app."""

    @app.command("review")
    def review(
        ds: Annotated[Path, typer.Argument(help="The dataset folder (scored by `carf score`).")],
        port: Annotated[int, typer.Option("--port", help=_HELP["port"])] = _CFG.port,
        author: Annotated[str | None, typer.Option("--author", help=_HELP["author"])] = None,
        open_: Annotated[bool, typer.Option("--open/--no-open", help=_HELP["open"])] = True,
        as_json: Annotated[bool, typer.Option("--json", help=_HELP["json"])] = False,
    ) -> None:
        """Review the failed episodes in the browser, the most uncertain first: drag over the timeline
        and press a class key to correct the scorer, `a` to accept an episode as it is. Every mark is
        saved to the `annotations` (or `reviews`) table at once; stop the server with Ctrl-C."""
        from carf_data.core.errors import CarfError
        from carf_data.review.server import Review, make_server

        with common.user_errors():
            if not 0 <= port <= 65535:
                raise CarfError(f"--port {port} is not a port", hint="give 0..65535 (0: any free port)")
            server = make_server(Review(ds, author=author, cfg=replace(_CFG, port=port)))
        author_ = server.RequestHandlerClass.review.author
        if as_json:
            common.print_json({"dataset": str(ds), "url": server.url, "author": author_})
        else:
            common.console.print(f"review page at {server.url} (marking as {escape(author_)}; Ctrl-C stops it)",
                                 highlight=False, soft_wrap=True)
        sys.stdout.flush()  # the address goes out now, even to a pipe
        if open_:
            import webbrowser

            webbrowser.open(server.url)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()

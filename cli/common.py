"""What every command shares: the consoles, the one-line error exit, progress bars."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console()
err_console = Console(stderr=True)


def progress_bar(transient: bool = False) -> Progress:
    """The progress bar every long stage uses (goes to stderr so stdout stays parseable)."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=transient,
    )


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a CarfError into one line on stderr and exit status 2 (no traceback)."""
    from carf_data.core.errors import CarfError

    try:
        yield
    except CarfError as e:
        from rich.markup import escape

        # escape: hints name TOML tables like [fields], which rich would swallow as markup.
        err_console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        sys.exit(2)

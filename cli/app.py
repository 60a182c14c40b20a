"""The `carf` command: one Typer app; each stage's commands live in a module of their own."""

from __future__ import annotations

import typer

from carf_cli import common, conventions  # noqa: F401 - conventions: how --help reads (see there)

app = typer.Typer(
    name="carf",
    help="Curate failed robot demonstrations into progressive and failure-critical segments, "
    "inspect them in Rerun, and train a flow-matching policy on both.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

def _version(value: bool) -> None:
    if value:
        from carf_data import __version__

        common.console.print(f"carf {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """carf: curate failed demonstrations for failure-aware imitation learning."""


# Each module adds its commands to `app` (or a sub-app) in register(app).
_COMMAND_MODULES = ("ingest", "label", "score", "annotate", "export", "view", "review", "train", "sim", "experiment", "demo")


def _register_all() -> None:
    import importlib

    for name in _COMMAND_MODULES:
        module = importlib.import_module(f"carf_cli.{name}")
        module.register(app)


_register_all()
common.check_all_options(app)  # every numeric option checked against its stated range (common.RANGES)


def main() -> None:
    with common.user_errors():
        app()


if __name__ == "__main__":
    main()

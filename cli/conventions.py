"""How every carf command's help reads, set once here rather than at each option (imported by app.py):

- a flag shows no value: Typer 0.29 prints ``--serve <bool>``, which reads as if ``--serve=false``
  were accepted (click rejects it); a flag that can be turned off is declared ``--serve/--no-serve``;
- arguments are named in capitals, as the README writes them: ``carf score DS``, ``carf eval RUN``
  (Typer prints the parameter's name, ``{ds}`` in one command and ``{dataset}`` in the next);
- one default style, ``(default: x)``: Typer's own ``[default: x]`` beside the hand-written
  ``(default: the run's)`` of options whose default is computed.

Typer has no setting for the first two; they wrap two of its display methods, and
``tests/test_cli_conventions.py`` fails if a Typer upgrade changes them. The third is set when help is
formatted, not at import: ``typer.rich_utils`` (and the ``rich.markdown`` it pulls in) costs about 0.08 s of
CPU, and Typer imports it only to show help or an error, so a command that runs (``carf ingest``) does not
pay for it (issue 30, the CLI's start-up).
"""

from __future__ import annotations

from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

DEFAULT_STRING = "(default: {})"


def _default_string(format_help):
    """``format_help`` with Typer's default string set to ours first (see the module docstring)."""

    def wrapped(self, ctx, formatter):
        import typer.rich_utils

        typer.rich_utils.DEFAULT_STRING = DEFAULT_STRING
        return format_help(self, ctx, formatter)

    return wrapped


TyperCommand.format_help = _default_string(TyperCommand.format_help)
TyperGroup.format_help = _default_string(TyperGroup.format_help)

_display_type_rich = TyperOption.display_type_rich


def _no_bool(self: TyperOption, ctx) -> str | None:
    """The value shown after an option in --help: none for a flag."""
    if getattr(self, "is_flag", False) and not getattr(self, "count", False):
        return None
    return _display_type_rich(self, ctx)


def _capitals(self: TyperArgument) -> str:
    return self.metavar if self.metavar is not None else str(self.name).upper()


TyperOption.display_type_rich = _no_bool
TyperArgument.display_name_raw = property(_capitals)

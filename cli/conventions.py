"""How every carf command's help reads, set once here rather than at each option (imported by app.py):

- a flag shows no value: Typer 0.29 prints ``--serve <bool>``, which reads as if ``--serve=false``
  were accepted (click rejects it); a flag that can be turned off is declared ``--serve/--no-serve``;
- arguments are named in capitals, as the README writes them: ``carf score DS``, ``carf eval RUN``
  (Typer prints the parameter's name, ``{ds}`` in one command and ``{dataset}`` in the next);
- one default style, ``(default: x)``: Typer's own ``[default: x]`` beside the hand-written
  ``(default: the run's)`` of options whose default is computed.

Typer has no setting for the first two; they wrap two of its display methods, and
``tests/test_cli_conventions.py`` fails if a Typer upgrade changes them.
"""

from __future__ import annotations

import typer.rich_utils
from typer.core import TyperArgument, TyperOption

DEFAULT_STRING = "(default: {})"

typer.rich_utils.DEFAULT_STRING = DEFAULT_STRING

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

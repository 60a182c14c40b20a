"""Every command's --help follows one convention (issue 24, item 7; cli/conventions.py): a flag shows no
value, arguments are in capitals (DS, RUN), one default style, every option has a help text."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

from carf_cli.app import app


def _commands() -> list[tuple[str, ...]]:
    out = []

    def walk(cmd, path: tuple[str, ...]) -> None:
        if hasattr(cmd, "commands"):  # a group (Typer 0.29 ships its own click)
            for name, sub in cmd.commands.items():
                walk(sub, (*path, name))
        else:
            out.append(path)

    walk(typer.main.get_command(app), ())
    return out


COMMANDS = _commands()


def test_every_command_is_walked():
    assert ("view",) in COMMANDS and ("score",) in COMMANDS and ("train",) in COMMANDS and len(COMMANDS) >= 12


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_help_follows_the_conventions(path):
    res = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    text = res.stdout
    assert "<bool>" not in text  # a flag takes no value (`--serve=false` is rejected)
    assert "[default:" not in text  # one style: (default: x)
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    for arg in re.findall(r"[{\[]([^}\]]+)[}\]]", usage.split("[OPTIONS]")[-1]):
        assert arg.rstrip(".") == arg.rstrip(".").upper(), usage  # DS, RUN, SRC...: as the README writes them
    cmd = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    for p in cmd.params:
        if p.param_type_name == "option" and p.name != "help":
            assert p.help, f"{' '.join(path)} {p.opts[0]} has no help"


def test_the_dataset_is_ds_everywhere_and_serve_can_be_turned_off():
    for path in (("view",), ("score",), ("train",), ("label",), ("audit",), ("info",), ("export",)):
        usage = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"}).stdout
        assert "{DS}" in usage, path
    for path in (("view",), ("score",)):
        assert "--no-serve" in CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"}).stdout

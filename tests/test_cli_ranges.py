"""Every numeric option of every command has a stated range (cli/common.py RANGES), checked before any work:
nan, inf, negative, zero and huge values are one line naming the option and exit 2, or go through where legal,
never a traceback and never a file written (issue 21). The options are read from the Typer app itself, so a new
command or option is covered without editing this file."""

from __future__ import annotations

import math
import typing

import pytest
import typer
from typer.testing import CliRunner

from carf_cli import common
from carf_cli.app import app
from carf_data.core.errors import CarfError

VALUES = ("nan", "inf", "-inf", "-1", "0", "1e300", str(10**30))


def _commands(group, prefix=()):
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name), cmd


def _numeric(p) -> bool:
    ann = p.type_descriptor.annotation
    return ann in (int, float) or any(a in (int, float) for a in typing.get_args(ann))


COMMANDS = list(_commands(typer.main.get_command(app)))
NUMERIC = [(path, cmd, p) for path, cmd in COMMANDS for p in cmd.params
           if getattr(p, "opts", None) and p.opts[0].startswith("--") and _numeric(p)]


def _base_args(cmd, tmp) -> list[str]:
    """The command's required arguments and options, each naming something that is not there (so the command, once
    past its options, stops at its first input with a one-line error and writes nothing)."""
    args: list[str] = []
    for p in cmd.params:
        if not p.required:
            continue
        ann = p.type_descriptor.annotation
        value = str(tmp / "missing" / p.name) if "Path" in str(ann) else "no-such-" + p.name
        if p.opts[0].startswith("--"):
            args += [p.opts[0], value]
        else:
            args.append(value)
    if any(o == "--samples" for p in cmd.params for o in getattr(p, "opts", ())):  # `carf demo`: no bundled sample
        args += ["--samples", str(tmp / "missing" / "samples")]
    return args


def test_every_numeric_option_states_its_range():
    assert len(NUMERIC) > 40  # the app's options were found (a broken walk would make the next test vacuous)
    missing = [f"carf {' '.join(path)} {p.opts[0]}" for path, cmd, p in NUMERIC
               if common.RANGES.get(f"{' '.join(path)} {p.opts[0]}", common.RANGES.get(p.opts[0])) is None]
    assert not missing, f"state their range in cli/common.py RANGES: {missing}"


def test_a_range_names_the_option_and_refuses_what_it_should():
    assert common.PORT.problem(70000) and common.PORT.problem(65535) is None and common.PORT.problem(0) is None
    assert common.SHARE.problem(float("nan")) and common.SHARE.problem(1.5) and common.SHARE.problem(1.0) is None
    assert common.POSITIVE.problem(0.0) and common.POSITIVE.problem(1e-9) is None
    assert common.NON_NEGATIVE.problem(-1.0) and common.NON_NEGATIVE.problem(math.inf)


@pytest.mark.parametrize(("path", "cmd", "param"), NUMERIC, ids=[f"{' '.join(p)} {q.opts[0]}" for p, _, q in NUMERIC])
def test_out_of_range_values_are_one_line_and_write_nothing(path, cmd, param, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # `carf demo`'s default --out is relative
    opt = param.opts[0]
    rng = common.RANGES.get(f"{' '.join(path)} {opt}", common.RANGES.get(opt))
    for value in VALUES:
        res = CliRunner().invoke(app, [*path, *_base_args(cmd, tmp_path), opt, value])
        out = res.output
        if isinstance(res.exception, CarfError):  # a command body without user_errors(): main() prints it as one line
            out = f"error: {res.exception}\n"
        else:
            assert res.exception is None or isinstance(res.exception, SystemExit), (value, out, res.exception)
            assert res.exit_code == 2, (value, out)  # legal values stop at the missing input, also with exit 2
        assert "Traceback" not in out, (value, out)
        is_int = int in (param.type_descriptor.annotation, *typing.get_args(param.type_descriptor.annotation))
        try:
            parsed = int(value) if is_int else float(value)
        except ValueError:  # nan / inf / 1e300 for an integer option: the parser refuses, naming the option
            assert opt in out, (value, out)
            continue
        if rng.problem(parsed):
            assert f"{opt} {parsed!r}" in out and len(out.strip().splitlines()) == 1, (value, out)
        else:
            assert opt not in out.split("(")[0], (value, out)  # refused for the missing input, not the value
        assert [p for p in tmp_path.rglob("*")] == [], (value, out)  # nothing written

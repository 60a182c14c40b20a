"""What every command shares: the consoles, the one-line error exit, progress bars, the numeric options' ranges."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from carf_train.config import MAX_HOLDOUT  # cheap (no torch): the held-out share's bound, defined there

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


JSON_HELP = "Print the result as one JSON object on stdout (the progress bar and warnings stay on stderr)."


def print_json(obj: dict) -> None:
    """``--json``: one JSON object on stdout, what the command's human output says (paths as strings)."""
    import json

    console.print_json(json.dumps(obj, default=str))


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


# ---- numeric options: one stated range each, checked before any work ------------------------------------------
@dataclass(frozen=True)
class Range:
    """The values a numeric option takes: always finite, then ``lo <= v <= hi`` (``lo < v`` when ``lo_open``)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False

    def problem(self, value: float) -> str | None:
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number, {self.text()}"
        if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
            return f"must be {self.text()}"
        if self.hi is not None and value > self.hi:
            return f"must be {self.text()}"
        return None

    def text(self) -> str:
        lo = None if self.lo is None else f"{'>' if self.lo_open else '>='} {self.lo:g}"
        hi = None if self.hi is None else f"<= {self.hi:g}"
        if lo and hi:
            return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"
        return lo or hi or "any finite number"


SEED = Range(0, 2**32 - 1)  # what numpy and torch both accept
COUNT = Range(1, 10**9)  # workers, epochs, steps, episodes, sizes
COUNT0 = Range(0, 10**9)  # the same, where 0 means none (or: the default)
PORT = Range(0, 65535)
SHARE = Range(0, 1)  # a probability, a fraction
POSITIVE = Range(0, 1e6, lo_open=True)  # rates, widths, weights
NON_NEGATIVE = Range(0, 1e6)
G = Range(-1, 1)  # an importance threshold: g lies in [-1, 1]
SECONDS = Range(0, 1e6)

# Every numeric option of every command, by its name (`command --name` for one command's own range).
# tests/test_cli_ranges.py fails on a numeric option that has no entry here.
RANGES: dict[str, Range] = {
    "--seed": SEED, "--label-seed": SEED, "--workers": COUNT, "--jobs": COUNT, "--limit": COUNT,
    "--web-port": PORT, "--grpc-port": PORT,
    "--tau1": G, "--tau2": G, "--budget": SHARE, "--val-share": SHARE,
    "--progressive-weight": NON_NEGATIVE, "--min-length": COUNT, "--fps": COUNT,
    "--epochs": COUNT, "--blind-spot-epochs": COUNT, "--steps": COUNT, "--lr": POSITIVE, "--batch-size": COUNT,
    "--hidden": COUNT, "--blocks": COUNT, "--n-obs": COUNT, "--lambda1": NON_NEGATIVE, "--lambda2": NON_NEGATIVE, "--repulsion-margin": POSITIVE,
    "--flow-steps": COUNT, "--n-action-steps": COUNT, "--guidance-scale": NON_NEGATIVE, "--threads": COUNT0,
    "--episodes": COUNT, "--record": COUNT0, "--batch-envs": COUNT, "--rollouts": COUNT0,
    "--beta": POSITIVE, "--t0": COUNT0, "--close-threshold": SHARE, "--open-threshold": SHARE,
    "--min-dwell": SECONDS, "--min-swing": SHARE, "--variants": COUNT0, "--perturbations": COUNT0, "--width": COUNT,
    "--success": COUNT0, "--failures": COUNT0, "--natural": COUNT0, "--natural-sigma": NON_NEGATIVE,
    "--stop-after": COUNT, "--image-size": Range(16, 4096), "--image-hz": Range(0.1, 1e3),
    "--jpeg-quality": Range(1, 95), "--noise": NON_NEGATIVE, "--remove": Range(0, 2**63 - 1),
    "--port": PORT, "--fail-batch-size": COUNT, "--holdout-fraction": Range(0, MAX_HOLDOUT), "--samples-per-chunk": COUNT,
}


def option_ranges(fn: Callable) -> dict[str, tuple[str, Range | None]]:
    """python parameter name -> (option name, stated range) for every int or float parameter of command ``fn``."""
    import inspect
    import typing

    hints = typing.get_type_hints(fn, include_extras=True)
    out: dict[str, tuple[str, Range | None]] = {}
    for name, param in inspect.signature(fn).parameters.items():
        hint, info = hints.get(name), param.default
        if typing.get_origin(hint) is typing.Annotated:
            hint, *meta = typing.get_args(hint)
            info = next((m for m in meta if hasattr(m, "param_decls")), info)
        if not _numeric(hint) or not hasattr(info, "param_decls"):
            continue
        decls = [d for d in (info.param_decls or ()) if d.startswith("--")]
        opt = (decls[0].split("/")[0] if decls else "--" + name.replace("_", "-"))
        out[name] = (opt, None)
    command = getattr(fn, "carf_command", "")
    return {k: (opt, RANGES.get(f"{command} {opt}", RANGES.get(opt))) for k, (opt, _) in out.items()}


def _numeric(hint: Any) -> bool:
    import typing

    if hint in (int, float):
        return True
    return any(_numeric(a) for a in typing.get_args(hint) if a is not type(None))


def checked(fn: Callable, command: str) -> Callable:
    """``fn`` (a command) with its numeric options checked against their stated ranges before it runs: a value
    out of range is one line naming the option and its range, exit 2, nothing done."""
    import functools

    fn.carf_command = command  # type: ignore[attr-defined]
    ranges = option_ranges(fn)

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        from carf_data.core.errors import CarfError

        with user_errors():
            for name, (opt, rng) in ranges.items():
                value = kwargs.get(name)
                for v in value if isinstance(value, (list, tuple)) else [value]:
                    if v is None or isinstance(v, bool):
                        continue
                    problem = (rng or Range()).problem(v)
                    if problem:
                        raise CarfError(f"{opt} {v!r} {problem}", hint=f"see `carf {command} --help`")
        return fn(*args, **kwargs)

    return run


def check_all_options(app: Any, prefix: str = "") -> None:
    """Wrap every command of ``app`` (and of its sub-apps) with :func:`checked`."""
    for info in app.registered_commands:
        name = info.name or info.callback.__name__.replace("_", "-")
        info.callback = checked(info.callback, f"{prefix}{name}")
    for group in app.registered_groups:
        check_all_options(group.typer_instance, f"{prefix}{group.name or group.typer_instance.info.name} ")

"""carf_data.executor.local.run_tasks: the caller plus N - 1 helpers run every task once, in any split, and
report what one process would (results in order, exceptions re-raised, a dead helper a CarfError)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from carf_data.core.errors import CarfError
from carf_data.executor.local import run_tasks


def square(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


def fail_on(x: int, bad: int) -> int:
    if x == bad:
        raise ValueError(f"task {x} failed")
    return x


def die_in_helper(x: int, parent: int, flag: str) -> int:
    """In a helper: mark that a helper ran, then die. In the caller: wait for that mark, so a helper is
    certain to take a task (the caller would otherwise finish them all on a slow machine)."""
    if os.getpid() != parent:
        Path(flag).write_text("")
        os._exit(3)
    deadline = time.monotonic() + 120
    while not Path(flag).exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    return x


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_every_task_once_in_order(workers):
    done: list[int] = []
    out = run_tasks(square, [(i,) for i in range(12)], workers, on_done=done.append)
    assert [r for r, _pid in out] == [i * i for i in range(12)]
    assert sorted(done) == list(range(12))
    if workers == 1:
        assert {pid for _r, pid in out} == {os.getpid()}


def test_a_task_exception_is_raised_as_in_one_process():
    with pytest.raises(ValueError, match="task 0 failed"):  # task 0: the first a helper takes
        run_tasks(fail_on, [(i, 0) for i in range(4)], 2)


def test_a_dead_helper_is_one_carf_error(tmp_path):
    flag = str(tmp_path / "helper_ran")
    with pytest.raises(CarfError, match="helper process died"):
        run_tasks(die_in_helper, [(i, os.getpid(), flag) for i in range(6)], 2)

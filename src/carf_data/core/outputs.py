"""Output folders: carf deletes or overwrites only what it wrote.

Every command that writes a folder the user names (``carf view --rrd``, ``carf score --rrd``, ``carf export --out``,
``carf train --out``, ``carf audit --out``, ``carf sim record --out``, an experiment's recordings) claims it first
with :func:`claim`, before any work:

- a folder that is not there, or is empty, is carf's to fill;
- a folder that holds carf's marker ``.carf-output.json`` (written when carf made it, naming the command and
  listing every file it wrote) is carf's, if the marker names the same command and nothing else has been put in it;
- anything else (the user's files, another tool's dataset, a file) is refused with one CarfError, before anything
  is written or deleted.

Replacing a previous output removes only the files its marker lists (:func:`remove_listed`), then the folders they
leave empty; a folder is never deleted whole. A folder inside a dataset that carf keeps there by its own choice
(``DS/views/<name>``, ``DS/runs/<method>``) is confined (core/confine.py) and, when it predates the marker, treated
as carf's (``owned=True``).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from carf_data.core.errors import CarfError
from carf_data.core.schema import MANIFEST

MARKER = ".carf-output.json"


@dataclass(frozen=True)
class Output:
    """A folder carf may write: ``previous`` lists the files of the earlier output there (relative, POSIX)."""

    path: Path
    command: str
    previous: tuple[str, ...] = ()


def read_marker(folder: Path) -> dict | None:
    """The marker of ``folder`` (``{"command": ..., "files": [...]}``), or None if it has none that parses."""
    try:
        m = json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or not isinstance(m.get("command"), str) or not isinstance(m.get("files"), list) \
            or not all(isinstance(f, str) for f in m["files"]):
        return None
    return m


def list_files(folder: Path) -> list[str]:
    """Every file below ``folder`` (relative POSIX paths, sorted), the marker left out; symlinks count as files."""
    out = []
    for dirpath, dirnames, filenames in os.walk(folder):
        base = Path(dirpath)
        out += [(base / f).relative_to(folder).as_posix() for f in filenames]
        out += [(base / d).relative_to(folder).as_posix() for d in dirnames if (base / d).is_symlink()]
    return sorted(f for f in out if f != MARKER)


def dataset_above(path: Path) -> Path | None:
    """The carf dataset folder that holds ``path`` (``path`` itself or one of its parents), or None."""
    p = path.resolve()
    for folder in (p, *p.parents):
        if (folder / MANIFEST).is_file():
            return folder
    return None


def output_above(path: Path) -> tuple[Path, str] | None:
    """(folder, command) of the carf output that holds ``path`` (itself or a parent), or None."""
    p = path.resolve()
    for folder in (p, *p.parents):
        m = read_marker(folder)
        if m is not None:
            return folder, m["command"]
    return None


def claim(path: str | os.PathLike, command: str, option: str, *, owned: bool = False,
          in_dataset: bool = True, replace: bool = True) -> Output:
    """Check that carf may write the folder ``path`` for ``carf command`` (read only: nothing is written).

    ``option``: how the user named it (``--rrd``), for the message. ``owned``: a folder carf chose inside the
    dataset, carf's even without a marker. ``in_dataset=False``: refuse a folder inside a carf dataset (an export
    must not land inside one). ``replace=False``: refuse a previous output too (``carf export`` without
    ``--overwrite``)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise CarfError(f"{option} exists and is not a folder", path=str(path), hint=f"pass another {option}")
    if not in_dataset:
        above = dataset_above(path)
        if above is not None:
            raise CarfError(f"{option} is inside the carf dataset {above}", path=str(path),
                            hint=f"pass an {option} outside the dataset folder")
    if not path.is_dir():
        return Output(path, command)
    files = list_files(path)
    marker = read_marker(path)
    if not files and marker is None:
        return Output(path, command)
    if marker is None:
        if owned:
            return Output(path, command, tuple(files))
        raise CarfError(f"{option} already exists and is not empty, and carf did not write it (no {MARKER}; it holds "
                        f"e.g. {files[0]}); not touching it",
                        path=str(path), hint=f"pass a new or empty folder as {option}")
    if marker["command"] != command:
        raise CarfError(f"{option} holds the output of `carf {marker['command']}`, not of `carf {command}`",
                        path=str(path), hint=f"pass another {option}")
    listed = set(marker["files"])
    listed |= {f for f in files if f.split(".tmp", 1)[0] in listed}  # a listed file's temporary, left by a kill
    foreign = [f for f in files if f not in listed]
    if foreign:
        raise CarfError(f"{option} holds {len(foreign)} file(s) carf did not write (e.g. {foreign[0]}); not "
                        "replacing it", path=str(path), hint=f"move them out, or pass another {option}")
    if not replace and files:
        raise CarfError(f"{option} already exists and holds an earlier `carf {command}` output", path=str(path),
                        hint=f"pass another {option}, or --overwrite to replace it")
    return Output(path, command, tuple(sorted(listed)))


def claim_file(path: str | os.PathLike, option: str, ours: Callable[[Path], bool] | None = None) -> None:
    """Check that carf may write the file ``path`` (read only): it is not there, or the carf output folder that
    holds it lists it, or ``ours(path)`` recognises it as carf's (an earlier result of the same command)."""
    path = Path(path)
    if path.is_dir():
        raise CarfError(f"{option} is a folder, not a file", path=str(path), hint=f"pass another {option}")
    if not path.exists() and not path.is_symlink():
        return
    above = output_above(path.parent)
    if above is not None:
        m = read_marker(above[0]) or {"files": []}
        if path.parent.resolve().joinpath(path.name).relative_to(above[0]).as_posix() in m["files"]:
            return
    if ours is not None and not path.is_symlink() and ours(path):
        return
    raise CarfError(f"{option} exists and carf did not write it; not overwriting it", path=str(path),
                    hint=f"pass another {option}, or move the file away")


def add_files(paths: list[Path]) -> None:
    """List files just written inside a carf output folder (an eval's result in a run folder) in its marker, so
    that replacing that output later removes them too and nothing else."""
    for p in paths:
        above = output_above(p.parent)
        if above is not None:
            m = read_marker(above[0]) or {"files": []}
            rel = p.parent.resolve().joinpath(p.name).relative_to(above[0]).as_posix()
            if rel not in m["files"]:
                write_marker(above[0], m.get("command", above[1]), [*m["files"], rel])


def write_marker(folder: Path, command: str, files: list[str] | tuple[str, ...]) -> None:
    """Mark ``folder`` as ``carf command``'s output holding ``files`` (atomically: a temporary file, a rename)."""
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f"{MARKER}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.write_text(json.dumps({"command": command, "files": sorted(set(files))}, indent=1) + "\n")
    os.replace(tmp, folder / MARKER)


def begin(out: Output, planned: list[str] | tuple[str, ...] = ()) -> None:
    """Create the folder (if needed) and mark it as carf's now, before its files are written, listing the earlier
    output's files and the ``planned`` ones: a run killed half way leaves a folder the next run may replace."""
    write_marker(out.path, out.command, [*out.previous, *planned])


def finish(out: Output, files: list[str] | tuple[str, ...]) -> None:
    """After writing ``files`` into ``out.path`` in place: remove the earlier output's files that are not among
    them, and list ``files`` in the marker."""
    remove_listed(out.path, [f for f in out.previous if f not in set(files)], keep_folder=True)
    write_marker(out.path, out.command, files)


def remove_listed(folder: Path, files: list[str] | tuple[str, ...], keep_folder: bool = False) -> list[str]:
    """Delete the ``files`` (relative to ``folder``) and the marker, then every folder they leave empty, and
    ``folder`` itself when empty (unless ``keep_folder``). Nothing else is deleted. Returns what was left."""
    root = folder.resolve()
    for rel in files:
        p = folder / rel
        if Path(os.path.normpath(root / rel)).is_relative_to(root) and (p.is_file() or p.is_symlink()):
            p.unlink(missing_ok=True)
    if not keep_folder:
        (folder / MARKER).unlink(missing_ok=True)
    for dirpath, _, _ in sorted(os.walk(folder), key=lambda w: -len(w[0])):  # deepest first
        d = Path(dirpath)
        if d == folder and keep_folder:
            continue
        try:
            d.rmdir()  # only ever an empty folder
        except OSError:
            pass
    return list_files(folder) if folder.is_dir() else []


def publish(tmp: Path, out: Output) -> None:
    """Put the finished folder ``tmp`` (marked by its writer) at ``out.path``: the earlier output is moved aside,
    the new one renamed into place, then only the earlier output's listed files are deleted."""
    old = None
    if out.path.exists():
        old = out.path.with_name(f".{out.path.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        os.replace(out.path, old)
    os.replace(tmp, out.path)
    if old is not None:
        left = remove_listed(old, out.previous)
        if left:  # something appeared between the claim and now: keep it where the user can see it
            os.replace(old, out.path.with_name(f"{out.path.name}.kept-{uuid.uuid4().hex[:8]}"))


def scratch(out: Output) -> Path:
    """A new temporary folder beside ``out.path``, to write the output into before :func:`publish`."""
    out.path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.path.with_name(f".{out.path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    return tmp


def recover(path: Path) -> None:
    """Clean up after a run writing ``path`` that was killed (its process gone): its temporary folder is deleted;
    an earlier output it had moved aside (killed between the two renames of :func:`publish`, so ``path`` is
    missing) is put back, or else its listed files are deleted."""
    if not path.parent.is_dir():
        return
    for p in sorted(path.parent.glob(f".{path.name}.*-*-*")):
        kind, _, rest = p.name[len(path.name) + 2:].partition("-")
        pid = rest.split("-")[0]
        if kind not in ("tmp", "old") or not pid.isdigit() or _alive(int(pid)) or not p.is_dir() or p.is_symlink():
            continue
        if kind == "old" and not path.exists():
            os.replace(p, path)
        elif kind == "old":
            m = read_marker(p)
            remove_listed(p, m["files"] if m else [])
        else:
            discard(p)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def discard(tmp: Path) -> None:
    """Delete a temporary folder from :func:`scratch` that was not published: only the files in it (carf wrote
    every one of them into a folder it made itself)."""
    if tmp.is_dir():
        remove_listed(tmp, list_files(tmp))

"""Where an episode's success label comes from, tried in the mapping's ``[labels] success`` order.

- ``metadata``: the MCAP metadata record (``[labels] metadata_name``, key ``[labels] metadata_key``);
- ``next.success``: LeRobot's per-frame ``next.success`` column (the episode succeeded if any frame says so);
- ``mask``: robomimic ``mask/<success_mask>`` / ``mask/<failure_mask>`` demo lists;
- ``csv``: a sidecar CSV (``[labels] csv``, relative to the SRC root) with columns ``file`` or
  ``episode_id``, and ``success``; or ``episode_index`` (an episode's position in its file: a Zarr store's
  ``meta/episode_ends``), alone or with ``file``;
- ``path``: regular expressions on the path relative to the SRC root (``success/`` and ``failure/`` folders), or
  on the path an episode names itself when its reader records one (RLDS: ``episode_metadata/file_path``);
- ``reward``: the last step's reward > 0 (RLDS ``steps/reward``), only when named.

The first source that has a label wins; an episode none of them labels keeps ``success`` null and
ingest reports it, with what it found instead (``metadata_hint``). ``[labels] all = "success"`` (or
``"failure"``) labels every episode without reading any source (simulator demonstrations).

Values: ``[labels] success_values`` / ``failure_values`` when given (case-insensitive; with only one of
them, any other value is the other outcome), else the usual words (true/false, 1/0, yes/no, success/failure).
"""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path

from carf_data.core.errors import CarfError
from carf_data.ingest.mapping import LabelsSection

_TRUE = {"true", "1", "yes", "success", "succeeded", "t", "y"}
_FALSE = {"false", "0", "no", "failure", "failed", "fail", "f", "n"}


def parse_label(v: object, *, path: str, where: str, cfg: LabelsSection | None = None,
                key: str = "success") -> bool | None:
    """A success value from text or a number (read with the mapping's value lists); empty means no label."""
    if v is None:
        return None
    if isinstance(v, bool):
        return v
    s = str(v).strip().lower()
    if s == "":
        return None
    ok, bad = (cfg.success_values, cfg.failure_values) if cfg is not None else ((), ())
    if ok or bad:
        if s in ok:
            return True
        if s in bad:
            return False
        if ok and bad:
            raise CarfError(f"{where}: {key} = {v!r} is in neither [labels] success_values {list(ok)} nor "
                            f"failure_values {list(bad)}", path=path, hint="add it to one of the two lists")
        return not ok  # only success_values: anything else failed (and the other way round)
    if s in _TRUE:
        return True
    if s in _FALSE:
        return False
    raise CarfError(f"{where}: {key} = {v!r} is not a boolean", path=path,
                    hint='write "true" or "false", or list the values under [labels] success_values / failure_values')


def metadata_hint(records: dict[str, dict[str, str]], cfg: LabelsSection) -> str:
    """What the file holds instead, when the metadata record or its key is missing (for the unlabeled warning)."""
    def keys(d: dict[str, str]) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in list(d.items())[:6]) or "no keys"

    rec = records.get(cfg.metadata_name)
    if rec is not None:
        return (f"metadata record {cfg.metadata_name!r} has no key {cfg.metadata_key!r} ({keys(rec)}): set "
                "[labels] metadata_key, and success_values / failure_values if its values are not true/false")
    if records:
        found = "; ".join(f"{n!r} ({keys(d)})" for n, d in list(records.items())[:4])
        return f"no metadata record {cfg.metadata_name!r}; records found: {found}: set [labels] metadata_name"
    return "the file has no metadata records"


def csv_path(root: Path, cfg: LabelsSection) -> Path | None:
    """The sidecar CSV of the recordings under ``root`` (``[labels] csv``), or None when none is mapped or there."""
    if not cfg.csv:
        return None
    p = Path(cfg.csv)
    p = p if p.is_absolute() else root / p
    return p if p.is_file() else None


CSV_COLUMNS = "columns `file` (or `episode_id`, or `episode_index`) and `success`"  # what a labels CSV needs, for the messages


def load_csv(root: Path, cfg: LabelsSection) -> dict[str, bool]:
    """The sidecar CSV's labels, keyed by file (relative to the root, as written) and by episode id."""
    p = csv_path(root, cfg)
    if p is None:
        return {}
    header, rows = _read_csv(p)
    key = next((c for c in ("file", "episode_id", "path") if c in header), None)
    if (key is None and "episode_index" not in header) or "success" not in header:
        raise CarfError(f"line 1 of the labels CSV (the header) has columns {header}; it needs {CSV_COLUMNS}",
                        path=str(p))
    k_at = header.index(key) if key is not None else None
    i_at = header.index("episode_index") if "episode_index" in header else None
    s_at = header.index("success")
    out: dict[str, bool] = {}
    for line, row in rows:
        k = row[k_at].strip() if k_at is not None else ""
        if i_at is not None:  # a row of one episode of a many-episode file: "<file>#<index>"
            k = f"{k}#{_index(row[i_at], p, line)}"
        label = parse_label(row[s_at], path=str(p), where=f"line {line} ({key or 'episode_index'} {k})", cfg=cfg)
        if label is not None and k:
            out[k] = label
    return out


def _index(v: object, p: Path, line: int) -> int:
    try:
        i = int(str(v).strip())
    except ValueError:
        raise CarfError(f"line {line} of the labels CSV: episode_index {v!r} is not an integer", path=str(p)) from None
    if i < 0:
        raise CarfError(f"line {line} of the labels CSV: episode_index {i} is negative", path=str(p))
    return i


def _read_csv(p: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """(header, [(line, row), ...]) of a labels CSV: every row as wide as the header, else a CarfError naming the
    line (a reader's own message would name neither the line nor the columns a user must write)."""
    hint = f"a labels CSV has a header line and one row per recording, with {CSV_COLUMNS}"
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise CarfError(f"the labels CSV is not UTF-8 text (byte {e.start} is {e.object[e.start:e.start + 1]!r}); "
                        f"it needs {CSV_COLUMNS}", path=str(p), hint=hint) from None
    except OSError as e:
        raise CarfError(f"cannot read the labels CSV ({e.strerror})", path=str(p)) from None
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    header: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    line = 1
    try:
        for row in reader:
            if header is None:
                header = [c.strip() for c in row]
            elif row and any(c.strip() for c in row):
                if len(row) != len(header):
                    raise CarfError(f"line {line} of the labels CSV has {len(row)} field(s), the header "
                                    f"{len(header)} ({', '.join(header)}); it needs {CSV_COLUMNS}",
                                    path=str(p), hint=hint)
                rows.append((line, row))
            line = reader.line_num + 1
    except csv.Error as e:
        raise CarfError(f"line {line} of the labels CSV does not parse ({e}); it needs {CSV_COLUMNS}", path=str(p),
                        hint=hint) from None
    if header is None:
        raise CarfError(f"the labels CSV is empty; it needs {CSV_COLUMNS}", path=str(p), hint=hint)
    return header, rows


def from_path(rel: str, cfg: LabelsSection) -> bool | None:
    """True/False when the path matches exactly one of the success / failure patterns."""
    ok = re.search(cfg.success_pattern, rel) is not None
    bad = re.search(cfg.failure_pattern, rel) is not None
    if ok == bad:
        return None
    return ok


def resolve(episode_id: str, rel: str, recorded: dict[str, bool], cfg: LabelsSection,
            csv: dict[str, bool], index: int | None = None) -> tuple[bool | None, str | None]:
    """(success, the label source it came from), or (None, None) when no source labels the episode."""
    if cfg.all is not None:
        return cfg.all == "success", "all"
    for src in cfg.success:
        if src in ("metadata", "next.success", "mask", "reward"):
            if src in recorded:
                return bool(recorded[src]), src
        elif src == "csv":
            keys = [episode_id, rel, rel.rsplit("/", 1)[-1]]
            if index is not None:  # a row keyed by episode_index, with or without the file
                keys += [f"{rel}#{index}", f"{rel.rsplit('/', 1)[-1]}#{index}", f"#{index}"]
            for key in keys:
                if key in csv:
                    return csv[key], src
        elif src == "path":
            label = recorded["path"] if "path" in recorded else from_path(rel, cfg)
            if label is not None:
                return label, src
    return None, None

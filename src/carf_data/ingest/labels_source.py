"""Where an episode's success label comes from, tried in the mapping's ``[labels] success`` order.

- ``metadata``: the MCAP metadata record (``[labels] metadata_name``, key ``[labels] metadata_key``);
- ``next.success``: LeRobot's per-frame ``next.success`` column (the episode succeeded if any frame says so);
- ``mask``: robomimic ``mask/<success_mask>`` / ``mask/<failure_mask>`` demo lists;
- ``csv``: a sidecar CSV (``[labels] csv``, relative to the SRC root) with columns ``file`` or
  ``episode_id``, and ``success``; or ``episode_index`` (an episode's position in its file: a Zarr store's
  ``meta/episode_ends``), alone or with ``file``;
- ``path``: regular expressions on the path relative to the SRC root (``success/`` and ``failure/`` folders).

The first source that has a label wins; an episode none of them labels keeps ``success`` null and
ingest reports it, with what it found instead (``metadata_hint``). ``[labels] all = "success"`` (or
``"failure"``) labels every episode without reading any source (simulator demonstrations).

Values: ``[labels] success_values`` / ``failure_values`` when given (case-insensitive; with only one of
them, any other value is the other outcome), else the usual words (true/false, 1/0, yes/no, success/failure).
"""

from __future__ import annotations

import re
from pathlib import Path

import polars as pl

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


def load_csv(root: Path, cfg: LabelsSection) -> dict[str, bool]:
    """The sidecar CSV's labels, keyed by file (relative to the root, as written) and by episode id."""
    p = csv_path(root, cfg)
    if p is None:
        return {}
    try:
        df = pl.read_csv(p, infer_schema=False)
    except pl.exceptions.PolarsError as e:
        raise CarfError(f"cannot read the labels CSV ({e})", path=str(p)) from None
    key = next((c for c in ("file", "episode_id", "path") if c in df.columns), None)
    if (key is None and "episode_index" not in df.columns) or "success" not in df.columns:
        raise CarfError(f"labels CSV needs columns `file` (or `episode_id`, or `episode_index`) and `success`; it has "
                        f"{df.columns}", path=str(p))
    keys = df[key].to_list() if key is not None else [""] * df.height
    if "episode_index" in df.columns:  # rows of one episode of a many-episode file: "<file>#<index>"
        keys = [f"{(k or '').strip()}#{_index(i, p)}" for k, i in zip(keys, df["episode_index"].to_list(), strict=True)]
    out: dict[str, bool] = {}
    for k, v in zip(keys, df["success"].to_list(), strict=True):
        label = parse_label(v, path=str(p), where=f"row {k}", cfg=cfg)
        if label is not None and k is not None:
            out[str(k).strip()] = label
    return out


def _index(v: object, p: Path) -> int:
    try:
        i = int(str(v).strip())
    except ValueError:
        raise CarfError(f"labels CSV: episode_index {v!r} is not an integer", path=str(p)) from None
    if i < 0:
        raise CarfError(f"labels CSV: episode_index {i} is negative", path=str(p))
    return i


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
        if src in ("metadata", "next.success", "mask"):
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
            label = from_path(rel, cfg)
            if label is not None:
                return label, src
    return None, None

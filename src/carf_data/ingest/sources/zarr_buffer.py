"""Zarr replay buffers, the layout diffusion_policy's ``ReplayBuffer`` and UMI write: many episodes per store.

::

    store.zarr/  (a folder, or one file store.zarr.zip)
      data/<key>          one array per signal, (N, ...) rows: every episode's steps one after another
      meta/episode_ends   int (n_episodes,): the row after each episode's last (episode i is rows
                          episode_ends[i-1] .. episode_ends[i])

The mapping names keys relative to ``data/`` with the HDF5 selectors: ``state = ["robot0_eef_pos",
"robot0_gripper_width"]``, ``action = "action"``, ``gripper = "robot0_gripper_width[0]"``; a camera is a uint8
(N, H, W, 3) key (``[cameras] wrist = "camera0_rgb"``), decoded with its codec and encoded to JPEG per frame.
Image codecs of ``imagecodecs`` (UMI's JPEG XL, JPEG 2000, JPEG) are registered with numcodecs when
``imagecodecs`` is installed; an array whose codec is missing is an error naming it.

No timestamps: step i is at i / fps, ``[source] fps`` (required). No outcome either: labels come from a sidecar CSV
keyed by ``episode_index`` (the episode's position in ``meta/episode_ends``; with a ``file`` column when one CSV
covers several stores), or from the store's path (``success/`` / ``failure/`` folders). Episode ids:
"<store path without .zarr>/episode_000012" (relative to the SRC root). The store is one unit (hashed, every file of a folder store, and written as one
part). Zarr carries no checksum unless an array has a checksum codec: a store without one gets a warning saying so.
A chunk file missing from the store cannot be told from one zarr left out because it held only the fill value
(zarr 3 leaves those out by default), so it reads as the fill value: the warning says that too.

``zarr`` and ``numcodecs`` come with the ``formats`` extra (``pip install 'carf[formats]'``).
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import JPEG_QUALITY, EpisodeData, Frames, Unit, unreadable
from carf_data.ingest.sources import fields as F

EXTRA = "formats"
SUFFIX_DIR = ".zarr"
SUFFIX_ZIP = ".zarr.zip"
ENDS = "meta/episode_ends"
CHECKSUM_CODECS = ("crc32", "crc32c", "adler32", "fletcher32", "jenkins_lookup3")
NO_CHECKSUM = ("cannot be checked for corruption: no array of this Zarr store has a checksum codec "
               "(crc32c, fletcher32, ...), so a flipped byte inside a chunk goes undetected, and a chunk file lost "
               "from it reads as the fill value (zarr omits chunks that hold only the fill value)")
_registered = False


def require() -> Any:
    """The zarr package (with imagecodecs' codecs registered when installed), or a CarfError naming the extra."""
    global _registered
    try:
        import numcodecs  # noqa: F401
        import zarr
    except ImportError:
        raise CarfError("reading Zarr stores needs the `zarr` and `numcodecs` packages",
                        hint=f"pip install 'carf[{EXTRA}]'") from None
    if not _registered:
        try:
            from imagecodecs.numcodecs import register_codecs

            register_codecs()
        except ImportError:  # without imagecodecs, an image array compressed with it is an error naming the codec
            pass
        _registered = True
    return zarr


def is_store(path: Path) -> bool:
    name = path.name.lower()
    if name.endswith(SUFFIX_ZIP):
        return path.is_file()
    return name.endswith(SUFFIX_DIR) and path.is_dir() and any((path / m).is_file() for m in (".zgroup", "zarr.json"))


def store_name(path: Path) -> str:
    """The path without ``.zarr`` / ``.zarr.zip``: "success/umi.zarr.zip" -> "success/umi"."""
    name = path.as_posix()
    for suffix in (SUFFIX_ZIP, SUFFIX_DIR):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def _read_errors() -> tuple[type[BaseException], ...]:
    import zipfile

    errs: list[type[BaseException]] = [ValueError, KeyError, IndexError, TypeError, OSError, EOFError, RuntimeError,
                                       UnicodeDecodeError, OverflowError, MemoryError, AttributeError,
                                       NotImplementedError, zipfile.BadZipFile, AssertionError]
    try:
        import zarr.errors as ze

        errs += [v for v in vars(ze).values() if isinstance(v, type) and issubclass(v, BaseException)]
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


def corrupt(path: Path, episode: str = "") -> AbstractContextManager[None]:
    """What a truncated or corrupt store raises inside zarr and its codecs, as one CarfError naming it."""
    return unreadable(path, episode, _read_errors, "Zarr store",
                      hint="the store is truncated or corrupt, or an array's codec is not installed (UMI's image "
                           "codecs: pip install imagecodecs); pass --skip-bad to go on without it")


class Store:
    """An open replay buffer: its ``data/`` arrays and episode boundaries, checked."""

    def __init__(self, path: Path):
        zarr = require()
        self.path = path
        self._zip = None
        if path.name.lower().endswith(SUFFIX_ZIP):
            try:
                from zarr.storage import ZipStore
            except ImportError:  # pragma: no cover - zarr 2
                from zarr import ZipStore
            self._zip = ZipStore(str(path), mode="r")
            self.root = zarr.open_group(self._zip, mode="r")
        else:
            self.root = zarr.open_group(str(path), mode="r")
        if "data" not in self.root or "meta" not in self.root or "episode_ends" not in self.root["meta"]:
            self.close()
            raise CarfError(f"not a replay buffer: it needs data/<key> arrays and {ENDS}; it has "
                            f"{', '.join(sorted(self.root.keys())) or 'nothing'}", path=str(path),
                            hint="carf reads the diffusion_policy / UMI ReplayBuffer layout")
        self.arrays = {k: self.root["data"][k] for k in sorted(self.root["data"].array_keys())}
        ends = np.asarray(self.root[ENDS][:])
        self.ends = self._check_ends(ends)

    def _check_ends(self, ends: np.ndarray) -> np.ndarray:
        path = str(self.path)
        if ends.ndim != 1 or ends.dtype.kind not in "iu":
            raise CarfError(f"{ENDS} is {ends.dtype}{list(ends.shape)}, not a 1-D integer array", path=path)
        ends = ends.astype(np.int64)
        if len(ends) == 0:
            raise CarfError(f"{ENDS} is empty: the store holds no episode", path=path, hint="drop the store")
        starts = np.r_[0, ends[:-1]]
        bad = np.flatnonzero(ends <= starts)
        if len(bad):
            i = int(bad[0])
            raise CarfError(f"{ENDS} is not increasing: episode {i} ends at row {ends[i]}, after row {starts[i]}",
                            path=path, hint="an episode must have at least one step")
        return ends

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    def array(self, key: str, *, spec: str) -> Any:
        if key not in self.arrays:
            raise CarfError(f"key {key!r} (from {spec!r}) is not in data/; keys: {', '.join(self.arrays)}",
                            path=str(self.path), hint="fix the mapping (see `carf inspect STORE`)")
        arr = self.arrays[key]
        if arr.ndim == 0 or arr.shape[0] < self.ends[-1]:
            raise CarfError(f"data/{key} has {arr.shape[0] if arr.ndim else 0} rows, but {ENDS} ends at row "
                            f"{self.ends[-1]}", path=str(self.path), hint="the store is truncated or inconsistent")
        return arr

    def checksummed(self) -> bool:
        return bool(self.arrays) and all(any(c in CHECKSUM_CODECS for c in codec_ids(a)) for a in self.arrays.values())


def codec_ids(arr: Any) -> list[str]:
    """The codec names of an array (zarr 2: filters + compressor; zarr 3: filters, serializer, compressors)."""
    out = []
    attrs = ("filters", "serializer", "compressors") if hasattr(type(arr), "compressors") else ("filters", "compressor")
    for attr in attrs:
        try:
            v = getattr(arr, attr, None)
        except Exception:  # noqa: BLE001 - zarr 3 raises for the attributes of the other format version
            v = None
        if v is None:
            continue
        for c in v if isinstance(v, (list, tuple)) else (v,):
            cid = getattr(c, "codec_id", None) or getattr(c, "codec_name", None) or type(c).__name__
            out.append(str(cid).lower().rsplit(".", 1)[-1])
    return out


def _jpeg(px: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(px.astype(np.uint8)).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


class ZarrSource:
    name = "zarr"

    def detect(self, path: Path) -> bool:
        return is_store(path)

    def units(self, root: Path) -> list[Path]:
        if is_store(root):
            return [root]
        out, todo = [], [root]
        while todo:  # a folder walk that does not descend into a store's own folders
            d = todo.pop()
            try:
                children = sorted(d.iterdir())
            except OSError:
                continue
            for p in children:
                if is_store(p):
                    out.append(p)
                elif p.is_dir() and not p.is_symlink():
                    todo.append(p)
        return sorted(out)

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]:
        fps = mapping.source.fps
        if fps is None:
            raise CarfError("a Zarr replay buffer has no timestamps: set [source] fps (its control rate)",
                            path=str(unit.path), hint="e.g. fps = 10 for diffusion_policy's Push-T")
        with corrupt(unit.path):
            store = Store(unit.path)
        try:
            with corrupt(unit.path):
                yield from self._episodes(store, unit, mapping, float(fps))
        finally:
            store.close()

    def _episodes(self, store: Store, unit: Unit, mapping: Any, fps: float) -> Iterator[EpisodeData]:
        path = str(unit.path)
        fm = mapping.fields
        keys = list(store.arrays)
        cache: dict[str, np.ndarray] = {}
        dims: dict[str, int] = {}
        total = int(store.ends[-1])

        def column(specs: tuple[str, ...], col: str) -> np.ndarray:
            parts = []
            for spec in specs:
                split = F.split_topic(spec, keys)
                if split is None:
                    raise CarfError(f"key {F.guess_topic(spec)!r} (from {spec!r}) is not in data/; keys: "
                                    f"{', '.join(keys)}", path=path, hint="fix the mapping (see `carf inspect STORE`)")
                key, rest = split
                if key not in cache:
                    arr = np.asarray(store.array(key, spec=spec)[:total])
                    cache[key] = arr.reshape(len(arr), -1) if arr.ndim != 1 else arr.reshape(-1, 1)
                part = F.select_columns(cache[key], F.parse_indices(rest, spec), spec=spec, path=path, episode="")
                if col in ("state", "action"):
                    dims[spec] = F.require_values(part, spec=spec, col=col, path=path, episode="").shape[1]
                parts.append(part)
            return np.concatenate(parts, axis=1) if parts else np.zeros((total, 0))

        state = column(fm.state, "state")
        action = column(fm.action, "action")
        gripper = None
        if fm.gripper:
            gripper = F.gripper_values(column((fm.gripper,), "gripper"), spec=fm.gripper, path=path, episode="",
                                       hint='select one dimension, e.g. "robot0_gripper_width[0]"')
        ee = column(fm.ee_pos, "ee_pos") if fm.ee_pos else None
        cams = {}
        for cam, key in mapping.cameras.items():
            arr = store.array(key, spec=key)
            if arr.ndim not in (3, 4) or np.dtype(arr.dtype) != np.uint8:
                raise CarfError(f"camera {cam}: data/{key} is {arr.dtype}{list(arr.shape)}, not uint8 (N, H, W[, 3])",
                                path=path, hint="map an image array under [cameras]")
            cams[cam] = arr
        name = store_name(Path(unit.rel))  # "success/umi.zarr.zip" -> "success/umi"
        warned = False
        for i, (a, b) in enumerate(zip(np.r_[0, store.ends[:-1]], store.ends, strict=True)):
            a, b = int(a), int(b)
            t = (np.arange(b - a) * (1e9 / fps)).astype(np.int64)
            ep = EpisodeData(episode_id=f"{name}/episode_{i:06d}", source=path, timestamps_ns=t,
                             state=state[a:b], action=action[a:b],
                             gripper_raw=gripper[a:b] if gripper is not None else None,
                             ee_pos=ee[a:b] if ee is not None else None, fps=fps, field_dims=dims, episode_index=i)
            for cam, arr in cams.items():
                ep.frames[cam] = Frames(t, [_jpeg(px) for px in np.asarray(arr[a:b])], "image/jpeg")
            if not warned and not store.checksummed():
                ep.warnings.append(NO_CHECKSUM)
                warned = True
            yield ep

    def inspect(self, path: Path) -> dict[str, Any]:
        """Keys of data/ with dtype, shape and codecs, ranges over a sample of rows, and the episode lengths."""
        from carf_data.ingest.sources import field_stats as FS

        with corrupt(path):
            store = Store(path)
            try:
                lengths = np.diff(np.r_[0, store.ends])
                notes: dict[str, Any] = {"layout": "data/<key> + meta/episode_ends (diffusion_policy / UMI replay "
                                                   "buffer)", "episodes": len(store.ends),
                                         "steps per episode": f"{int(lengths.min())} .. {int(lengths.max())}",
                                         "steps": int(store.ends[-1]),
                                         "timestamps": "none: set [source] fps"}
                fields, stats = [], []
                total = int(store.ends[-1])
                rows = FS.spread(total, 256)
                starts = np.r_[0, store.ends[:-1]]
                picked = FS.spread(len(store.ends), FS.SERIES_EPISODES)  # the episodes whose series are kept
                at = [FS.spread(int(store.ends[e] - starts[e]), FS.SERIES_STEPS) for e in picked]
                series_rows = np.concatenate([starts[e] + a for e, a in zip(picked, at, strict=True)])
                columns: dict[str, np.ndarray] = {}
                for k, arr in store.arrays.items():
                    codecs = ", ".join(codec_ids(arr)) or "none"
                    fields.append((k, f"{arr.dtype}{list(arr.shape)} ({codecs})"))
                    dt = np.dtype(arr.dtype)
                    if dt.kind not in "biuf" or arr.ndim > 2 or arr.ndim == 0 or arr.shape[0] < total:
                        continue
                    block = np.asarray(arr.get_orthogonal_selection((rows,) + (slice(None),) * (arr.ndim - 1)),
                                       np.float64)
                    if arr.ndim == 1:
                        stat = FS.field_stat(k, f"{dt}", [float(v) for v in block])
                    else:
                        stat = FS.field_stat(k, f"{dt}{list(arr.shape[1:])}", list(block))
                    stat.pop("values", None)
                    stats.append(stat)
                    if arr.ndim == 1 or arr.shape[1] <= FS.MAX_ELEMENTS:
                        columns[k] = np.asarray(arr.get_orthogonal_selection((series_rows,) + (slice(None),) *
                                                                             (arr.ndim - 1)), np.float64)
                cut = np.cumsum([0, *map(len, at)])
                series = [FS.episode_series(f"episode_{int(e):06d}", a, {k: v[cut[i]:cut[i + 1]] for k, v in columns.items()})
                          for i, (e, a) in enumerate(zip(picked, at, strict=True))]
                if not store.checksummed():
                    notes["integrity"] = "no checksum codec: corrupt chunks cannot be detected"
            finally:
                store.close()
        return {"format": "zarr", "path": str(path), "fields": fields, "stats": stats, "notes": notes, "series": series}


SOURCE = ZarrSource()

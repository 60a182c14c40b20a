"""HDF5 demonstrations: the robomimic layout and the raw robosuite demo layout, many episodes per file.

robomimic::  data/demo_N/obs/<key>, data/demo_N/actions, rewards, dones; mask/<filter> (demo name lists)
robosuite::  data/demo_N/states, data/demo_N/actions (gripper command in the last action dimension)

The mapping names keys relative to ``data/demo_N`` with optional selectors on the per-step dimension:
``state = ["obs/robot0_eef_pos", "obs/robot0_gripper_qpos"]``, ``gripper = "actions[-1]"``. HDF5 has no
timestamps: step i is at i / fps (``[source] fps``, default 20 Hz, robosuite's control rate). A camera
key (``[cameras] agentview = "obs/agentview_image"``, uint8 (n, H, W, 3)) is encoded to JPEG per frame.
Episode ids: "<file stem>/demo_N".
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import JPEG_QUALITY, EpisodeData, Frames, Unit, episode_stem
from carf_data.ingest.sources import fields as F

SUFFIXES = (".hdf5", ".h5")
DEFAULT_FPS = 20.0
_DEMO = re.compile(r"demo_(\d+)$")


def _datasets(group: Any, prefix: str = "") -> dict[str, Any]:
    """Every dataset below ``group`` by its path relative to it ("obs/robot0_eef_pos")."""
    import h5py

    out: dict[str, Any] = {}
    for k, v in group.items():
        p = f"{prefix}{k}"
        if isinstance(v, h5py.Dataset):
            out[p] = v
        elif isinstance(v, h5py.Group):
            out.update(_datasets(v, p + "/"))
    return out


def _demos(data: Any) -> list[str]:
    keyed = [(int(m.group(1)), k) for k in data.keys() if (m := _DEMO.match(k))]
    return [k for _, k in sorted(keyed)]


def _mask(f: Any, name: str) -> set[str] | None:
    if "mask" not in f or name not in f["mask"]:
        return None
    return {x.decode() if isinstance(x, bytes) else str(x) for x in f["mask"][name][()]}


def env_name(data: Any) -> str | None:
    """The task a robosuite / robomimic file names: ``data`` attribute ``env`` (robosuite), else ``env_name``
    in the ``env_args`` JSON (robomimic); None when neither is there."""
    import json

    env = data.attrs.get("env")
    if env is not None:
        env = env.decode() if isinstance(env, bytes) else str(env)
        return env or None
    args = data.attrs.get("env_args")
    if args is not None:
        try:
            name = json.loads(args.decode() if isinstance(args, bytes) else str(args)).get("env_name")
        except (ValueError, AttributeError):
            return None
        return str(name) if name else None
    return None


def _jpeg(px: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(px.astype(np.uint8)).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


NO_CHECKSUM = ("cannot be checked for corruption: no dataset of this HDF5 file has a checksum (the fletcher32 "
               "filter), so a flipped byte in its data goes undetected")


def _unchecked(demo: Any) -> str | None:
    """The warning for a file whose datasets carry no checksum (judged on its first demo), else None."""
    ds = _datasets(demo)
    return None if ds and all(d.fletcher32 for d in ds.values()) else NO_CHECKSUM


class Hdf5Source:
    name = "hdf5"

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() in SUFFIXES

    def units(self, root: Path) -> list[Path]:
        return sorted(p for p in root.rglob("*") if p.suffix.lower() in SUFFIXES and p.is_file())

    def _open(self, path: Path) -> Any:
        import h5py

        try:
            return h5py.File(path, "r")
        except OSError as e:
            raise CarfError(f"not a readable HDF5 file ({e})", path=str(path),
                            hint="the file is truncated or corrupt; pass --skip-bad to go on without it") from None

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]:
        path = str(unit.path)
        stem = episode_stem(unit.rel)
        fps = mapping.source.fps or DEFAULT_FPS
        with self._open(unit.path) as f:
            if "data" not in f:
                raise CarfError(f"no `data` group (top-level keys: {', '.join(f.keys())})", path=path,
                                hint="carf reads the robomimic / robosuite layout data/demo_N/...")
            demos = _demos(f["data"])
            if not demos:
                raise CarfError("no data/demo_N groups", path=path)
            ok_mask, bad_mask = _mask(f, mapping.labels.success_mask), _mask(f, mapping.labels.failure_mask)
            task = env_name(f["data"])
            unchecked = _unchecked(f["data"][demos[0]])
            for demo in demos:
                episode = f"{stem}/{demo}"
                try:
                    ep = self._episode(f["data"][demo], mapping, path, episode, fps, demo, ok_mask, bad_mask)
                    ep.task = task
                except OSError as e:
                    raise CarfError(f"cannot read data/{demo} ({e})", path=path, episode=episode) from None
                if unchecked:  # once per file, on its first episode
                    ep.warnings.append(unchecked)
                    unchecked = None
                yield ep

    def _episode(self, g: Any, mapping: Any, path: str, episode: str, fps: float, demo: str,
                 ok_mask: set[str] | None, bad_mask: set[str] | None) -> EpisodeData:
        keys = _datasets(g)
        fm = mapping.fields
        arrays: dict[str, np.ndarray] = {}  # one read per key: "actions" and "actions[-1]" share it
        dims: dict[str, int] = {}

        def column(specs: tuple[str, ...]) -> np.ndarray:
            if not specs:  # nothing mapped (action may be left out): zero dimensions
                return np.zeros((n_steps, 0))
            parts = []
            for spec in specs:
                split = F.split_topic(spec, list(keys))
                if split is None:
                    raise CarfError(f"key {spec!r} is not in data/{demo}; keys: {', '.join(sorted(keys))}", path=path,
                                    episode=episode, hint="fix the mapping (see `carf inspect FILE`)")
                key, rest = split
                if key not in arrays:
                    arrays[key] = keys[key][()]
                part = F.select_columns(arrays[key], F.parse_indices(rest, spec), spec=spec, path=path, episode=episode)
                if specs in (fm.state, fm.action):
                    col = "state" if specs is fm.state else "action"
                    dims[spec] = F.require_values(part, spec=spec, col=col, path=path, episode=episode).shape[1]
                parts.append(part)
            lengths = {len(p) for p in parts}
            if len(lengths) > 1:
                raise CarfError(f"fields {list(specs)} have different numbers of steps {sorted(lengths)}", path=path,
                                episode=episode)
            return np.concatenate(parts, axis=1)

        n_steps = 0
        state = column(fm.state)
        n = n_steps = len(state)
        action = column(fm.action)
        if len(action) != n:
            raise CarfError(f"state has {n} steps but action {len(action)}", path=path, episode=episode)
        gripper = None
        if fm.gripper:
            gripper = F.gripper_values(column((fm.gripper,)), spec=fm.gripper, path=path, episode=episode,
                                       hint='select one dimension, e.g. "actions[-1]"')
        ee = column(fm.ee_pos) if fm.ee_pos else None
        t = (np.arange(n) * (1e9 / fps)).astype(np.int64)
        frames = {}
        for cam, key in mapping.cameras.items():
            if key not in keys:
                raise CarfError(f"camera {cam}: key {key!r} is not in data/{demo}; keys: {', '.join(sorted(keys))}",
                                path=path, episode=episode)
            px = keys[key][()]
            if px.ndim not in (3, 4) or px.dtype != np.uint8:
                raise CarfError(f"camera {cam}: {key} is {px.dtype}{list(px.shape)}, not uint8 (n, H, W[, 3])",
                                path=path, episode=episode)
            frames[cam] = Frames(t[: len(px)], [_jpeg(p) for p in px], "image/jpeg")
        ep = EpisodeData(episode_id=episode, source=path, timestamps_ns=t, state=state, action=action,
                         gripper_raw=gripper, ee_pos=ee, frames=frames, fps=fps, field_dims=dims)
        if bad_mask is not None and demo in bad_mask:
            ep.labels["mask"] = False
        elif ok_mask is not None and demo in ok_mask:
            ep.labels["mask"] = True
        elif ok_mask is not None and bad_mask is None:
            ep.labels["mask"] = False  # a success mask alone: demos not in it failed
        return ep

    def inspect(self, path: Path) -> dict[str, Any]:
        """Keys of the first demo with dtype and shape, value ranges over a sample of demos and rows, demo
        lengths, masks, and keys whose per-step shape differs between demos (metadata only: no full reads)."""
        from carf_data.ingest.sources import field_stats as FS

        with self._open(path) as f:
            demos = _demos(f["data"]) if "data" in f else []
            fields, stats, series = [], [], []
            notes: dict[str, Any] = {"demos": len(demos),
                                     "layout": "data/demo_N/<key>; keys of " + (demos[0] if demos else "-")}
            if demos:
                keys0 = _datasets(f["data"][demos[0]])
                fields = [(k, f"{d.dtype}{list(d.shape)}") for k, d in sorted(keys0.items())]
                picked = [demos[int(i)] for i in FS.spread(len(demos), FS.SERIES_EPISODES)]
                shapes: dict[str, set[tuple[int, ...]]] = {}
                lengths = []
                for demo in demos:  # shapes are metadata: every demo, cheaply
                    ks = _datasets(f["data"][demo])
                    for k, d in ks.items():
                        shapes.setdefault(k, set()).add(tuple(d.shape[1:]))
                    first = ks.get("actions") or next(iter(ks.values()), None)
                    if first is not None:
                        lengths.append(first.shape[0])
                if lengths:
                    notes["steps per demo"] = f"{min(lengths)} .. {max(lengths)}"
                per_demo: dict[str, dict[str, np.ndarray]] = {demo: {} for demo in picked}  # key -> rows read
                strides: dict[str, int] = {}
                for k, d in sorted(keys0.items()):
                    if d.dtype.kind not in "biuf" or d.ndim > 2 or d.ndim == 0:
                        continue
                    rows = []
                    for demo in picked:
                        ds = _datasets(f["data"][demo]).get(k)
                        if ds is not None and ds.ndim == d.ndim:
                            stride = strides.setdefault(demo, max(1, -(-ds.shape[0] // 256)))
                            rows.append(np.asarray(ds[::stride], np.float64).reshape(-1, 1 if ds.ndim == 1 else ds.shape[1]))
                            per_demo[demo][k] = rows[-1] if ds.ndim == 2 else rows[-1][:, 0]
                    values = [r for block in rows for r in block]
                    stat = FS.field_stat(k, f"{d.dtype}{list(d.shape[1:])}", values if d.ndim == 2 else
                                         [float(v[0]) for v in values])
                    widths = sorted({int(np.prod(s)) if s else 1 for s in shapes.get(k, set())})
                    if len(widths) > 1:  # a per-step width that differs between demos
                        stat["len"] = [widths[0], widths[-1]]
                    stat.pop("values", None)
                    stats.append(stat)
                for demo in picked:
                    cols = per_demo[demo]
                    n = min((len(v) for v in cols.values()), default=0)
                    at = FS.spread(n, FS.SERIES_STEPS)
                    series.append(FS.episode_series(demo, at * strides.get(demo, 1),
                                                    {k: v[at] for k, v in cols.items() if len(v) == n}))
                notes["varying"] = ", ".join(f"{k} {sorted(v)}" for k, v in sorted(shapes.items()) if len(v) > 1) or "-"
                if env_name(f["data"]):
                    notes["env"] = env_name(f["data"])
                if "env_args" in f["data"].attrs:
                    notes["env_args"] = str(f["data"].attrs["env_args"])[:200]
            if "mask" in f:
                notes["masks"] = ", ".join(f"{k} ({len(f['mask'][k])})" for k in f["mask"])
            return {"format": "hdf5", "path": str(path), "fields": fields, "stats": stats, "notes": notes,
                    "series": series}

SOURCE = Hdf5Source()

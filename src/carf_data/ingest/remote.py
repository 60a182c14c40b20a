"""Recordings on object storage (``s3://``, ``gs://``, any fsspec URL): listed in place by the driver, each
fetched by the worker that reads it.

- :func:`discover` lists the objects under a URL (a prefix, or one object) as :class:`RemoteUnit` s. Nothing
  is downloaded: each unit carries its *stamp*, the object's ETag, size and modification time from the listing,
  and an unchanged stamp is what makes a re-run skip it (a local file is hashed instead).
- :func:`local_copy`, in the worker (``--workers`` process or Ray task): the unit's objects (the recording; a
  rosbag2 folder's ``metadata.yaml``; every object of a ``.zarr`` folder; an RLDS shard's builder files; a
  LeRobot data file's ``meta/`` files; the ``[labels] csv``) are fetched into a temporary folder laid out as
  the SRC root is (its own name and its parent's too), read there by the format's own reader, and removed.
  Each worker holds the objects of one unit at a time on its local disk (``$TMPDIR``).

Formats, with the units of a local ingest of the same folder (so the same episode ids):

- one object per unit: ``.mcap``, ``.hdf5``/``.h5``, ``.bag``, ``.zarr.zip``;
- a rosbag2 folder: its ``.db3`` files with its ``metadata.yaml``;
- a ``.zarr`` folder store: every object under it;
- an RLDS / TFDS builder folder: each ``<name>-<split>.tfrecord-NNNNN-of-MMMMM`` shard with the folder's
  ``dataset_info.json`` and ``features.json`` (a shard URL given alone finds them beside it);
- a LeRobot dataset (v2.x, v3): each data file with the ``meta/`` files its reader reads (``info.json``, the
  tasks file), not ``meta/episodes`` or ``videos/``. The driver reads each dataset's ``meta/info.json`` (its
  version says which objects are data files), the one object it fetches.

A unit of several objects is stamped by all of them: an edited ``dataset_info.json`` or tasks file re-reads
every unit that fetches it.

``fsspec`` and its backends (``s3fs``, ``gcsfs``, ...) are imported only when a source is a URL.
"""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_data.core.store import file_sha256, fingerprint
from carf_data.ingest.sources import Unit, lerobot, rlds

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+://")
# Object names -> format, for the formats whose unit is one object (a folder store is found by its marker).
SUFFIXES = {".mcap": "mcap", ".hdf5": "hdf5", ".h5": "hdf5", ".bag": "rosbag", ".db3": "rosbag", ".zarr.zip": "zarr"}
ZARR_MARKERS = (".zgroup", "zarr.json")
EXTRA = "storage"  # pip install 'carf[storage]': s3fs and fsspec
_PACKAGES = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs"}
CREDENTIALS = ("credentials come from the backend's usual places: for s3://, AWS_ACCESS_KEY_ID / "
               "AWS_SECRET_ACCESS_KEY / AWS_PROFILE / AWS_ENDPOINT_URL or ~/.aws; or pass --storage-option "
               "key=value (docs/mapping.md)")


def is_url(src: str | os.PathLike) -> bool:
    """A URL with a scheme (``s3://bucket/prefix``), not a local path (a one-letter scheme is a drive)."""
    return isinstance(src, str) and bool(_URL.match(src))


@dataclass(frozen=True)
class RemoteUnit:
    """One unit on object storage: the URL of its recording, its SRC root, its objects and their stamp."""

    url: str  # the recording (an object, or a .zarr folder's prefix)
    root: str  # the SRC root URL that episode ids are relative to
    format: str
    objects: tuple[tuple[str, str], ...]  # (path relative to root, the object's URL) for each object fetched
    stamp: str  # the objects' ETag / size / mtime, as listed: what a re-run compares
    size: int  # bytes, summed over the objects
    csv: tuple[str, str] | None = None  # (relative path, stamp) of the root's [labels] csv, when there is one
    options: tuple[tuple[str, Any], ...] = ()  # fsspec storage options (--storage-option)

    @property
    def rel(self) -> str:
        return self.url[len(self.root):].lstrip("/")


def storage_options(pairs: list[str] | tuple[str, ...]) -> tuple[tuple[str, Any], ...]:
    """``--storage-option key=value`` -> fsspec keyword arguments: ``true``/``false`` and integers as such,
    a dotted key as a nested dict (``client_kwargs.region_name=eu-west-1``)."""
    out: list[tuple[str, Any]] = []
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise CarfError(f"--storage-option {pair!r} is not key=value",
                            hint="e.g. --storage-option endpoint_url=http://127.0.0.1:9000")
        v: Any = value
        if value.lower() in ("true", "false"):
            v = value.lower() == "true"
        elif re.fullmatch(r"-?\d+", value):
            v = int(value)
        out.append((key.strip(), v))
    return tuple(out)


def _kwargs(options: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    for key, v in options:
        *outer, last = key.split(".")
        d = kw
        for k in outer:
            d = d.setdefault(k, {})
            if not isinstance(d, dict):
                raise CarfError(f"--storage-option {key} sets a key inside {k}, which is a value",
                                hint="give either the key or its dotted sub-keys")
        d[last] = v
    return kw


def _filesystem(url: str, options: tuple[tuple[str, Any], ...]) -> tuple[Any, str]:
    """(fsspec filesystem, path in it) for ``url``; CarfError when its backend is missing or unknown."""
    try:
        import fsspec
    except ImportError:
        raise CarfError("reading recordings from a URL needs fsspec", path=url,
                        hint=f"pip install 'carf[{EXTRA}]'") from None
    scheme = url.split("://", 1)[0].lower()
    try:
        # A fresh instance: fsspec's cached one would answer from the listings (and credentials) of an earlier run
        return fsspec.core.url_to_fs(url, skip_instance_cache=True, **_kwargs(options))
    except ImportError as e:
        pkg = _PACKAGES.get(scheme)
        raise CarfError(f"{scheme}:// needs {pkg or 'its fsspec backend'} ({e})", path=url,
                        hint=f"pip install 'carf[{EXTRA}]'" if pkg == "s3fs" else f"pip install {pkg or 'the backend'}"
                        ) from None
    except ValueError as e:
        if "protocol" in str(e).lower():
            raise CarfError(f"unknown URL scheme {scheme}://", path=url,
                            hint="carf reads any fsspec URL whose backend is installed (s3://, gs://, memory://, "
                                 "file://) or a local path") from None
        raise CarfError(f"bad URL or storage option ({e})", path=url, hint="check --storage-option") from None
    except TypeError as e:  # an option the backend does not take
        raise CarfError(f"a storage option the {scheme}:// backend does not take ({e})", path=url,
                        hint="check --storage-option against the backend's documentation") from None


def storage_error(e: BaseException, url: str, doing: str) -> CarfError:
    """What the storage backend raised (no bucket, no credentials, no endpoint) as one CarfError naming ``url``."""
    names = {c.__name__ for c in type(e).__mro__}
    text = f"{type(e).__name__}: {e}".strip()
    if names & {"NoCredentialsError", "PartialCredentialsError", "CredentialRetrievalError"}:
        return CarfError(f"no credentials to {doing} ({text})", path=url, hint=CREDENTIALS)
    if isinstance(e, PermissionError) or names & {"InvalidAccessKeyId", "SignatureDoesNotMatch"}:
        return CarfError(f"access denied while trying to {doing} ({text})", path=url,
                         hint="check the credentials and the bucket's policy; " + CREDENTIALS)
    if isinstance(e, FileNotFoundError):
        return CarfError(f"no such bucket, prefix or object ({text})", path=url,
                         hint="check the URL: the bucket's name and the prefix")
    if names & {"EndpointConnectionError", "ConnectTimeoutError", "ConnectionError", "ClientConnectorError",
                "ServerTimeoutError", "ReadTimeoutError", "TimeoutError"} or isinstance(e, (ConnectionError,
                                                                                            TimeoutError)):
        return CarfError(f"cannot reach the storage endpoint to {doing} ({text})", path=url,
                         hint="check the network, and the endpoint (AWS_ENDPOINT_URL or --storage-option "
                              "endpoint_url=...)")
    return CarfError(f"could not {doing} ({text})", path=url,
                     hint="check the URL, the credentials and the endpoint; " + CREDENTIALS)


def _stamp(info: dict[str, Any]) -> str:
    """The identity of one object as its listing gives it: ETag (or md5 / generation), size, modification time."""
    etag = next((info[k] for k in ("ETag", "etag", "md5Hash", "generation", "version_id") if info.get(k)), "")
    mtime = next((info[k] for k in ("LastModified", "mtime", "updated", "last_modified", "created") if info.get(k)), "")
    return f"etag={str(etag).strip(chr(34))} size={info.get('size', info.get('Size'))} mtime={mtime}"


def discover(src: str, forced: str | None, options: tuple[tuple[str, Any], ...] = (),
             csv: str | None = None, cameras: tuple[str, ...] = ()) -> list[RemoteUnit]:
    """The units under the URL ``src`` (a prefix, searched recursively, or one object), in a stable order.

    ``csv``: the mapping's ``[labels] csv``; when relative and present under the root, every unit fetches it.
    ``cameras``: the mapping's camera specs (a LeRobot video feature among them is refused: its MP4s are not fetched)."""
    fs, path = _filesystem(src, options)
    proto = src.split("://", 1)[0]

    def url_of(p: str) -> str:
        return fs.unstrip_protocol(p) if hasattr(fs, "unstrip_protocol") else f"{proto}://{p}"

    try:
        info = fs.info(path)
        if info.get("type") == "file":
            root_path, listing = path.rsplit("/", 1)[0], {path: info}
            if rlds.SHARD.match(path.rsplit("/", 1)[-1]):  # one shard: its builder's files are beside it
                listing.update(_beside(fs, root_path, (rlds.INFO, rlds.FEATURES)))
        else:
            root_path, listing = path.rstrip("/"), fs.find(path, detail=True)
    except Exception as e:  # noqa: BLE001 - the backend's errors (botocore, aiohttp, ...) named for the user
        raise storage_error(e, src, "list the recordings") from None
    objects = {p: i for p, i in sorted(listing.items()) if i.get("type", "file") == "file"}
    if (forced in (None, "rlds") and info.get("type") == "file" and len(objects) < 3
            and rlds.SHARD.match(path.rsplit("/", 1)[-1])):
        raise CarfError(f"a TFRecord shard with no {rlds.INFO} and {rlds.FEATURES} beside it", path=src,
                        hint="give the TFDS builder folder, with its two JSON files, or the shard beside them")
    if any(root_path.lower().endswith(".zarr") and f"{root_path}/{m}" in objects for m in ZARR_MARKERS):
        root_path = root_path.rsplit("/", 1)[0]  # the URL is a store itself: its id is relative to its folder
    root = url_of(root_path)
    csv_entry = None
    if csv and not Path(csv).is_absolute():
        key = f"{root_path}/{csv}"
        if key in objects:
            csv_entry = (csv, _stamp(objects[key]))
        else:
            try:
                csv_entry = (csv, _stamp(fs.info(key))) if fs.isfile(key) else None
            except Exception:  # noqa: BLE001 - no sidecar CSV (the mapping's csv is optional)
                csv_entry = None
    units: list[RemoteUnit] = []
    claimed: set[str] = set()

    def add(unit_path: str, members: list[str], fmt: str) -> None:
        claimed.update(members)
        rel_of = {m: m[len(root_path):].lstrip("/") for m in members}
        stamps = [f"{rel_of[m]} {_stamp(objects[m])}" for m in members]
        stamp = stamps[0].split(" ", 1)[1] if len(members) == 1 else f"{len(members)} objects " + fingerprint(stamps)
        units.append(RemoteUnit(url_of(unit_path), root, fmt, tuple((rel_of[m], url_of(m)) for m in members),
                                stamp, sum(int(objects[m].get("size") or 0) for m in members), csv_entry, options))

    stores = sorted({p.rsplit("/", 1)[0] for p in objects if p.rsplit("/", 1)[-1] in ZARR_MARKERS
                     and p.rsplit("/", 1)[0].lower().endswith(".zarr")})
    stores = [s for s in stores if not any(s.startswith(o + "/") for o in stores)]  # outermost only
    if forced in (None, "zarr"):
        for s in stores:
            add(s, [p for p in objects if p.startswith(s + "/")], "zarr")
    if forced in (None, "rlds"):  # a TFDS builder folder: each shard with the builder's two JSON files
        for b in sorted({p.rsplit("/", 1)[0] for p in objects}):
            meta = [f"{b}/{rlds.INFO}", f"{b}/{rlds.FEATURES}"]
            if all(m in objects for m in meta):
                for p in objects:
                    if p.rsplit("/", 1)[0] == b and rlds.SHARD.match(p.rsplit("/", 1)[-1]):
                        add(p, [p, *meta], "rlds")
    if forced in (None, "lerobot"):  # a LeRobot dataset: each data file with the meta/ files its reader reads
        marker = "/" + lerobot.INFO.as_posix()
        for r in sorted(p[:-len(marker)] for p in objects if p.endswith(marker)):
            info = _lerobot_info(fs, r, url_of(r))
            major = lerobot.version(info, url_of(r))
            videos = [c for c in cameras if info.get("features", {}).get(c, {}).get("dtype") == "video"]
            if videos:
                raise CarfError(f"[cameras] maps the video feature(s) {', '.join(videos)}: LeRobot videos are read "
                                "from a local or shared path only, not from object storage", path=url_of(r),
                                hint="copy the dataset to a local or shared path, or leave the video out of [cameras]")
            meta = [f"{r}/{m}" for m in lerobot.META_READ[major] if f"{r}/{m}" in objects]
            pattern = f"data/{lerobot.DATA_GLOB[major]}"  # as Path.glob: "*" within one name
            for p in objects:
                rel = p[len(r) + 1:] if p.startswith(r + "/") else ""
                if rel.count("/") == pattern.count("/") and fnmatch.fnmatchcase(rel, pattern):
                    add(p, [p, *meta], "lerobot")
    for p in objects:
        if p in claimed:
            continue
        name = p.rsplit("/", 1)[-1].lower()
        fmt = next((f for suffix, f in SUFFIXES.items() if name.endswith(suffix)), None)
        if fmt is None or (forced is not None and fmt != forced):
            continue
        folder = p.rsplit("/", 1)[0]
        meta = f"{folder}/metadata.yaml"
        if name.endswith(".db3") and meta in objects:  # a rosbag2 folder: its storage files and metadata together
            files = sorted(q for q in objects if q.rsplit("/", 1)[0] == folder and q.lower().endswith(".db3"))
            add(files[0], [meta, *files], fmt)
            claimed.update(files)
            continue
        add(p, [p], fmt)
    if not units:
        raise CarfError(f"no recordings found under this URL (carf reads {', '.join(SUFFIXES)} objects, .zarr "
                        "folder stores, TFDS builder folders and LeRobot datasets from object storage)", path=src,
                        hint="check the prefix, or set [source] format in the mapping")
    return units


def _beside(fs: Any, folder: str, names: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """The listing entries of the objects ``folder/<name>`` that exist (a shard given alone needs its builder's)."""
    out = {}
    for name in names:
        try:
            out[f"{folder}/{name}"] = fs.info(f"{folder}/{name}")
        except FileNotFoundError:
            continue
    return out


def _lerobot_info(fs: Any, root: str, url: str) -> dict[str, Any]:
    """A LeRobot dataset's ``meta/info.json``, read by the driver: its version says which objects are data files."""
    try:
        data = fs.cat_file(f"{root}/{lerobot.INFO.as_posix()}")
    except Exception as e:  # noqa: BLE001 - the backend's errors, named for the user
        raise storage_error(e, f"{url}/{lerobot.INFO.as_posix()}", "fetch the object") from None
    return lerobot.parse_info(data, url)


def mapping_fingerprint(mapping_fp: str, unit: RemoteUnit) -> str:
    """How the unit is read: the mapping and, with a ``[labels] csv`` object at its root, that object's stamp."""
    return fingerprint([mapping_fp, f"csv {unit.csv[0]} {unit.csv[1]}"]) if unit.csv else mapping_fp


@dataclass
class LocalCopy:
    """A remote unit's objects fetched into a temporary folder: the local unit to read, its content's sha256
    (the same as a local ingest of the same bytes), and the renaming of local paths back to URLs."""

    unit: Unit
    sha256: str
    folder: str
    remote: RemoteUnit

    def name(self, text: str) -> str:
        """``text`` (a message, a source path) with the temporary folder replaced by the unit's root URL."""
        return text.replace(self.folder, self.remote.root.rstrip("/"))

    def record(self, res: dict[str, Any], mapping_fp: str) -> dict[str, Any]:
        """The source record of the manifest as the remote unit's: its root URL, its stamp, how it was read."""
        if "error" in res:
            return res
        return {**res, "root": self.remote.root, "object": self.remote.stamp, "size": self.remote.size,
                "mapping": mapping_fingerprint(mapping_fp, self.remote)}


@contextmanager
def local_copy(unit: RemoteUnit) -> Iterator[LocalCopy]:
    """Fetch ``unit``'s objects into a temporary folder (removed afterwards); CarfError naming the URL when one
    cannot be fetched."""
    top = Path(tempfile.mkdtemp(prefix="carf-fetch-")).resolve()
    # The root under its own name and its parent's, as a local SRC has them: a LeRobot dataset's episode ids are
    # its folder's name, an RLDS builder without a name in dataset_info.json is named by the folder above it.
    tail = [n for n in unit.root.split("://", 1)[-1].rstrip("/").split("/")[-2:] if n not in ("", ".", "..")]
    folder = str(Path(top, *tail))
    try:
        fs, _path = _filesystem(unit.url, unit.options)
        todo = list(unit.objects)
        if unit.csv:
            todo.append((unit.csv[0], unit.root.rstrip("/") + "/" + unit.csv[0]))
        for rel, url in todo:
            local = Path(folder, *rel.split("/"))
            if Path(folder) not in local.resolve().parents:  # a key such as ../x never lands outside the folder
                raise CarfError("an object name that leaves its prefix", path=url, hint="rename the object")
            local.parent.mkdir(parents=True, exist_ok=True)
            try:
                fs.get_file(fs._strip_protocol(url), str(local))
            except Exception as e:  # noqa: BLE001 - the backend's errors, named for the user
                raise storage_error(e, url, "fetch the object") from None
        path = Path(folder, *unit.rel.split("/"))
        yield LocalCopy(Unit(path, Path(folder), unit.format), file_sha256(path), folder, unit)
    finally:
        shutil.rmtree(top, ignore_errors=True)

"""LeRobot video features (``dtype = "video"``): each frame a step's camera image, decoded from the dataset's MP4s.

Where a frame is (LeRobot's own layout, both versions read as LeRobot reads them):

- **v3.0**: ``info.json``'s ``video_path`` (``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4``)
  with the episode's ``videos/<key>/chunk_index``, ``file_index`` and ``from_timestamp`` from ``meta/episodes``:
  one file holds many episodes one after the other, and a row's frame is at ``from_timestamp + timestamp``.
- **v2.0 / v2.1**: ``video_path`` (``videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4``),
  one file per episode, ``episode_chunk = episode_index // chunks_size``; a row's frame is at its ``timestamp``.

Decoding is PyAV's (``pip install 'carf[formats]'``; the AV1 files LeRobot writes by default decode with its dav1d):
from the key frame before the episode's first time to its last, each row taking the decoded frame nearest its
time, which must lie within half a frame period (``TOLERANCE_FRAMES``; LeRobot itself refuses a frame further
than its ``tolerance_s`` from the asked time). Frames are stored JPEG-encoded (``JPEG_QUALITY``), as carf stores
every camera: the video's own compression has already happened, so the re-encoding adds little.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError

EXTRA = "formats"  # PyAV comes with pip install 'carf[formats]'
TOLERANCE_FRAMES = 0.5  # a row's frame may be at most this many frame periods from its time
JPEG_QUALITY = 95
EPISODES_GLOB = "meta/episodes/chunk-*/file-*.parquet"  # v3's per-episode metadata
NO_CHECKSUM = ("cannot be checked for corruption: the MP4s of its video features carry no checksum, so a damaged "
               "frame that still decodes goes undetected")


def _av():
    try:
        import av
    except ImportError:
        raise CarfError("LeRobot video features need PyAV", hint=f"pip install 'carf[{EXTRA}]'") from None
    return av


class VideoFrames:
    """The video features of one LeRobot dataset: which file and offset hold an episode's frames, and the frames."""

    def __init__(self, root: Path, info: dict[str, Any], major: str):
        self.root, self.info, self.major = root, info, major
        self._episodes: dict[int, dict[str, Any]] | None = None

    def _episode_rows(self) -> dict[int, dict[str, Any]]:
        """v3: episode_index -> its meta/episodes row (the video columns only), read once."""
        if self._episodes is None:
            import pyarrow as pa
            import pyarrow.parquet as pq

            files = sorted(self.root.glob(EPISODES_GLOB))
            if not files:
                raise CarfError("no meta/episodes/*.parquet: a v3 dataset's videos cannot be placed without it",
                                path=str(self.root), hint="restore meta/episodes, or leave the video out of [cameras]")
            self._episodes = {}
            for f in files:
                try:
                    t = pq.read_table(f)
                except (pa.ArrowException, OSError) as e:
                    raise CarfError(f"{f.relative_to(self.root)} is not a readable Parquet file ({e})",
                                    path=str(self.root)) from None
                cols = [c for c in t.column_names if c == "episode_index" or c.startswith("videos/")]
                for row in t.select(cols).to_pylist():
                    self._episodes[int(row["episode_index"])] = row
        return self._episodes

    def locate(self, key: str, episode: int) -> tuple[Path, float]:
        """(the MP4 holding ``episode``'s frames of video feature ``key``, the time of its first frame in it)."""
        template = self.info.get("video_path")
        if not isinstance(template, str):
            raise CarfError(f"meta/info.json names no video_path, so video feature {key!r} cannot be found",
                            path=str(self.root), hint="restore meta/info.json, or leave the video out of [cameras]")
        try:
            if self.major == "v2":
                size = int(self.info.get("chunks_size") or 1000)
                rel, start = template.format(episode_chunk=episode // size, video_key=key, episode_index=episode), 0.0
            else:
                row = self._episode_rows().get(episode)
                if row is None or row.get(f"videos/{key}/file_index") is None:
                    raise CarfError(f"meta/episodes has no videos/{key} entry for episode {episode}",
                                    path=str(self.root), hint="restore meta/episodes, or leave the video out of [cameras]")
                rel = template.format(video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                                      file_index=int(row[f"videos/{key}/file_index"]))
                start = float(row[f"videos/{key}/from_timestamp"])
        except (KeyError, IndexError, ValueError) as e:
            raise CarfError(f"meta/info.json's video_path {template!r} does not fit this dataset ({e})",
                            path=str(self.root)) from None
        path = (self.root / rel).resolve()
        if not path.is_relative_to(self.root.resolve()):
            raise CarfError(f"video_path leads out of the dataset ({rel})", path=str(self.root))
        return path, start

    def frames(self, key: str, episode: int, times_s: Sequence[float] | np.ndarray, fps: float) -> list[bytes]:
        """The JPEG frame of each of ``episode``'s rows (their ``times_s`` from the episode's start)."""
        path, start = self.locate(key, episode)
        if not path.is_file():
            raise CarfError(f"video file {path.relative_to(self.root.resolve())} is missing (feature {key!r}, "
                            f"episode {episode})", path=str(self.root), hint="restore videos/, or leave it out of [cameras]")
        want = start + np.asarray(times_s, np.float64)
        got_t, got = _nearest_frames(path, want, str(self.root))
        bad = ~(np.abs(got_t - want) <= TOLERANCE_FRAMES / fps + 1e-6)  # nan (no frame at all) is bad too
        if bad.any():
            k = int(np.argmax(bad))
            nearest = "none" if np.isnan(got_t[k]) else f"{got_t[k]:.4f} s"
            raise CarfError(f"{path.name} has no frame within {TOLERANCE_FRAMES:g} frame of {want[k]:.4f} s (feature "
                            f"{key!r}, episode {episode}, frame {k}, and {int(bad.sum()) - 1} more; nearest {nearest})",
                            path=str(self.root), hint="the video and the data files disagree: re-encode or re-export it")
        return got


def _nearest_frames(path: Path, want: np.ndarray, where: str) -> tuple[np.ndarray, list[bytes]]:
    """For each time in ``want`` (seconds in the file), the time of the decoded frame nearest it and that frame's
    JPEG bytes (nan and b"" where the file has no frame at all). Decodes from the key frame before the first time to
    the first frame past the last, encoding only the frames some time takes."""
    av = _av()
    from PIL import Image

    order = np.argsort(want, kind="stable")
    times = np.full(len(want), np.nan)
    out: list[bytes] = [b""] * len(want)
    encoded: dict[int, bytes] = {}

    def take(k: int, n: int, t: float, frame: Any) -> None:
        if n not in encoded:
            buf = io.BytesIO()
            Image.fromarray(frame.to_ndarray(format="rgb24")).save(buf, format="JPEG", quality=JPEG_QUALITY)
            encoded[n] = buf.getvalue()
        times[k], out[k] = t, encoded[n]

    k = 0  # the next time (in order) still without a frame
    prev: tuple[int, float, Any] | None = None
    try:
        with av.open(str(path)) as box:
            stream = box.streams.video[0]
            first = float(want[order[0]]) if len(want) else 0.0
            if first > 0 and stream.time_base is not None:
                box.seek(int(first / stream.time_base), stream=stream, backward=True, any_frame=False)
            for n, frame in enumerate(box.decode(stream)):
                t = frame.time
                if t is None:
                    continue
                while k < len(order) and t >= want[order[k]]:  # the time lies between prev and this frame
                    w = want[order[k]]
                    if prev is not None and w - prev[1] <= t - w:
                        take(int(order[k]), *prev)
                    else:
                        take(int(order[k]), n, float(t), frame)
                    k += 1
                if k == len(order):
                    break
                prev = (n, float(t), frame)
            while k < len(order) and prev is not None:  # past the file's last frame: the last one is nearest
                take(int(order[k]), *prev)
                k += 1
    except CarfError:
        raise
    except Exception as e:  # a damaged file: PyAV raises its own errors (av.error.*), named as the file's
        raise CarfError(f"video file {path.name} cannot be decoded ({type(e).__name__}: {e})", path=where) from None
    return times, out

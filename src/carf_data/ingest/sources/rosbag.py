"""ROS bags through ``rosbags`` (pure Python): rosbag2 SQLite storage (``.db3``, the default before ROS 2 Iron) and
ROS 1 ``.bag`` files, one episode per file, read with the MCAP reader's mapping syntax and alignment.

The bag is opened with ``rosbags.highlevel.AnyReader`` and presented to the MCAP reader's message loop
(``McapSource._read_open``) as an object shaped like ``McapFile``: topics, schema names, one decoder per
connection, messages in the bag's order. So field paths, alignment to the clock topic, staleness, cameras
(``sensor_msgs/msg/CompressedImage`` and ``Image``) and every error message are those of MCAP.

- A ``.db3`` written before ROS 2 Iron carries no message definitions: the mapping names the distro it was
  recorded with, ``[source] typestore = "ros2_humble"`` (any name of ``rosbags.typesys.Stores``); a bag that
  carries its definitions uses them and ignores the typestore.
- A ``.db3`` inside a rosbag2 folder (``metadata.yaml`` beside it) is the episode ``<folder>``; a bag split over
  several ``.db3`` files is read whole through its folder, as the unit of its first file (the others are not
  units of their own).
- Bags record one time per message (the receive time): ``[clock] time = "publish_time"`` is refused.
- Neither format carries a checksum: each file gets one warning saying that corrupt bytes cannot be detected.

``rosbags`` comes with the ``formats`` extra (``pip install 'carf[formats]'``).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import EpisodeData, Unit, episode_stem
from carf_data.ingest.sources.rosbag_file import (
    NO_CHECKSUM,
    SUFFIXES,
    RosbagFile,
    bag_folder,
    corrupt,
    kind_of,
    storage_files,
)


def episode_id(unit: Unit) -> str:
    """``<folder>`` for a .db3 in a rosbag2 folder (``success/ep_0003/ep_0003_0.db3`` -> ``success/ep_0003``), else
    the path without its suffix."""
    folder = bag_folder(unit.path)
    if folder is None:
        return episode_stem(unit.rel)
    try:
        rel = folder.relative_to(unit.root).as_posix()
    except ValueError:
        rel = ""
    return rel if rel not in ("", ".") else folder.name


class RosbagSource:
    name = "rosbag"

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() in SUFFIXES

    def units(self, root: Path) -> list[Path]:
        out = []
        for p in sorted(q for q in root.rglob("*") if q.suffix.lower() in SUFFIXES and q.is_file()):
            folder = bag_folder(p)
            files = storage_files(folder) if folder is not None else []
            if len(files) > 1 and p.name != files[0]:
                continue  # a later split of a bag: read with its first file
            out.append(p)
        return out

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]:
        from carf_data.ingest.sources.mcap import SOURCE as MCAP

        episode = episode_id(unit)
        if mapping.clock.time != "log_time":
            raise CarfError("[clock] time = \"publish_time\": a bag records one time per message (when it was "
                            "received)", path=str(unit.path), episode=episode, hint="leave [clock] time out")
        with corrupt(unit.path, episode):
            bag = RosbagFile(unit.path, mapping.source.typestore)
        try:
            with corrupt(unit.path, episode):
                ep = MCAP._read_open(bag, unit, mapping, episode)
        finally:
            bag.close()
        ep.label_hint = None  # no metadata records in a bag: nothing to say about them
        ep.warnings.append(NO_CHECKSUM.format(kind=kind_of(unit.path)))
        yield ep

    def inspect(self, path: Path) -> dict[str, Any]:
        """Topics with counts, rates, durations, field paths and value ranges, as for MCAP (``rosbag_inspect``)."""
        from carf_data.ingest.sources.rosbag_inspect import inspect_file

        return inspect_file(path)


SOURCE = RosbagSource()

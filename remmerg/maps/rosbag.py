"""Robots' maps from a ROS bag: every OccupancyGrid topic is one robot, its messages its stages.

Reads rosbag2 (a directory with ``metadata.yaml``, sqlite3 or MCAP storage, or a
lone ``.mcap`` / ``.db3`` file) and ROS 1 ``.bag`` files with ``rosbags`` (pure
Python, message types built in, no ROS install). Like :mod:`remmerg.maps.mapio` this
only reads files; the conversion is :func:`remmerg.maps.rosmsg.grid_from_message`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import MapFormatError
from .grid import OccupancyGrid
from .rosmsg import OCCUPANCY_GRID, RosMessageError, grid_from_message, topic_map_id

__all__ = ["BagRobot", "is_bag", "read_bag", "bag_topics"]

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
#: ROS 1 names the type nav_msgs/OccupancyGrid; rosbags reports both as the ROS 2 name
_GRID_TYPES = (OCCUPANCY_GRID, "nav_msgs/OccupancyGrid")


@dataclass(frozen=True)
class BagRobot:
    """One OccupancyGrid topic of a bag: its map id, topic and maps in time order."""

    robot: str
    topic: str
    stages: tuple[OccupancyGrid, ...]


def is_bag(path: Path) -> bool:
    """True for a rosbag2 directory, a ``.mcap`` / ``.db3`` file or a ROS 1 ``.bag`` file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in BAG_SUFFIXES


def _reader_paths(path: Path) -> list[Path]:
    """What ``AnyReader`` opens: a rosbag2 directory (a lone storage file's own directory
    when it holds the bag's metadata) or a ROS 1 file."""
    if path.is_file() and path.suffix.lower() in (".mcap", ".db3") \
            and (path.parent / "metadata.yaml").is_file():
        return [path.parent]
    return [path]


def bag_topics(path: Path) -> dict[str, str]:
    """``{topic: message type}`` of every connection in the bag."""
    from rosbags.highlevel import AnyReader

    with AnyReader(_reader_paths(Path(path))) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def read_bag(path: str | Path, *, topics: str | None = None) -> list[BagRobot]:
    """Every OccupancyGrid topic of ``path`` (matching the regex ``topics``, if given).

    Raises
    ------
    MapFormatError
        When the file is not a readable bag, holds no (matching) OccupancyGrid topic,
        two topics give one map id, or a message is not a valid map; the message names
        the file, the topic and the problem.
    """
    path = Path(path)
    if not path.exists():
        raise MapFormatError("no such file or directory", path)
    try:
        pattern = re.compile(topics) if topics is not None else None
    except re.error as exc:
        raise MapFormatError(f"--topics {topics!r} is not a regular expression: {exc}") from None
    try:
        return _read(path, pattern)
    except MapFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors, and OSError
        raise MapFormatError(f"not a readable ROS bag: {' '.join(str(exc).split()) or type(exc).__name__}",
                             path) from None


def _read(path: Path, pattern: re.Pattern[str] | None) -> list[BagRobot]:
    from rosbags.highlevel import AnyReader

    with AnyReader(_reader_paths(path)) as reader:
        conns = [c for c in reader.connections if c.msgtype in _GRID_TYPES
                 and (pattern is None or pattern.search(c.topic))]
        if not conns:
            kinds = sorted({c.msgtype for c in reader.connections})
            which = " matching --topics" if pattern is not None else ""
            raise MapFormatError(f"bag holds no nav_msgs/msg/OccupancyGrid topic{which} "
                                 f"(types: {', '.join(kinds[:4]) or 'none'})", path)
        ids: dict[str, str] = {}
        for c in conns:
            try:
                mid = topic_map_id(c.topic)
            except RosMessageError as exc:
                raise MapFormatError(str(exc), path) from None
            if ids.setdefault(mid, c.topic) != c.topic:
                raise MapFormatError(f"topics {ids[mid]} and {c.topic} both give map id {mid!r}",
                                     path)
        stages: dict[str, list[OccupancyGrid]] = {c.topic: [] for c in conns}
        for conn, stamp, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                stages[conn.topic].append(grid_from_message(msg, f"{conn.topic} at t={stamp}"))
            except RosMessageError as exc:
                raise MapFormatError(exc.problem, path) from None
    return [BagRobot(topic_map_id(t), t, tuple(g)) for t, g in stages.items() if g]

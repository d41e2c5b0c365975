"""ROS messages <-> remmerg grids: ``nav_msgs/msg/OccupancyGrid`` and ``tf2_msgs/msg/TFMessage``.

Pure computation on bytes (CDR, as ROS 2 sends it over DDS and Zenoh, with its
4-byte encapsulation header), through the ``rosbags`` type store: no ROS install,
no hand-written codec. What a robot's OccupancyGrid becomes (CLI_CONTRACT, the
bag paragraph of ``remmerg merge``):

* cells 100 occupied ... -1 unknown; values in between are split by map_server's
  default thresholds: > 65 occupied, < 20 free, else unknown (so a message and the
  trinary map file a staged directory holds give the same grid);
* row 0 of the message is the bottom row, as in :class:`remmerg.maps.grid.OccupancyGrid`;
* ``info.origin`` is the pose of cell (0, 0)'s corner; its yaw comes from the
  quaternion (a rotation out of the plane is refused).

Type hashes (REP-2016 ``RIHS01_...``, part of rmw_zenoh's key expressions) are
computed by the type store from the message definitions, never typed in.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from ..errors import MapFormatError
from .grid import OccupancyGrid
from .transform import Rigid2D

__all__ = ["OCCUPANCY_GRID", "TF_MESSAGE", "MAX_MESSAGE_BYTES", "MAX_MESSAGE_CELLS",
           "RosMessageError", "RosTransform", "topic_map_id", "type_hash", "dds_type_name",
           "grid_from_message", "decode_occupancy_grid", "encode_occupancy_grid",
           "occupancy_grid_message",
           "encode_tf", "decode_tf"]

OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
#: the largest OccupancyGrid accepted (cells; 64 Mi: 3.2 km x 3.2 km at 0.4 m)
MAX_MESSAGE_CELLS = 1 << 26
#: the largest payload looked at (the cells plus a generous header)
MAX_MESSAGE_BYTES = MAX_MESSAGE_CELLS + 4096
#: map_server's default thresholds, in percent (CLI_CONTRACT)
OCCUPIED_ABOVE, FREE_BELOW = 65, 20
_TOPIC = re.compile(r"^/?[A-Za-z0-9_~{}]+(/[A-Za-z0-9_~{}]+)*$")


class RosMessageError(MapFormatError):
    """A ROS message that is not a valid map (or TF): malformed CDR, wrong type, bad values."""


@dataclass(frozen=True)
class RosTransform:
    """One ``geometry_msgs/TransformStamped`` restricted to the plane."""

    parent: str
    child: str
    pose: Rigid2D
    stamp: float = 0.0


@lru_cache(maxsize=1)
def _store() -> Any:
    from rosbags.typesys import Stores, get_typestore

    # Jazzy's definitions: OccupancyGrid and TFMessage are the same in every ROS 2
    # distribution since Foxy (and their hashes in Humble's store equal Jazzy's).
    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(msgtype: str) -> str:
    """The REP-2016 type hash ``RIHS01_<sha256>`` of ``msgtype``, computed from its definition."""
    return str(_store().hash_rihs01(msgtype))


def dds_type_name(msgtype: str) -> str:
    """The DDS name rmw_zenoh puts in its keys: ``nav_msgs::msg::dds_::OccupancyGrid_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_map_id(topic: str) -> str:
    """A topic's map id (CLI_CONTRACT): no leading slash, no final ``/map``, ``/`` -> ``_``.

    ``/robot1/map`` -> ``robot1``, ``/map`` -> ``map``, ``/a/b/grid`` -> ``a_b_grid``.

    Raises
    ------
    RosMessageError
        When ``topic`` is not a ROS topic name.
    """
    if not isinstance(topic, str) or not _TOPIC.match(topic) or len(topic) > 256:
        raise RosMessageError(f"not a ROS topic name: {str(topic)[:80]!r}")
    name = topic.strip("/")
    if name.endswith("/map"):
        name = name[: -len("/map")]
    return name.replace("/", "_")


# -- OccupancyGrid -> grid ----------------------------------------------------
def _yaw(q: Any, where: str) -> float:
    """The yaw of a planar quaternion (x, y, z, w), refusing NaN and out-of-plane rotations."""
    v = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    n = float(np.linalg.norm(v)) if np.isfinite(v).all() else math.nan
    if not math.isfinite(n) or n < 1e-9:
        raise RosMessageError(f"{where}: orientation quaternion is not finite or has zero length")
    x, y, z, w = v / n
    if abs(x) > 1e-3 or abs(y) > 1e-3:
        raise RosMessageError(f"{where}: orientation is not a rotation about z (roll/pitch)")
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def grid_from_message(msg: Any, where: str = "OccupancyGrid") -> OccupancyGrid:
    """The grid of a deserialized ``nav_msgs/msg/OccupancyGrid`` (ROS 1 or ROS 2).

    Raises
    ------
    RosMessageError
        On an empty or absurdly large grid, a size that does not match its data, a
        resolution or origin that is not finite and positive, or cells outside -1..100.
    """
    info = msg.info
    w, h = int(info.width), int(info.height)
    if w <= 0 or h <= 0:
        raise RosMessageError(f"{where}: empty grid ({w} x {h} cells)")
    if w * h > MAX_MESSAGE_CELLS:
        raise RosMessageError(f"{where}: {w} x {h} cells exceeds the limit of {MAX_MESSAGE_CELLS}")
    data = np.asarray(msg.data)
    if data.size != w * h:
        raise RosMessageError(f"{where}: {data.size} cells for a {w} x {h} grid")
    # float32 on the wire: its shortest decimal form (0.05, not 0.0500000007), the value
    # the map's YAML file would hold
    res = float(str(np.float32(info.resolution)))
    if not (math.isfinite(res) and 1e-4 <= res <= 1e3):
        raise RosMessageError(f"{where}: resolution {res} is not a plausible cell size in metres")
    p = info.origin.position
    if not all(math.isfinite(float(c)) and abs(float(c)) < 1e7 for c in (p.x, p.y, p.z)):
        raise RosMessageError(f"{where}: origin position is not finite (or absurdly far)")
    yaw = _yaw(info.origin.orientation, where)
    d = data.astype(np.int16).reshape(h, w)
    if ((d < -1) | (d > 100)).any():
        raise RosMessageError(f"{where}: cell values outside -1..100")
    states = np.where(d > OCCUPIED_ABOVE, 100, np.where((d >= 0) & (d < FREE_BELOW), 0, -1))
    return OccupancyGrid.from_states(states.astype(np.int8), res,
                                     Rigid2D(float(p.x), float(p.y), yaw))


def decode_occupancy_grid(payload: bytes) -> tuple[OccupancyGrid, str]:
    """``(grid, frame_id)`` of an OccupancyGrid in CDR (with its encapsulation header).

    Raises
    ------
    RosMessageError
        On anything that is not a valid OccupancyGrid: truncated or trailing bytes,
        a message of another type, absurd sizes, a NaN origin (see :func:`grid_from_message`).
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise RosMessageError("OccupancyGrid payload must be bytes")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise RosMessageError(f"OccupancyGrid of {len(payload)} bytes exceeds the limit")
    if len(payload) < 4 or bytes(payload[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise RosMessageError("not CDR: missing or unknown encapsulation header")
    try:
        msg = _store().deserialize_cdr(bytes(payload), OCCUPANCY_GRID)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types on bad bytes
        raise RosMessageError(f"malformed OccupancyGrid CDR: {type(exc).__name__}") from None
    frame = str(msg.header.frame_id)
    if len(frame) > 256:
        raise RosMessageError("OccupancyGrid frame_id longer than 256 characters")
    return grid_from_message(msg), frame


# -- grid -> OccupancyGrid, TF -------------------------------------------------
def _time(stamp: float, store: Any = None) -> Any:
    T = (store or _store()).types["builtin_interfaces/msg/Time"]
    sec = math.floor(stamp)
    return T(sec=int(sec), nanosec=min(999_999_999, int(round((stamp - sec) * 1e9))))


def _quaternion(yaw: float, store: Any = None) -> Any:
    Q = (store or _store()).types["geometry_msgs/msg/Quaternion"]
    return Q(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _header(stamp: float, frame_id: str, store: Any) -> Any:
    H = store.types["std_msgs/msg/Header"]
    extra = {"seq": 0} if "seq" in H.__dataclass_fields__ else {}  # ROS 1's header
    return H(stamp=_time(stamp, store), frame_id=frame_id, **extra)


def occupancy_grid_message(grid: OccupancyGrid, *, frame_id: str = "map", stamp: float = 0.0,
                           store: Any = None) -> Any:
    """An OccupancyGrid message object of ``grid``'s tri-state cells (100 / 0 / -1).

    ``store`` is a rosbags type store (default: ROS 2 Jazzy's; pass ROS 1 Noetic's to
    write a ROS 1 bag).
    """
    store = store or _store()
    t = store.types
    o = grid.origin
    origin = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=o.x, y=o.y, z=0.0),
                                         orientation=_quaternion(o.yaw, store))
    rows, cols = grid.shape
    info = t["nav_msgs/msg/MapMetaData"](map_load_time=_time(stamp, store),
                                         resolution=grid.resolution, width=cols, height=rows,
                                         origin=origin)
    return t[OCCUPANCY_GRID](header=_header(stamp, frame_id, store), info=info,
                             data=np.ascontiguousarray(grid.states().ravel(), dtype=np.int8))


def encode_occupancy_grid(grid: OccupancyGrid, *, frame_id: str = "map",
                          stamp: float = 0.0) -> bytes:
    """CDR of an OccupancyGrid holding ``grid``'s tri-state cells (100 / 0 / -1)."""
    msg = occupancy_grid_message(grid, frame_id=frame_id, stamp=stamp)
    return bytes(_store().serialize_cdr(msg, OCCUPANCY_GRID))


def encode_tf(transforms: list[RosTransform]) -> bytes:
    """CDR of a ``tf2_msgs/msg/TFMessage`` of planar transforms (z = 0)."""
    ts = _store()
    t = ts.types
    out = []
    for tr in transforms:
        header = _header(tr.stamp, tr.parent, ts)
        v = t["geometry_msgs/msg/Vector3"](x=tr.pose.x, y=tr.pose.y, z=0.0)
        out.append(t["geometry_msgs/msg/TransformStamped"](
            header=header, child_frame_id=tr.child,
            transform=t["geometry_msgs/msg/Transform"](translation=v,
                                                       rotation=_quaternion(tr.pose.yaw))))
    return bytes(ts.serialize_cdr(t[TF_MESSAGE](transforms=out), TF_MESSAGE))


def decode_tf(payload: bytes) -> list[RosTransform]:
    """The planar transforms of a TFMessage in CDR (the inverse of :func:`encode_tf`)."""
    try:
        msg = _store().deserialize_cdr(bytes(payload), TF_MESSAGE)
    except Exception as exc:  # noqa: BLE001
        raise RosMessageError(f"malformed TFMessage CDR: {type(exc).__name__}") from None
    out = []
    for tr in msg.transforms:
        q, v = tr.transform.rotation, tr.transform.translation
        stamp = tr.header.stamp.sec + tr.header.stamp.nanosec * 1e-9
        out.append(RosTransform(tr.header.frame_id, tr.child_frame_id,
                                Rigid2D(float(v.x), float(v.y), _yaw(q, "transform")), stamp))
    return out

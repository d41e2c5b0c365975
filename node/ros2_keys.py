"""Where ROS 2 topics live in Zenoh's key space: zenoh-bridge-ros2dds's layout and rmw_zenoh's.

* ``bridge`` (zenoh-bridge-ros2dds): topic ``/robot1/map`` is the key ``robot1/map``
  (no leading slash), under an optional bridge namespace prefix ``P/``.
* ``rmw`` (rmw_zenoh, Jazzy and later): ``DOMAIN/robot1/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_<hash>``;
  every entity also declares a liveliness token
  ``@ros2_lv/DOMAIN/ZID/NODE_ID/ENTITY_ID/KIND/%/NAMESPACE/NODE/TOPIC/TYPE/HASH/QOS``
  (``/`` mangled to ``%``) that ``ros2 topic list`` reads, and every publication
  carries a 33-byte attachment: sequence number and source timestamp (int64 LE),
  the GID length (16) and the publisher's GID.

Pure string and byte handling; the gateway (``remmerg.node.ros2_gateway``) declares them.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from remmerg.maps.rosmsg import OCCUPANCY_GRID, dds_type_name, type_hash

__all__ = ["Layout", "make_layout", "attachment", "parse_attachment", "NODE_NAME",
           "QOS_LATCHED", "QOS_TF"]

NODE_NAME = "remmerg_gateway"
#: rmw_zenoh's compact QoS: reliable, transient local, keep last 1 (a latched map)
QOS_LATCHED = "1:1:1,1:,:,:,,"
#: reliable, volatile, keep last 100 (what tf2's broadcasters use)
QOS_TF = "1:2:1,100:,:,:,,"


def _mangle(name: str) -> str:
    return "%" + name.strip("/").replace("/", "%") if name.strip("/") else "%"


@dataclass(frozen=True)
class Layout:
    """One of the two key layouts (``kind`` ``bridge`` or ``rmw``)."""

    kind: str
    prefix: str = ""    # bridge namespace (bridge layout)
    domain: int = 0     # ROS_DOMAIN_ID (rmw layout)

    def _pre(self) -> str:
        return f"{self.prefix.strip('/')}/" if self.prefix.strip("/") else ""

    def key(self, topic: str, msgtype: str) -> str:
        """The data key of ``topic`` carrying ``msgtype``."""
        name = topic.strip("/")
        if self.kind == "bridge":
            return self._pre() + name
        return f"{self.domain}/{name}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"

    def map_selector(self) -> str:
        """The key expression of every robot map topic (``.../map``), any type hash."""
        if self.kind == "bridge":
            return self._pre() + "**/map"
        return f"{self.domain}/**/map/{dds_type_name(OCCUPANCY_GRID)}/*"

    def topic_of(self, key: str) -> str | None:
        """The ROS topic (``/robot1/map``) of a data key, or None when it is not one of ours to read."""
        key = str(key)
        if self.kind == "bridge":
            pre = self._pre()
            if not key.startswith(pre):
                return None
            name = key[len(pre):]
        else:
            parts = key.split("/")
            if len(parts) < 4 or parts[0] != str(self.domain) \
                    or parts[-2] != dds_type_name(OCCUPANCY_GRID):
                return None
            name = "/".join(parts[1:-2])
        if not name or name.split("/")[0] in ("remmerg", "") or name.startswith("@"):
            return None  # our own output (remmerg/map) and remmerg's fleet keys
        return "/" + name

    def hash_of(self, key: str) -> str | None:
        """The type hash chunk of an rmw key (None in the bridge layout)."""
        return str(key).rsplit("/", 1)[-1] if self.kind == "rmw" else None

    # -- rmw_zenoh's graph ----------------------------------------------------
    def node_token(self, zid: str) -> str:
        return f"@ros2_lv/{self.domain}/{zid}/0/0/NN/%/%/{NODE_NAME}"

    def entity_token(self, zid: str, entity_id: int, kind: str, topic: str, msgtype: str,
                     qos: str) -> str:
        """The liveliness token of a publisher (``MP``) or subscription (``MS``) of ours."""
        return (f"@ros2_lv/{self.domain}/{zid}/0/{entity_id}/{kind}/%/%/{NODE_NAME}/"
                f"{_mangle(topic)}/{dds_type_name(msgtype)}/{type_hash(msgtype)}/{qos}")

    def graph_selector(self) -> str:
        return f"@ros2_lv/{self.domain}/**"

    def publisher_topic(self, token: str) -> str | None:
        """The topic of another node's OccupancyGrid publisher token on a ``.../map`` topic."""
        parts = str(token).split("/")
        if len(parts) < 13 or parts[5] != "MP" or parts[10] != dds_type_name(OCCUPANCY_GRID) \
                or parts[8] == NODE_NAME:
            return None
        topic = "/" + parts[9].replace("%", "/").strip("/")
        return topic if topic.endswith("/map") and not topic.startswith("/remmerg/") else None


def make_layout(kind: str, *, prefix: str = "", domain: int = 0) -> Layout:
    """A validated layout (ValueError on a bad kind, prefix or domain)."""
    if kind not in ("bridge", "rmw"):
        raise ValueError(f"--layout must be bridge or rmw, got {kind!r}")
    if not 0 <= domain <= 232:
        raise ValueError(f"--domain must lie in 0..232 (ROS_DOMAIN_ID), got {domain}")
    if any(c in prefix for c in "*$?#") or "//" in prefix.strip("/"):
        raise ValueError(f"--bridge-prefix {prefix!r} is not a plain key prefix")
    return Layout(kind, prefix, domain)


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's publication attachment: seq, source timestamp, GID length and GID."""
    return struct.pack("<qqB", seq, stamp_ns, len(gid)) + gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(seq, stamp_ns, gid) of an attachment (ValueError when malformed)."""
    if len(data) < 17:
        raise ValueError("attachment shorter than 17 bytes")
    seq, stamp, n = struct.unpack_from("<qqB", data)
    if len(data) != 17 + n:
        raise ValueError("attachment GID length does not match")
    return seq, stamp, bytes(data[17:])

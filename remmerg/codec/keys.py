"""Zenoh key expressions of remmerg, and the ids that make them.

Keys (FLEET and ids are single key chunks, see :func:`check_chunk`)::

    remmerg/FLEET/map/ROBOT       map message, latest version (put + queryable)
    remmerg/FLEET/tree            tree message, latest version (put + queryable)
    remmerg/FLEET/alive/ROLE/ID   liveliness tokens (ROLE: robot | merger | viewer)
    remmerg/FLEET/state/ID        a merger's persisted state (queryable): the hand-over
                                  when two sides of a partition meet again

The messages published on them are in :mod:`remmerg.codec.wire`.
"""

from __future__ import annotations

import re

__all__ = ["CHUNK", "alive_key", "check_chunk", "map_key", "robot_of_key", "state_key", "tree_key"]

#: One key chunk: a fleet, robot or node id.
CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")


def check_chunk(name: str, what: str = "name") -> str:
    """Validate a fleet, robot or node id as one Zenoh key chunk.

    Raises
    ------
    ValueError
        When ``name`` holds anything but letters, digits, ``_ . -`` (1-128 chars).
    """
    if not isinstance(name, str) or not CHUNK.match(name):
        raise ValueError(f"invalid {what} {name!r}: use 1-128 letters, digits, '_', '.', '-'")
    return name


def map_key(fleet: str, robot: str = "*") -> str:
    """``remmerg/FLEET/map/ROBOT`` (``ROBOT='*'`` gives the wildcard of all maps)."""
    return f"remmerg/{check_chunk(fleet, 'fleet')}/map/{robot if robot == '*' else check_chunk(robot, 'robot id')}"


def tree_key(fleet: str) -> str:
    """``remmerg/FLEET/tree``."""
    return f"remmerg/{check_chunk(fleet, 'fleet')}/tree"


def state_key(fleet: str, merger_id: str = "*") -> str:
    """``remmerg/FLEET/state/ID``: merger ``ID``'s state hand-over (``*``: any merger)."""
    mid = merger_id if merger_id == "*" else check_chunk(merger_id, "merger id")
    return f"remmerg/{check_chunk(fleet, 'fleet')}/state/{mid}"


def alive_key(fleet: str, role: str = "*", node_id: str = "*") -> str:
    """``remmerg/FLEET/alive/ROLE/ID`` (``*`` allowed for ROLE and ID)."""
    parts = [role if role == "*" else check_chunk(role, "role"),
             node_id if node_id == "*" else check_chunk(node_id, "node id")]
    return f"remmerg/{check_chunk(fleet, 'fleet')}/alive/{parts[0]}/{parts[1]}"


def robot_of_key(key: str) -> str | None:
    """The last chunk of a ``.../map/ROBOT`` or ``.../alive/ROLE/ID`` key."""
    tail = str(key).rsplit("/", 1)[-1]
    return tail if CHUNK.match(tail) else None



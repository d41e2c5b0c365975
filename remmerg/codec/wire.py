"""Wire schemas of remmerg (msgpack), versioned and validated on unpack.

Every message is one msgpack map with an integer ``schema`` and a ``kind``.
Decoders trust nothing: wrong schema or kind, wrong types or sizes, oversize
payloads, non-finite numbers and garbage bytes all raise
:class:`~remmerg.errors.WireFormatError` (the caller counts, logs with the
sender's key, and drops). Unknown extra fields are ignored, so new fields can be
added without a schema bump; removing or retyping a field bumps ``schema``.

Keys (:mod:`remmerg.codec.keys`; FLEET and ids are single key chunks)::

    remmerg/FLEET/map/ROBOT       map message, latest version (put + queryable)
    remmerg/FLEET/tree            tree message, latest version (put + queryable)
    remmerg/FLEET/alive/ROLE/ID   liveliness tokens (ROLE: robot | merger | viewer)

Map message, schema 1 (``kind: "map"``)::

    fleet, robot: str        version: int >= 0 (monotonic per robot, survives restarts)
    stamp: float             sender's wall clock, seconds since the Unix epoch
    rows, cols: int          resolution: float > 0     origin: [x, y, yaw]
    occupied_thresh, free_thresh: float in [0, 1]
    cells: {"enc": "q8z", "scale": float > 0, "data": bytes}   or
           {"enc": "f32z", "data": bytes}
    pose: [x, y, yaw] | nil  robot pose in its own map frame

``q8z`` cells are log-odds quantised to int8 (``q = round(lo / scale)``,
decoded ``q * scale``), row 0 first (the bottom row, as in the grid), then
zlib-compressed. Loss: ``|error| <= scale / 2`` per cell, with
``scale = min(max|lo| / 127, band / 4)`` where ``band`` is the width of the
unknown band between the two log-odds thresholds; cells beyond ``127 * scale``
are clipped (they stay far beyond the thresholds). The tri-state view
(occupied / free / unknown) is preserved **exactly**: the encoder nudges any
cell whose decoded state would differ by one quantum, and falls back to
lossless ``f32z`` if that cannot work.

Tree message, schema 1 (``kind: "tree"``)::

    fleet, merger_id: str    epoch: int >= 0 (bumped at each merger (re)start)
    version: int >= 0        monotonic across restarts and take-overs
    stamp: float             map_versions: {robot: int}   (versions the tree used)
    hypotheses: [{id, left, right, x, y, yaw, score, ...}]
                             optional: threshold: float, size: int >= 1 (local maps),
                             merger: str (the local merger that proposed it)
    roots: [str]             rejected: [{left, right, x, y, yaw, score, ...}]
                             optional: id, kind ("proposal" | "deleted"), merger: str,
                             reason: str (<= 4096 chars), iteration: int >= 0,
                             threshold: float
    maps: {map_id: {root, x, y, yaw}}  largest: int
    history: [{left, right, attempts: int}]   merge attempts per pair of items
    params: {str: scalar}    engine parameters
    alive: [str]             robots whose liveliness token the merger sees
    events: [{str: scalar}]  recent merge-log events, newest last (bounded)
    stats: {str: scalar}     iteration count, iteration seconds, malformed count...

``hypotheses``, ``roots``, ``rejected``, ``maps`` and ``largest`` are exactly the
``remmerg merge`` JSON object of CLI_CONTRACT (:meth:`TreeMessage.summary`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from ..errors import MapFormatError, WireFormatError
from ..maps.grid import OccupancyGrid, states_from_logodds
from ..maps.transform import Rigid2D
from .fields import (
    MAX_ITEMS,
    MAX_STR,
    as_chunk,
    as_float,
    as_int,
    as_pose,
    as_scalar,
    as_str,
    need,
    need_map,
    records,
)
from .keys import check_chunk

__all__ = [
    "SCHEMA",
    "MAX_MAP_BYTES",
    "MAX_TREE_BYTES",
    "MAX_CELLS",
    "MapMessage",
    "TreeMessage",
    "encode_map",
    "decode_map",
    "encode_tree",
    "decode_tree",
    "check_envelope",
]

SCHEMA = 1
MAX_MAP_BYTES = 32 * 1024 * 1024
MAX_TREE_BYTES = 16 * 1024 * 1024
MAX_CELLS = 4096 * 4096
MAX_EVENTS = 200


# -- messages -----------------------------------------------------------------
@dataclass(frozen=True)
class MapMessage:
    """A robot's local map as it travels (decoded)."""

    fleet: str
    robot: str
    version: int
    grid: OccupancyGrid
    stamp: float
    pose: Rigid2D | None = None
    schema: int = SCHEMA


@dataclass(frozen=True)
class TreeMessage:
    """The merger's versioned hypothesis tree (decoded)."""

    fleet: str
    merger_id: str
    epoch: int
    version: int
    stamp: float
    map_versions: dict[str, int]
    hypotheses: list[dict[str, Any]]
    roots: list[str]
    rejected: list[dict[str, Any]]
    maps: dict[str, dict[str, Any]]
    largest: int
    history: list[dict[str, Any]] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)
    alive: list[str] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    schema: int = SCHEMA

    def summary(self) -> dict[str, Any]:
        """The ``remmerg merge`` JSON object (CLI_CONTRACT) this tree carries."""
        return {"hypotheses": self.hypotheses, "roots": self.roots, "rejected": self.rejected,
                "maps": self.maps, "largest": self.largest}


# -- map cells ----------------------------------------------------------------
def _quantise(grid: OccupancyGrid) -> tuple[float, np.ndarray] | None:
    """int8 log-odds with the tri-state kept exact, or None when impossible."""
    lo = grid.logodds
    occ, free = grid.occupied_logodds(), grid.free_logodds()
    band = max(occ - free, 1e-6)
    peak = float(np.abs(lo).max()) if lo.size else 0.0
    scale = float(np.float32(min(max(peak / 127.0, 1e-6), band / 4.0)))
    s32 = np.float32(scale)
    q = np.clip(np.rint(lo / s32), -127, 127).astype(np.int8)
    # Rounding moves a cell by at most scale / 2: only cells within one quantum of a
    # threshold, or clipped ones, can change state. Check and fix just those.
    flat, qf = lo.ravel(), q.ravel()
    idx = np.flatnonzero((np.abs(flat - occ) <= scale) | (np.abs(flat - free) <= scale)
                         | (np.abs(flat) >= 126.5 * scale))
    want = _rank(states_from_logodds(flat[idx], occ, free))
    for _ in range(3):
        got = _rank(states_from_logodds(qf[idx].astype(np.float32) * s32, occ, free))
        bad = got != want
        if not bad.any():
            return scale, q
        # One quantum towards the wanted side fixes every rounding miss.
        step = np.sign(want[bad] - got[bad])
        qf[idx[bad]] = np.clip(qf[idx[bad]].astype(np.int16) + step, -127, 127).astype(np.int8)
    return None


def _rank(states: np.ndarray) -> np.ndarray:
    """Tri-state in log-odds order: FREE 0 < UNKNOWN 1 < OCCUPIED 2."""
    return np.where(states == 0, 0, np.where(states > 0, 2, 1)).astype(np.int16)


def _encode_cells(grid: OccupancyGrid, *, lossless: bool, level: int) -> dict[str, Any]:
    quant = None if lossless else _quantise(grid)
    if quant is None:
        return {"enc": "f32z", "data": zlib.compress(grid.logodds.astype("<f4").tobytes(), level)}
    scale, q = quant
    return {"enc": "q8z", "scale": scale, "data": zlib.compress(q.tobytes(), level)}


def _inflate(data: bytes, size: int) -> bytes:
    """zlib-decompress exactly ``size`` bytes, refusing bombs and short data."""
    try:
        d = zlib.decompressobj()
        out = d.decompress(data, size)
        if d.unconsumed_tail or not d.eof or len(out) != size:
            raise WireFormatError(f"cells decompress to the wrong size (want {size} bytes)")
    except zlib.error as exc:
        raise WireFormatError(f"cells are not valid zlib data: {exc}") from exc
    return out


def _decode_cells(c: Any, rows: int, cols: int) -> np.ndarray:
    need_map(c, "cells")
    enc = c.get("enc")
    data = need(c, "data", bytes, "cells")
    n = rows * cols
    if enc == "q8z":
        scale = as_float(c.get("scale"), "cells.scale")
        if not scale > 0:
            raise WireFormatError("cells.scale must be > 0")
        q = np.frombuffer(_inflate(data, n), np.int8).reshape(rows, cols)
        return q.astype(np.float32) * np.float32(scale)
    if enc == "f32z":
        lo = np.frombuffer(_inflate(data, 4 * n), "<f4").reshape(rows, cols).astype(np.float32)
        if not np.isfinite(lo).all():
            raise WireFormatError("cells hold non-finite log-odds")
        return lo
    raise WireFormatError(f"unknown cell encoding {enc!r}")


# -- envelope -----------------------------------------------------------------
def _unpack(data: Any, limit: int, kind: str) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireFormatError(f"{kind} message must be bytes, got {type(data).__name__}")
    if len(data) > limit:
        raise WireFormatError(f"{kind} message of {len(data)} bytes exceeds the limit of {limit}")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types on garbage
        raise WireFormatError(f"{kind} message is not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise WireFormatError(f"{kind} message must be a map, got {type(obj).__name__}")
    if obj.get("schema") != SCHEMA or isinstance(obj.get("schema"), bool):
        raise WireFormatError(f"unsupported schema {obj.get('schema')!r} (this build reads {SCHEMA})")
    if obj.get("kind") != kind:
        raise WireFormatError(f"expected kind {kind!r}, got {obj.get('kind')!r}")
    return obj


# -- encode / decode ----------------------------------------------------------
def encode_map(robot: str, version: int, grid: OccupancyGrid, *, fleet: str = "default",
               pose: Rigid2D | None = None, stamp: float, lossless: bool = False,
               level: int = 6) -> bytes:
    """Pack a local map (see the module docstring for the schema and its loss).

    Parameters
    ----------
    robot, fleet
        Key chunks naming the sender and its fleet.
    version
        Monotonic per-robot version (>= 0).
    grid
        The map; log-odds travel quantised to int8 unless ``lossless``.
    pose
        The robot's current pose in its map frame, if known.
    stamp
        Wall-clock time of the map, seconds since the Unix epoch.
    """
    check_chunk(robot, "robot id")
    check_chunk(fleet, "fleet")
    if isinstance(version, bool) or not isinstance(version, int | np.integer) or version < 0:
        raise ValueError(f"version must be a non-negative integer, got {version!r}")
    if grid.logodds.size > MAX_CELLS:
        raise ValueError(f"map of {grid.logodds.size} cells exceeds the wire limit of {MAX_CELLS}")
    o = grid.origin
    msg = {
        "schema": SCHEMA, "kind": "map", "fleet": fleet, "robot": robot, "version": int(version),
        "stamp": float(stamp), "rows": grid.shape[0], "cols": grid.shape[1],
        "resolution": grid.resolution, "origin": [o.x, o.y, o.yaw],
        "occupied_thresh": grid.occupied_thresh, "free_thresh": grid.free_thresh,
        "cells": _encode_cells(grid, lossless=lossless, level=level),
        "pose": None if pose is None else [pose.x, pose.y, pose.yaw],
    }
    return msgpack.packb(msg, use_bin_type=True)


def decode_map(data: bytes) -> MapMessage:
    """Unpack and validate a map message.

    Raises
    ------
    WireFormatError
        On anything that does not follow schema 1 exactly.
    """
    m = _unpack(data, MAX_MAP_BYTES, "map")
    rows = as_int(m.get("rows"), "rows", 0, MAX_CELLS)
    cols = as_int(m.get("cols"), "cols", 0, MAX_CELLS)
    if rows * cols > MAX_CELLS:
        raise WireFormatError(f"map of {rows}x{cols} cells exceeds the limit of {MAX_CELLS}")
    lo = _decode_cells(m.get("cells"), rows, cols)
    pose = None if m.get("pose") is None else as_pose(m["pose"], "pose")
    try:
        grid = OccupancyGrid(lo, as_float(m.get("resolution"), "resolution"),
                             as_pose(m.get("origin"), "origin"),
                             occupied_thresh=as_float(m.get("occupied_thresh"), "occupied_thresh"),
                             free_thresh=as_float(m.get("free_thresh"), "free_thresh"))
    except MapFormatError as exc:
        raise WireFormatError(f"invalid grid: {exc}") from None
    return MapMessage(fleet=as_chunk(m.get("fleet"), "fleet"), robot=as_chunk(m.get("robot"), "robot"),
                      version=as_int(m.get("version"), "version"), grid=grid,
                      stamp=as_float(m.get("stamp"), "stamp"), pose=pose)


_HYP_NUM = ("x", "y", "yaw", "score")


def _opt_str(v: Any, where: str) -> str:
    """A short string (a merger name, a rejection kind); may be empty."""
    if not isinstance(v, str) or len(v) > MAX_STR:
        raise WireFormatError(f"{where} must be a string of at most {MAX_STR} chars")
    return v


def _text(v: Any, where: str) -> str:
    if not isinstance(v, str) or len(v) > 4096:
        raise WireFormatError(f"{where} must be a string of at most 4096 chars")
    return v


#: Optional fields of hypotheses and rejected entries (``Engine.summary``), typed
#: when present; trees without them (older mergers) still decode.
_HYP_OPT = {"threshold": as_float, "merger": _opt_str,
            "size": lambda v, w: as_int(v, w, 1, MAX_ITEMS)}
_REJ_OPT = {"threshold": as_float, "merger": _opt_str, "kind": _opt_str, "reason": _text,
            "iteration": lambda v, w: as_int(v, w), "id": _opt_str}


def _typed(recs: list[dict[str, Any]], where: str, spec: dict[str, Any]) -> list[dict[str, Any]]:
    """Check the optional fields ``spec`` names, where present (``None`` = absent)."""
    for i, rec in enumerate(recs):
        for k, check in spec.items():
            if rec.get(k) is not None:
                rec[k] = check(rec[k], f"{where}[{i}].{k}")
    return recs


def encode_tree(*, fleet: str, merger_id: str, epoch: int, version: int, stamp: float,
                summary: dict[str, Any], map_versions: dict[str, int],
                history: list[dict[str, Any]] | None = None, params: dict[str, Any] | None = None,
                alive: list[str] | None = None, events: list[dict[str, Any]] | None = None,
                stats: dict[str, Any] | None = None) -> bytes:
    """Pack a tree message; ``summary`` is the ``remmerg merge`` object (engine.summary()).

    The result is validated by :func:`decode_tree` before it is returned, so a
    merger can never publish a message its peers would drop.
    """
    msg = {
        "schema": SCHEMA, "kind": "tree", "fleet": fleet, "merger_id": merger_id,
        "epoch": int(epoch), "version": int(version), "stamp": float(stamp),
        "map_versions": {str(k): int(v) for k, v in map_versions.items()},
        "hypotheses": list(summary.get("hypotheses", [])), "roots": list(summary.get("roots", [])),
        "rejected": list(summary.get("rejected", [])), "maps": dict(summary.get("maps", {})),
        "largest": int(summary.get("largest", 0)), "history": list(history or []),
        "params": dict(params or {}), "alive": sorted(alive or []),
        "events": list(events or [])[-MAX_EVENTS:], "stats": dict(stats or {}),
    }
    data = msgpack.packb(_plain(msg), use_bin_type=True)
    decode_tree(data)
    return data


def _plain(o: Any) -> Any:
    """numpy scalars and tuples -> plain msgpack types."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_plain(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def check_envelope(data: Any, kind: str) -> None:
    """The cheap part of validation: size limit, msgpack, ``schema`` and ``kind``.

    For a consumer that only fully decodes the newest message of a key (maps and
    trees are states) but still counts every malformed one it received; a message
    that passes here may still fail :func:`decode_map` / :func:`decode_tree`.

    Raises
    ------
    WireFormatError
        When the message fails these checks.
    """
    if kind not in ("map", "tree"):
        raise ValueError(f"unknown message kind {kind!r}")
    _unpack(data, MAX_MAP_BYTES if kind == "map" else MAX_TREE_BYTES, kind)


def decode_tree(data: bytes) -> TreeMessage:
    """Unpack and validate a tree message.

    Raises
    ------
    WireFormatError
        On anything that does not follow schema 1 exactly.
    """
    m = _unpack(data, MAX_TREE_BYTES, "tree")
    mv = need_map(m.get("map_versions"), "map_versions")
    maps = need_map(m.get("maps"), "maps")
    if len(maps) > MAX_ITEMS or len(mv) > MAX_ITEMS:
        raise WireFormatError("too many maps")
    for k, p in maps.items():
        need_map(p, f"maps[{k!r}]")
        as_str(p.get("root"), f"maps[{k!r}].root")
        for f in ("x", "y", "yaw"):
            as_float(p.get(f), f"maps[{k!r}].{f}")
    roots = m.get("roots")
    if not isinstance(roots, list) or len(roots) > MAX_ITEMS:
        raise WireFormatError("roots must be a list")
    alive = m.get("alive", [])
    if not isinstance(alive, list) or len(alive) > MAX_ITEMS:
        raise WireFormatError("alive must be a list")
    params = need_map(m.get("params", {}), "params")
    stats = need_map(m.get("stats", {}), "stats")
    return TreeMessage(
        fleet=as_chunk(m.get("fleet"), "fleet"), merger_id=as_chunk(m.get("merger_id"), "merger_id"),
        epoch=as_int(m.get("epoch"), "epoch"), version=as_int(m.get("version"), "version"),
        stamp=as_float(m.get("stamp"), "stamp"),
        map_versions={as_chunk(k, "map_versions key"): as_int(v, f"map_versions[{k!r}]")
                      for k, v in mv.items()},
        hypotheses=_typed(records(m.get("hypotheses"), "hypotheses", _HYP_NUM,
                                   ("id", "left", "right")), "hypotheses", _HYP_OPT),
        roots=[as_str(r, "roots[]") for r in roots],
        rejected=_typed(records(m.get("rejected"), "rejected", _HYP_NUM, ("left", "right")),
                        "rejected", _REJ_OPT),
        maps=maps, largest=as_int(m.get("largest"), "largest"),
        history=records(m.get("history", []), "history", ("attempts",), ("left", "right")),
        params={str(k): as_scalar(v, f"params.{k}") for k, v in params.items()},
        alive=[as_chunk(a, "alive[]") for a in alive],
        events=records(m.get("events", []), "events", (), (), limit=MAX_EVENTS),
        stats={str(k): as_scalar(v, f"stats.{k}") for k, v in stats.items()},
    )

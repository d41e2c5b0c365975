"""Atomic persistence of node state: write a temp file, fsync, rename, fsync the directory.

A reader therefore sees either the previous complete file or the new complete
file, never a torn one, even if the process is killed with SIGKILL or the
machine loses power mid-write.

Two users: the merger's state (:func:`save_merger_state`, an envelope around
``remmerg.codec.state.pack_state``; :class:`MergerStateFile` keeps the last good
state and reserves tree versions ahead) and a robot's last published map version
(:class:`VersionCounter`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from remmerg.errors import WireFormatError

__all__ = ["atomic_write", "MergerSnapshot", "save_merger_state", "load_merger_state",
           "pack_snapshot", "snapshot_from_bytes",
           "MergerStateFile", "RESERVE", "VersionCounter"]

SNAPSHOT_SCHEMA = 1
#: tree versions reserved in the state file at a time by trees published between
#: two saves (a restart after a kill may skip up to this many versions; they only
#: need to grow)
RESERVE = 64


def atomic_write(path: str | Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically and durably."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


@dataclass
class MergerSnapshot:
    """What a merger needs to resume: identity, counters and the engine's packed state."""

    fleet: str
    merger_id: str
    epoch: int
    version: int
    engine: bytes
    extra: dict[str, Any]


def pack_snapshot(snap: MergerSnapshot) -> bytes:
    """A merger snapshot as msgpack bytes (the state file's content, and the hand-over)."""
    doc = {"schema": SNAPSHOT_SCHEMA, "kind": "merger-state", "fleet": snap.fleet,
           "merger_id": snap.merger_id, "epoch": int(snap.epoch), "version": int(snap.version),
           "engine": snap.engine, "extra": snap.extra}
    return msgpack.packb(doc, use_bin_type=True)


def save_merger_state(path: str | Path, snap: MergerSnapshot) -> None:
    """Persist a merger snapshot atomically."""
    atomic_write(path, pack_snapshot(snap))


def snapshot_from_bytes(data: bytes, where: str = "merger state") -> MergerSnapshot:
    """Decode :func:`pack_snapshot` bytes; ``WireFormatError`` if they are not one."""
    try:
        doc = msgpack.unpackb(data, raw=False)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types
        raise WireFormatError(f"{where}: not a merger state ({type(exc).__name__})") from None
    ok = (isinstance(doc, dict) and doc.get("schema") == SNAPSHOT_SCHEMA
          and doc.get("kind") == "merger-state" and isinstance(doc.get("engine"), bytes)
          and all(isinstance(doc.get(k), int) and doc[k] >= 0 for k in ("epoch", "version"))
          and all(isinstance(doc.get(k), str) for k in ("fleet", "merger_id"))
          and isinstance(doc.get("extra", {}), dict | None))
    if not ok:
        raise WireFormatError(f"{where}: not a merger state of schema {SNAPSHOT_SCHEMA}")
    return MergerSnapshot(doc["fleet"], doc["merger_id"], doc["epoch"], doc["version"],
                          doc["engine"], dict(doc.get("extra") or {}))


def load_merger_state(path: str | Path) -> MergerSnapshot | None:
    """Read a snapshot; None when the file does not exist.

    Raises
    ------
    WireFormatError
        When the file exists but is not a merger snapshot of this schema.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    return snapshot_from_bytes(data, str(path))


class MergerStateFile:
    """A merger's state file and its last good packed engine state.

    :meth:`save` after every iteration; :meth:`reserve` before publishing a tree
    whose version is above the saved one (in the middle of an iteration), so a
    merger killed right after publishing still resumes above every version it
    published. Versions are reserved :data:`RESERVE` at a time: one write + fsync
    per ``RESERVE`` such trees, not per tree. Without a ``path`` nothing is
    written, but the last good state is still kept (to recover from a failed
    iteration).
    """

    def __init__(self, path: str | Path | None, fleet: str, merger_id: str) -> None:
        self.path = None if path is None else Path(path)
        self.fleet, self.merger_id = fleet, merger_id
        self.good: bytes | None = None  # packed engine state after the last good iteration
        self.extra: dict[str, Any] = {}  # saved with it (the merge history per origin)
        self.reserved = 0  # versions up to this one are covered by the file
        #: the last snapshot written (or found in the file at start), as bytes: what
        #: the merger hands over to another one; replaced, never mutated (the
        #: queryable thread reads it)
        self.snapshot: bytes | None = None
        if self.path is not None and self.path.is_file():
            self.snapshot = self.path.read_bytes()

    def load(self) -> MergerSnapshot | None:
        """The snapshot in the file (None without a file); it becomes the last good state.

        Raises
        ------
        WireFormatError
            When the file is not a merger state, or one of another fleet.
        """
        snap = load_merger_state(self.path) if self.path is not None else None
        if snap is not None:
            if snap.fleet != self.fleet:
                raise WireFormatError(f"{self.path}: state of fleet {snap.fleet!r}, not {self.fleet!r}")
            self.good, self.extra = snap.engine, dict(snap.extra)
        return snap

    def save(self, engine: bytes, epoch: int, version: int,
             extra: dict[str, Any] | None = None) -> None:
        """Keep ``engine`` as the last good state and write it with ``epoch`` and ``version``."""
        self.good = engine
        if extra is not None:
            self.extra = dict(extra)
        data = pack_snapshot(MergerSnapshot(self.fleet, self.merger_id, epoch, version, engine,
                                            self.extra))
        self.snapshot = data
        if self.path is not None:
            atomic_write(self.path, data)
            self.reserved = version

    def reserve(self, epoch: int, version: int) -> None:
        """Make sure the file covers ``version`` (with the last good state) before it goes out."""
        if self.path is None or self.good is None or version <= self.reserved:
            return
        self.reserved = version + RESERVE
        # the hand-over carries the reserved version too: above every tree published
        self.snapshot = pack_snapshot(MergerSnapshot(self.fleet, self.merger_id, epoch,
                                                     self.reserved, self.good, self.extra))
        atomic_write(self.path, self.snapshot)


class VersionCounter:
    """A robot's map version: monotonic, and across restarts too.

    With a ``path`` the last issued version is persisted (atomically) before it is
    used; without one, versions are milliseconds of wall-clock time, forced to
    grow by at least 1 (monotonic across restarts as long as the clock does not
    jump back).
    """

    def __init__(self, path: str | Path | None = None, *, clock: Any = None) -> None:
        import time

        self._clock = clock or time.time
        self.path = None if path is None else Path(path)
        self.last = -1
        if self.path is not None and self.path.exists():
            text = self.path.read_text().strip()
            if not text.isdigit():
                raise WireFormatError(f"{self.path}: not a version counter file")
            self.last = int(text)

    def next(self) -> int:
        """Issue the next version (persisted first when there is a path)."""
        if self.path is not None:
            v = self.last + 1
            atomic_write(self.path, f"{v}\n".encode())
        else:
            v = max(self.last + 1, int(self._clock() * 1000))
        self.last = v
        return v

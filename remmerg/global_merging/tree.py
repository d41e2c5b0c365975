"""The data structures of ReMMerg's global merging (thesis 3.1, 3.2.1-3.2.2).

* :class:`Hypothesis` -- the triple <left, right, transform> plus its evaluation. Its
  ``transform`` places ``right``'s frame in ``left``'s frame; the frame of any item
  is the world frame of its leftmost local map.
* :class:`HypothesisTree` -- a forest of full binary trees whose leaves are the
  local maps, each exactly once. Items (maps or hypotheses) with no parent are the
  top-level (highest-level) items.
* :class:`RejectedList` -- hypotheses judged wrong, so they are not proposed again.
* :class:`MergeHistory` -- merge attempts per unordered pair of items, and the
  inputs of the last attempt so an unchanged pair is not attempted again.

Deletion follows the three scenarios of thesis 3.2.2, see :meth:`HypothesisTree.delete`.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from ..maps.transform import Rigid2D

__all__ = [
    "DeleteOutcome",
    "Hypothesis",
    "HypothesisTree",
    "MergeHistory",
    "RejectedEntry",
    "RejectedList",
    "hypothesis_id",
    "pair_key",
    "HYPOTHESIS_PREFIX",
]

#: Hypothesis ids start with this; map ids may not.
HYPOTHESIS_PREFIX = "h-"

#: Kinds of rejected entries: a proposal that scored below its threshold, and an
#: accepted hypothesis deleted because new map data contradicted it.
PROPOSAL = "proposal"
DELETED = "deleted"


def hypothesis_id(left: str, right: str, transform: Rigid2D, cell: float) -> str:
    """Deterministic id of <left, right, transform>.

    The transform is quantised to ``cell`` metres (about one map cell) and one
    degree, so re-proposing the same merge gives the same id.
    """
    qx, qy, qa = transform.quantised(cell=cell, angle=math.radians(1.0))
    digest = hashlib.sha1(f"{left}|{right}|{qx},{qy},{qa}".encode()).hexdigest()
    return HYPOTHESIS_PREFIX + digest[:10]


def pair_key(a: str, b: str) -> tuple[str, str]:
    """The unordered pair {a, b} as a sorted tuple."""
    return (a, b) if a <= b else (b, a)


def _rigid(d: Any) -> Rigid2D:
    return Rigid2D(float(d["x"]), float(d["y"]), float(d["yaw"]))


@dataclass(slots=True)
class Hypothesis:
    """<left, right, transform>: ``right`` placed in ``left``'s frame.

    ``score`` is the latest evaluation, ``versions`` the leaf map versions it was
    evaluated at, ``threshold`` the confirmation threshold it must keep meeting.
    """

    left: str
    right: str
    transform: Rigid2D
    score: float
    threshold: float
    id: str
    merger: str = ""
    versions: dict[str, int] = field(default_factory=dict)
    created: int = 0

    @classmethod
    def make(cls, left: str, right: str, transform: Rigid2D, score: float, threshold: float,
             *, cell: float, merger: str = "", versions: dict[str, int] | None = None,
             created: int = 0) -> Hypothesis:
        """A hypothesis with its deterministic id (see :func:`hypothesis_id`)."""
        return cls(left, right, transform, float(score), float(threshold),
                   hypothesis_id(left, right, transform, cell), merger,
                   dict(versions or {}), created)

    def to_dict(self) -> dict[str, Any]:
        """A plain (msgpack/JSON-able) dict."""
        return {"id": self.id, "left": self.left, "right": self.right,
                **self.transform.as_dict(), "score": self.score, "threshold": self.threshold,
                "merger": self.merger, "versions": dict(self.versions), "created": self.created}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Hypothesis:
        return cls(str(d["left"]), str(d["right"]), _rigid(d), float(d["score"]),
                   float(d["threshold"]), str(d["id"]), str(d.get("merger", "")),
                   {str(k): int(v) for k, v in dict(d.get("versions", {})).items()},
                   int(d.get("created", 0)))


@dataclass(frozen=True, slots=True)
class DeleteOutcome:
    """What one deletion did: the hypotheses removed (the failed one first), the
    entry that went to the rejected list, and the rejected entries dropped."""

    deleted: tuple[Hypothesis, ...]
    rejected: RejectedEntry | None
    dropped: tuple[RejectedEntry, ...]


class HypothesisTree:
    """A forest of full binary trees over local maps (thesis 3.2.1)."""

    def __init__(self) -> None:
        self._maps: dict[str, None] = {}          # insertion-ordered set of leaves
        self._hyps: dict[str, Hypothesis] = {}     # insertion (creation) order
        self._parent: dict[str, str] = {}

    # -- queries ------------------------------------------------------------
    @property
    def maps(self) -> list[str]:
        """Local map ids, in the order they were added."""
        return list(self._maps)

    @property
    def hypotheses(self) -> dict[str, Hypothesis]:
        """Hypotheses by id (read-only use; change the tree with add/delete)."""
        return self._hyps

    def __contains__(self, item: object) -> bool:
        return item in self._maps or item in self._hyps

    def __len__(self) -> int:
        return len(self._hyps)

    def is_map(self, item: str) -> bool:
        return item in self._maps

    def get(self, hid: str) -> Hypothesis:
        return self._hyps[hid]

    def parent(self, item: str) -> str | None:
        return self._parent.get(item)

    def top_level(self) -> list[str]:
        """The highest-level items: maps in no hypothesis, then root hypotheses."""
        return [m for m in self._maps if m not in self._parent] + \
               [h for h in self._hyps if h not in self._parent]

    roots = top_level

    def children(self, item: str) -> tuple[str, ...]:
        h = self._hyps.get(item)
        return () if h is None else (h.left, h.right)

    def leaves(self, item: str) -> list[str]:
        """Local maps under ``item``, left to right."""
        out: list[str] = []
        stack = [item]
        while stack:
            it = stack.pop()
            h = self._hyps.get(it)
            if h is None:
                out.append(it)
            else:
                stack += [h.right, h.left]
        return out

    def size(self, item: str) -> int:
        """Number of local maps under ``item``."""
        return len(self.leaves(item))

    def leftmost(self, item: str) -> str:
        """The map whose frame is ``item``'s frame."""
        while item in self._hyps:
            item = self._hyps[item].left
        return item

    def ancestors(self, item: str) -> list[str]:
        """Hypotheses that depend on ``item``, parent first."""
        out = []
        while item in self._parent:
            item = self._parent[item]
            out.append(item)
        return out

    def root_of(self, item: str) -> str:
        anc = self.ancestors(item)
        return anc[-1] if anc else item

    def descendants(self, item: str) -> list[str]:
        """Every item under ``item`` (hypotheses and maps), pre-order, not ``item`` itself."""
        out: list[str] = []
        stack = list(reversed(self.children(item)))
        while stack:
            it = stack.pop()
            out.append(it)
            stack += reversed(self.children(it))
        return out

    def poses(self, item: str) -> dict[str, Rigid2D]:
        """Pose of every item under ``item`` (and itself) in ``item``'s frame.

        The pose of an item is the pose of its frame (its leftmost map's world
        frame); a left child shares its parent's frame, a right child is placed by
        the parent's transform.
        """
        out = {item: Rigid2D.identity()}
        stack = [item]
        while stack:
            it = stack.pop()
            h = self._hyps.get(it)
            if h is None:
                continue
            p = out[it]
            out[h.left] = p
            out[h.right] = p @ h.transform
            stack += [h.left, h.right]
        return out

    def map_poses(self, item: str) -> dict[str, Rigid2D]:
        """Pose of every local map under ``item`` in ``item``'s frame."""
        return {k: v for k, v in self.poses(item).items() if k in self._maps}

    def bottom_up(self) -> list[str]:
        """Hypothesis ids, every one after all hypotheses below it."""
        depth: dict[str, int] = {}

        def height(it: str) -> int:
            if it not in self._hyps:
                return 0
            if it not in depth:
                h = self._hyps[it]
                depth[it] = 1 + max(height(h.left), height(h.right))
            return depth[it]

        order = {h: i for i, h in enumerate(self._hyps)}
        return sorted(self._hyps, key=lambda h: (height(h), order[h]))

    # -- changes ------------------------------------------------------------
    def add_map(self, map_id: str) -> bool:
        """Add a local map as a new top-level leaf; False if it is already there."""
        if not map_id or map_id.startswith(HYPOTHESIS_PREFIX):
            raise ValueError(f"invalid map id {map_id!r} (empty or starts with {HYPOTHESIS_PREFIX!r})")
        if map_id in self._maps:
            return False
        self._maps[map_id] = None
        return True

    def add(self, hyp: Hypothesis) -> None:
        """Add a hypothesis over two distinct top-level items."""
        if hyp.id in self or not hyp.id.startswith(HYPOTHESIS_PREFIX):
            raise ValueError(f"hypothesis id {hyp.id!r} is taken or malformed")
        for it in (hyp.left, hyp.right):
            if it not in self:
                raise ValueError(f"unknown item {it!r}")
            if it in self._parent:
                raise ValueError(f"item {it!r} is already part of {self._parent[it]!r}")
        if hyp.left == hyp.right:
            raise ValueError("a hypothesis needs two different items")
        self._hyps[hyp.id] = hyp
        self._parent[hyp.left] = hyp.id
        self._parent[hyp.right] = hyp.id

    def _remove(self, hid: str) -> Hypothesis:
        h = self._hyps.pop(hid)
        self._parent.pop(h.left, None)
        self._parent.pop(h.right, None)
        self._parent.pop(hid, None)
        return h

    def delete(self, hid: str, rejected: RejectedList | None = None, *, iteration: int = 0,
               reason: str = "", kind: str = DELETED) -> DeleteOutcome:
        """Delete hypothesis ``hid`` by the scenarios of thesis 3.2.2.

        1. ``hid`` is top-level: it is removed and goes to the rejected list.
        2. Hypotheses depend on it in the tree: they are removed too, but only
           ``hid`` (the lowest) goes to the rejected list -- the others cannot be
           proposed again without it. Their other components become top-level.
        3. Rejected entries that have ``hid`` or one of the removed dependants as a
           component are dropped from the rejected list: they can no longer be
           proposed, and keeping them would refer to items that do not exist.

        ``kind`` is the kind of ``hid``'s rejected entry: ``deleted`` (evidence
        against it, the default) or ``proposal`` (no longer believed, but not
        contradicted: re-scored on newer maps like a failed proposal).
        """
        if hid not in self._hyps:
            raise KeyError(hid)
        chain = [hid] + self.ancestors(hid)
        deleted = tuple(self._remove(h) for h in reversed(chain))[::-1]
        entry = dropped = None
        if rejected is not None:
            dropped = rejected.drop_involving(set(chain))
            entry = rejected.add(deleted[0], kind=kind, iteration=iteration, reason=reason)
        return DeleteOutcome(deleted, entry, tuple(dropped or ()))

    # -- checks and persistence ---------------------------------------------
    def problems(self) -> list[str]:
        """Violations of the tree invariants (empty when the tree is sound)."""
        out = []
        seen: dict[str, int] = {}
        for root in self.top_level():
            for leaf in self.leaves(root):
                seen[leaf] = seen.get(leaf, 0) + 1
        for m in self._maps:
            if seen.get(m, 0) != 1:
                out.append(f"map {m} is a leaf {seen.get(m, 0)} times")
        for extra in set(seen) - set(self._maps):
            out.append(f"leaf {extra} is not a map")
        for h in self._hyps.values():
            for c in (h.left, h.right):
                if c not in self or self._parent.get(c) != h.id:
                    out.append(f"{h.id}: child {c} missing or not linked")
        for c, p in self._parent.items():
            if p not in self._hyps or c not in self.children(p):
                out.append(f"{c}: parent {p} does not hold it")
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"maps": list(self._maps), "hypotheses": [h.to_dict() for h in self._hyps.values()]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HypothesisTree:
        t = cls()
        for m in d["maps"]:
            t.add_map(str(m))
        for hd in d["hypotheses"]:  # creation order: components always come first
            t.add(Hypothesis.from_dict(hd))
        return t


@dataclass(slots=True)
class RejectedEntry:
    """A rejected hypothesis: ``kind`` is "proposal" (scored below its threshold
    when proposed) or "deleted" (accepted once, contradicted by later map data)."""

    hyp: Hypothesis
    kind: str
    iteration: int = 0
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {**self.hyp.to_dict(), "kind": self.kind, "rejected_at": self.iteration,
                "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RejectedEntry:
        return cls(Hypothesis.from_dict(d), str(d["kind"]), int(d.get("rejected_at", 0)),
                   str(d.get("reason", "")))


class RejectedList:
    """Hypotheses not to be proposed again (thesis 3.2.1), in insertion order."""

    def __init__(self) -> None:
        self._entries: dict[str, RejectedEntry] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self) -> Iterator[RejectedEntry]:
        return iter(list(self._entries.values()))

    def __contains__(self, hid: object) -> bool:
        return hid in self._entries

    def add(self, hyp: Hypothesis, *, kind: str = PROPOSAL, iteration: int = 0,
            reason: str = "") -> RejectedEntry:
        """Add (or refresh) the entry of ``hyp``; a "deleted" entry is never
        downgraded to "proposal"."""
        if kind not in (PROPOSAL, DELETED):
            raise ValueError(f"unknown rejection kind {kind!r}")
        old = self._entries.get(hyp.id)
        if old is not None and old.kind == DELETED:
            kind = DELETED
        entry = RejectedEntry(hyp, kind, iteration, reason)
        self._entries[hyp.id] = entry
        return entry

    def remove(self, hid: str) -> RejectedEntry:
        return self._entries.pop(hid)

    def get(self, hid: str) -> RejectedEntry | None:
        return self._entries.get(hid)

    def transforms_for(self, left: str, right: str) -> list[Rigid2D]:
        """Rejected transforms placing ``right`` in ``left``'s frame."""
        out = []
        for e in self._entries.values():
            if (e.hyp.left, e.hyp.right) == (left, right):
                out.append(e.hyp.transform)
            elif (e.hyp.left, e.hyp.right) == (right, left):
                out.append(e.hyp.transform.inverse())
        return out

    def for_pair(self, a: str, b: str) -> list[RejectedEntry]:
        key = pair_key(a, b)
        return [e for e in self._entries.values() if pair_key(e.hyp.left, e.hyp.right) == key]

    def blocks(self, left: str, right: str, transform: Rigid2D, *, dist: float,
               angle: float) -> RejectedEntry | None:
        """The entry that rules out ``transform`` for the pair, if any."""
        for e in self.for_pair(left, right):
            t = e.hyp.transform if e.hyp.left == left else e.hyp.transform.inverse()
            if transform.close_to(t, dist=dist, angle=angle):
                return e
        return None

    def drop_involving(self, items: Iterable[str]) -> list[RejectedEntry]:
        """Remove and return the entries with one of ``items`` as a component."""
        s = set(items)
        gone = [e for e in self._entries.values() if e.hyp.left in s or e.hyp.right in s]
        for e in gone:
            del self._entries[e.hyp.id]
        return gone

    def to_list(self) -> list[dict[str, Any]]:
        return [e.to_dict() for e in self._entries.values()]

    @classmethod
    def from_list(cls, items: Iterable[dict[str, Any]]) -> RejectedList:
        r = cls()
        for d in items:
            e = RejectedEntry.from_dict(d)
            r._entries[e.hyp.id] = e
        return r


class MergeHistory:
    """Merge attempts per unordered pair of items (thesis eq. 3.2), plus the
    signature of each pair's last attempt (its inputs: items and map versions)."""

    def __init__(self) -> None:
        self._count: dict[tuple[str, str], int] = {}
        self._sig: dict[tuple[str, str], str] = {}

    def __len__(self) -> int:
        return len(self._count)

    def count(self, a: str, b: str) -> int:
        return self._count.get(pair_key(a, b), 0)

    def unchanged(self, a: str, b: str, signature: str) -> bool:
        """True when the last attempt on {a, b} had exactly these inputs."""
        return self._sig.get(pair_key(a, b)) == signature

    def record(self, a: str, b: str, signature: str) -> int:
        """Count one attempt on {a, b}; returns the new count."""
        k = pair_key(a, b)
        self._count[k] = self._count.get(k, 0) + 1
        self._sig[k] = signature
        return self._count[k]

    def total(self) -> int:
        return sum(self._count.values())

    def prune(self, items: Iterable[str]) -> None:
        """Forget pairs involving items that no longer exist."""
        s = set(items)
        for k in [k for k in self._count if k[0] in s or k[1] in s]:
            self._count.pop(k, None)
            self._sig.pop(k, None)

    def to_list(self) -> list[list[Any]]:
        return [[a, b, n, self._sig.get((a, b), "")] for (a, b), n in self._count.items()]

    @classmethod
    def from_list(cls, rows: Iterable[Any]) -> MergeHistory:
        h = cls()
        for a, b, n, sig in rows:
            k = pair_key(str(a), str(b))
            h._count[k] = int(n)
            if sig:
                h._sig[k] = str(sig)
        return h

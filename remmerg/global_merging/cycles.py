"""Settling refused merges with the whole fleet: cycle consistency.

A pair of maps may be undecidable alone: in a corridor or a near-symmetric hall
the right placement and a shifted or turned one score alike, and the acceptance
rule refuses both (:mod:`remmerg.acceptance`, "ambiguous"). For the fleet it
usually is decidable. If map X may sit on Y in two ways, Y on Z in two ways and
X on Z in two ways, only the right choices compose into a closed loop:
``T_xy @ T_yz == T_xz`` up to the robots' drift. Wrong placements of different
pairs are wrong in unrelated ways, so they close a loop by chance only where the
world itself is symmetric -- and then more than one combination closes. This is
the pairwise consistency test that robust multi-robot SLAM uses to reject
outlier loop closures (PCM), applied to the alternatives of refused merges.

The engine keeps, for every pair of local maps whose merge was refused as
ambiguous or thin, the placements it could not tell apart (:class:`Pending`).
:func:`settle` looks at every triple of top-level items joined pairwise by such
placements (converted through the items' trees, so a pending placement between
two maps inside merged components still counts) and returns the triples where
**exactly one** combination closes the loop and no other triple disagrees about
any of its three pairs. The engine then checks each placement with EvaLIM on the
current maps and accepts it as ordinary hypotheses: re-evaluated, deletable and
reversible like any other (docs/merge.md).

Pure: transforms in, decisions out.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..maps.transform import Rigid2D

__all__ = ["Closure", "Pending", "gap", "item_edges", "settle"]


@dataclass(frozen=True, slots=True)
class Pending:
    """Placements of local map ``right`` in local map ``left``'s frame that an
    attempt could not choose between (best first), as (transform, score)."""

    left: str
    right: str
    placements: tuple[tuple[Rigid2D, float], ...]
    iteration: int = 0
    reason: str = ""

    def key(self) -> tuple[str, str]:
        return (self.left, self.right) if self.left <= self.right else (self.right, self.left)

    def oriented(self) -> Pending:
        """The same evidence with ``left <= right`` (transforms inverted if needed)."""
        if self.left <= self.right:
            return self
        return Pending(self.right, self.left,
                       tuple((t.inverse(), s) for t, s in self.placements),
                       self.iteration, self.reason)

    def to_dict(self) -> dict[str, Any]:
        return {"left": self.left, "right": self.right, "iteration": self.iteration,
                "reason": self.reason,
                "placements": [[t.x, t.y, t.yaw, s] for t, s in self.placements]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Pending:
        return cls(str(d["left"]), str(d["right"]),
                   tuple((Rigid2D(float(x), float(y), float(yaw)), float(s))
                         for x, y, yaw, s in d["placements"]),
                   int(d.get("iteration", 0)), str(d.get("reason", "")))


@dataclass(frozen=True, slots=True)
class Closure:
    """A loop of three top-level items closed by exactly one combination of their
    pending placements: ``xy`` places ``y`` in ``x``'s frame, ``yz`` ``z`` in
    ``y``'s, ``xz`` ``z`` in ``x``'s; ``error`` is the loop's misfit in metres at
    ``z``'s centre."""

    x: str
    y: str
    z: str
    xy: Rigid2D
    yz: Rigid2D
    xz: Rigid2D
    error: float


def gap(t1: Rigid2D, t2: Rigid2D, at: np.ndarray) -> tuple[float, float]:
    """(metres, radians) between two placements, measured at the point ``at`` of
    the placed frame (a transform's translation alone depends on where the frame's
    origin lies, far from the map perhaps)."""
    d = float(np.linalg.norm(t1.apply(at) - t2.apply(at)))
    return d, abs(math.remainder(t1.yaw - t2.yaw, 2.0 * math.pi))


def item_edges(pending: Iterable[Pending], owner: Mapping[str, str],
               pose: Mapping[str, Rigid2D]) -> dict[tuple[str, str], list[Rigid2D]]:
    """Pending placements between top-level items: for maps ``a`` in item ``X``
    (pose ``pose[a]`` in X's frame) and ``b`` in ``Y``, a placement ``t`` of b in a
    becomes ``pose[a] @ t @ pose[b]^-1``, Y in X's frame. Keys are (X, Y) with
    ``X < Y``; pairs inside one item, or with a map no item holds, are skipped."""
    out: dict[tuple[str, str], list[Rigid2D]] = {}
    for p in pending:
        x, y = owner.get(p.left), owner.get(p.right)
        if x is None or y is None or x == y:
            continue
        ts = [pose[p.left] @ t @ pose[p.right].inverse() for t, _ in p.placements]
        if x > y:
            x, y, ts = y, x, [t.inverse() for t in ts]
        out.setdefault((x, y), []).extend(ts)
    return out


def _dedupe(ts: list[Rigid2D], at: np.ndarray, dist: float, angle: float) -> list[Rigid2D]:
    out: list[Rigid2D] = []
    for t in ts:
        if not any(gap(t, o, at)[0] <= dist and gap(t, o, at)[1] <= angle for o in out):
            out.append(t)
    return out


def settle(edges: Mapping[tuple[str, str], list[Rigid2D]], centre: Mapping[str, np.ndarray], *,
           dist: float, angle: float, max_items: int = 96) -> list[Closure]:
    """The loops the pending placements decide (see the module doc).

    Parameters
    ----------
    edges
        :func:`item_edges`: placements of Y in X's frame per item pair (X < Y).
    centre
        A point of each item's known area, in its frame, where misfits are measured.
    dist, angle
        How far (metres, radians) a loop may miss closing: the robots' drift.
    max_items
        Items beyond this many (by name) are not looked at (bounds the work).

    Returns
    -------
    list of Closure
        Loops closed by exactly one combination, none of whose pairs another
        closed loop places differently; best-fitting first.
    """
    items = sorted({i for k in edges for i in k})[:max_items]
    at = {i: np.asarray(centre.get(i, np.zeros(2)), float) for i in items}
    e = {k: _dedupe(v, at[k[1]], dist, angle) for k, v in edges.items()}
    found: list[Closure] = []
    for x, y, z in itertools.combinations(items, 3):
        exy, eyz, exz = e.get((x, y)), e.get((y, z)), e.get((x, z))
        if not exy or not eyz or not exz:
            continue
        closing = []
        for txy, tyz, txz in itertools.product(exy, eyz, exz):
            d, a = gap(txy @ tyz, txz, at[z])
            if d <= dist and a <= angle:
                closing.append(Closure(x, y, z, txy, tyz, txz, d))
        if len(closing) == 1:
            found.append(closing[0])
        elif len(closing) > 1:
            # Several ways to close the loop: the world is symmetric here. Any
            # pair of it that another loop decides is in doubt as well.
            found.append(Closure(x, y, z, Rigid2D.identity(), Rigid2D.identity(),
                                 Rigid2D.identity(), math.inf))
    # A pair two loops place differently (or that a symmetric loop leaves open) is
    # not decided by either.
    placed: dict[tuple[str, str], list[Rigid2D | None]] = {}
    for c in found:
        for key, t in (((c.x, c.y), c.xy), ((c.y, c.z), c.yz), ((c.x, c.z), c.xz)):
            placed.setdefault(key, []).append(None if math.isinf(c.error) else t)

    def agreed(key: tuple[str, str]) -> bool:
        ts = placed[key]
        if any(t is None for t in ts):
            return False
        first = ts[0]
        assert first is not None
        return all(t is not None and gap(first, t, at[key[1]])[0] <= dist
                   and gap(first, t, at[key[1]])[1] <= angle for t in ts)

    good = [c for c in found if not math.isinf(c.error)
            and agreed((c.x, c.y)) and agreed((c.y, c.z)) and agreed((c.x, c.z))]
    return sorted(good, key=lambda c: (c.error, c.x, c.y, c.z))

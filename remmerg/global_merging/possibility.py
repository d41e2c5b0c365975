"""The full hypothesis set of a fleet (thesis 5.3.1-5.3.3): what the local merger allows.

The thesis judged ReMMerg's tree against *every* hypothesis the local merger makes
possible. Its pieces, as computed here:

* **Possibility edges** -- every pair of local maps the local merger can join: its
  best candidate on the two final maps scores at or above the threshold for two
  maps. The **possibility sets** are the connected groups of maps under these edges
  (thesis figures 5.3, 5.5, 5.7).
* **Hypotheses** -- a hypothesis over a set of maps S is a full binary tree: two
  disjoint possible hypotheses over S1 and S2 = S - S1 joined. The join is possible
  when some possibility edge links S1 and S2, and S2 placed on S1 through the best
  such edge scores (EvaLIM, between the two rendered sides) at or above the
  threshold for |S| maps -- the fixed one, or the adaptive one of table 5.6. Each
  side is rendered with the poses of its maximum-score spanning tree of edges.
  So the verdict on a join depends on the two *sets*, not on how each side was
  built; this is the model (the summary of the thesis does not say how it rendered
  the sides), and it is what makes counting cheap: the number of trees over S is
  ``N(S) = sum over possible joins {S1, S2} of N(S1) N(S2)`` -- counted, never listed.
* **Levels** -- hypotheses by their number of maps; how often each map occurs per
  level (tables 5.3-5.5).
* **Deadlocks** -- hypotheses (below the full level) that no hypothesis over all maps
  contains (tables 5.7-5.9): with the set model, those over a set S from which no
  chain of possible joins reaches the whole fleet.

Bounds: sets are bit masks over at most :data:`MAX_MAPS` maps (the splits examined
grow as 3^n / 2), and at most ``max_joins`` joins are scored; beyond that the result
says ``truncated`` and its counts cover the sets finished before the cap.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from ..maps.grid import OccupancyGrid
from ..maps.render import render_global
from ..maps.transform import Rigid2D

__all__ = ["MAX_MAPS", "Edge", "HypothesisSet", "enumerate_hypotheses", "possibility_sets",
           "set_poses", "JoinScorer"]

#: Largest fleet analysed (2^n sets, 3^n / 2 splits).
MAX_MAPS = 14
#: Default cap on the joins scored by EvaLIM.
MAX_JOINS = 4000


@dataclass(frozen=True)
class Edge:
    """A pair of maps the local merger can join: ``transform`` places ``b`` in ``a``."""

    a: str
    b: str
    transform: Rigid2D
    score: float


@dataclass
class HypothesisSet:
    """Counts of every hypothesis the possibility edges allow (see the module doc).

    ``trees[mask]`` is the number of hypotheses (trees) over the maps of ``mask``
    (bit i: ``names[i]``); ``extendable`` the masks some chain of joins takes to the
    whole fleet.
    """

    names: tuple[str, ...]
    trees: dict[int, int] = field(default_factory=dict)
    extendable: set[int] = field(default_factory=set)
    joins_scored: int = 0
    truncated: bool = False

    def members(self, mask: int) -> list[str]:
        return [n for i, n in enumerate(self.names) if mask >> i & 1]

    def level_counts(self) -> dict[int, int]:
        """Hypotheses per level (number of maps), levels 2..n."""
        out = {k: 0 for k in range(2, len(self.names) + 1)}
        for mask, n in self.trees.items():
            k = mask.bit_count()
            if k >= 2:
                out[k] += n
        return out

    def deadlocks(self) -> dict[int, int]:
        """Per level below the full one: hypotheses no full hypothesis contains."""
        out = {k: 0 for k in range(2, len(self.names))}
        for mask, n in self.trees.items():
            k = mask.bit_count()
            if 2 <= k < len(self.names) and mask not in self.extendable:
                out[k] += n
        return out

    def map_shares(self) -> dict[int, dict[str, float]]:
        """Per level, % of its hypotheses that hold each map; level 0 is the total
        over every level (tables 5.3-5.5)."""
        per: dict[int, dict[str, int]] = {k: dict.fromkeys(self.names, 0)
                                          for k in (0, *range(2, len(self.names) + 1))}
        for mask, n in self.trees.items():
            k = mask.bit_count()
            if k < 2:
                continue
            for m in self.members(mask):
                per[k][m] += n
                per[0][m] += n
        levels = self.level_counts()
        total = sum(levels.values())
        return {k: {m: 100.0 * c / (total if k == 0 else levels[k]) if (total if k == 0 else levels[k])
                    else 0.0 for m, c in row.items()} for k, row in per.items()}

    def largest(self) -> int:
        """Maps in the largest possible hypothesis (0 with no possible merge: a lone
        map is no hypothesis)."""
        k = max((mask.bit_count() for mask, n in self.trees.items() if n), default=0)
        return k if k >= 2 else 0

    def largest_sets(self) -> list[list[str]]:
        """The map sets of the largest possible hypotheses."""
        k = self.largest()
        return [self.members(m) for m, n in sorted(self.trees.items()) if n and m.bit_count() == k]


#: Score of joining two sides, given as their masks; None when no edge links them.
JoinScorer = Callable[[int, int], "float | None"]


def enumerate_hypotheses(names: Sequence[str], join_score: JoinScorer,
                         threshold_for: Callable[[int], float], *,
                         max_joins: int = MAX_JOINS) -> HypothesisSet:
    """Count every hypothesis over ``names`` that ``join_score`` allows.

    ``join_score(m1, m2)`` scores the join of two disjoint possible sides (None: no
    possibility edge links them); the join is possible when the score reaches
    ``threshold_for(k)`` for the k maps of both sides. Memoise ``join_score`` to
    share it between thresholds.
    """
    n = len(names)
    if n > MAX_MAPS:
        raise ValueError(f"at most {MAX_MAPS} maps can be analysed, got {n}")
    hs = HypothesisSet(tuple(names))
    for i in range(n):
        hs.trees[1 << i] = 1
    splits: dict[int, list[tuple[int, int]]] = {}
    by_size = sorted(range(1, 1 << n), key=lambda m: (m.bit_count(), m))
    for mask in by_size:
        if mask.bit_count() < 2:
            continue
        if hs.joins_scored >= max_joins:
            hs.truncated = True
            break
        low = mask & -mask
        rest = mask ^ low
        count = 0
        sub = rest
        while True:  # every split {s1, s2} once: s1 holds the lowest map
            s1 = low | sub
            s2 = mask ^ s1
            if s2 and hs.trees.get(s1) and hs.trees.get(s2):
                score = join_score(s1, s2)
                hs.joins_scored += score is not None
                if score is not None and score >= threshold_for(mask.bit_count()):
                    count += hs.trees[s1] * hs.trees[s2]
                    splits.setdefault(mask, []).append((s1, s2))
            if sub == 0:
                break
            sub = (sub - 1) & rest
        if count:
            hs.trees[mask] = count
    _mark_extendable(hs, splits, (1 << n) - 1)
    return hs


def _mark_extendable(hs: HypothesisSet, splits: Mapping[int, list[tuple[int, int]]],
                     full: int) -> None:
    if not hs.trees.get(full):
        return
    hs.extendable.add(full)
    for mask in sorted(splits, key=lambda m: -m.bit_count()):
        if mask in hs.extendable:
            for s1, s2 in splits[mask]:
                hs.extendable.update((s1, s2))


def possibility_sets(names: Sequence[str], edges: Sequence[Edge]) -> list[list[str]]:
    """Connected groups of maps under the possibility edges, largest first."""
    parent = {n: n for n in names}

    def find(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for e in edges:
        parent[find(e.a)] = find(e.b)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(find(n), []).append(n)
    return sorted(groups.values(), key=lambda g: (-len(g), g))


def set_poses(members: Sequence[str], edges: Sequence[Edge]) -> dict[str, Rigid2D]:
    """Poses of ``members`` in the frame of the first, along the maximum-score
    spanning tree of the edges among them (Prim); maps it cannot reach are left out."""
    inside = set(members)
    adj: dict[str, list[tuple[float, str, Rigid2D]]] = {m: [] for m in members}
    for e in edges:
        if e.a in inside and e.b in inside:
            adj[e.a].append((e.score, e.b, e.transform))
            adj[e.b].append((e.score, e.a, e.transform.inverse()))
    poses = {members[0]: Rigid2D.identity()}
    while True:
        best = max(((s, src, dst, t) for src in poses for s, dst, t in adj[src]
                    if dst not in poses), default=None, key=lambda x: (x[0], x[2]))
        if best is None:
            return poses
        _, src, dst, t = best
        poses[dst] = poses[src] @ t


def rendered_join_scorer(names: Sequence[str], grids: Mapping[str, OccupancyGrid],
                         edges: Sequence[Edge],
                         evaluate: Callable[[OccupancyGrid, OccupancyGrid, Rigid2D], float],
                         ) -> JoinScorer:
    """The join scorer of the module's model, memoised: a pair of single maps scores
    its edge; larger sides are rendered (:func:`set_poses`) and ``S2`` is placed on
    ``S1`` through their best edge, scored by ``evaluate(render1, render2, t)``."""
    index = {n: i for i, n in enumerate(names)}
    best: dict[tuple[str, str], Edge] = {}
    for e in edges:
        key = (e.a, e.b) if index[e.a] < index[e.b] else (e.b, e.a)
        if key not in best or e.score > best[key].score:
            best[key] = e
    memo: dict[tuple[int, int], float | None] = {}
    renders: dict[int, tuple[OccupancyGrid, dict[str, Rigid2D]]] = {}

    def members(mask: int) -> list[str]:
        return [n for n in names if mask >> index[n] & 1]

    def render(mask: int) -> tuple[OccupancyGrid, dict[str, Rigid2D]]:
        if mask not in renders:
            ms = members(mask)
            poses = set_poses(ms, list(best.values()))
            renders[mask] = (render_global({m: grids[m] for m in poses}, poses), poses)
        return renders[mask]

    def score(m1: int, m2: int) -> float | None:
        key = (m1, m2)
        if key in memo:
            return memo[key]
        links = [e for (a, b), e in best.items()
                 if (m1 >> index[a] & 1 and m2 >> index[b] & 1)
                 or (m1 >> index[b] & 1 and m2 >> index[a] & 1)]
        if not links:
            memo[key] = None
            return None
        e = max(links, key=lambda e: e.score)
        if m1.bit_count() == 1 and m2.bit_count() == 1:
            memo[key] = e.score
            return e.score
        g1, p1 = render(m1)
        g2, p2 = render(m2)
        a, b, t = (e.a, e.b, e.transform) if m1 >> index[e.a] & 1 else (e.b, e.a, e.transform.inverse())
        if a not in p1 or b not in p2:
            memo[key] = None
            return None
        memo[key] = evaluate(g1, g2, p1[a] @ t @ p2[b].inverse())
        return memo[key]

    return score

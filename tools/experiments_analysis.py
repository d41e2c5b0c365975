"""The full-hypothesis-set analysis of one fleet (thesis 5.3.1-5.3.3) and its pictures.

The counting is :mod:`remmerg.global_merging.possibility`; here the local merger is
run on every pair of final maps to find the possibility edges, the fixed and the
adaptive threshold (table 5.6) are applied to the same join scores, and the result
is set beside ReMMerg's own tree.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from remmerg.global_merging.engine import Engine
from remmerg.global_merging.possibility import (
    MAX_MAPS,
    Edge,
    HypothesisSet,
    enumerate_hypotheses,
    possibility_sets,
    rendered_join_scorer,
)
from remmerg.local_merging.local_merger import LocalMerger
from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid
from remmerg.maps.render import render_global, render_roots
from remmerg.maps.transform import Rigid2D

from .judging import Judge

if TYPE_CHECKING:
    from .experiments import Config, FleetInput


def possibility_edges(finals: dict[str, OccupancyGrid], cfg: Config,
                      merger: LocalMerger) -> list[Edge]:
    """Every pair whose best local-merge candidate on the final maps reaches the
    threshold for two maps (the larger map on the left, as the engine orients)."""
    params = cfg.params()
    opts = params.merge_options()
    names = sorted(finals)
    edges = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            left, right = (b, a) if finals[b].known_count() > finals[a].known_count() else (a, b)
            best = merger.propose(finals[left], finals[right], (), opts).best
            if best is not None and best.score >= params.threshold_for(2):
                edges.append(Edge(left, right, best.transform, best.score))
    return edges


def _largest(summary: dict[str, Any]) -> int:
    """Maps in the largest hypothesis; 0 without one (a lone map is none)."""
    return summary["largest"] if summary["hypotheses"] else 0


def _table(hs: HypothesisSet) -> dict[str, Any]:
    levels = hs.level_counts()
    dead = hs.deadlocks()
    return {"levels": {str(k): v for k, v in levels.items()},
            "deadlocks": {str(k): v for k, v in dead.items()},
            "map_shares": {("total" if k == 0 else str(k)): row
                           for k, row in hs.map_shares().items()},
            "largest": hs.largest(), "largest_sets": hs.largest_sets(),
            "joins_scored": hs.joins_scored, "truncated": hs.truncated}


def analyse_fleet(fleet: str, finals: dict[str, OccupancyGrid], cfg: Config, merger: LocalMerger,
                  judge: Judge | None, engine: Engine) -> dict[str, Any]:
    """Possibility edges and sets, the hypotheses they allow with the fixed and the
    adaptive threshold, and ReMMerg's largest hypothesis beside the best allowed."""
    from dataclasses import replace

    names = sorted(finals)
    edges = possibility_edges(finals, cfg, merger)
    params = cfg.params()
    opts = params.merge_options()
    out: dict[str, Any] = {
        "fleet": fleet, "maps": names, "config": {"dmax": cfg.d_max, "threshold": cfg.threshold,
                                                  "hset": cfg.hset, "merger": cfg.merger},
        "edges": [{"a": e.a, "b": e.b, "score": e.score,
                   "right": None if judge is None else not judge.wrong(e.a, e.b, e.transform,
                                                                       gross=True)}
                  for e in edges],
        "sets": possibility_sets(names, edges),
        "remmerg_largest": _largest(engine.summary()),
    }
    if len(names) > MAX_MAPS:
        out["skipped"] = f"{len(names)} maps > {MAX_MAPS}"
        return out

    def evaluate(a: OccupancyGrid, b: OccupancyGrid, t: Rigid2D) -> float:
        return opts.evaluator(a, b).evaluate(t).score

    scorer = rendered_join_scorer(names, finals, edges, evaluate)
    fixed = params if not params.adaptive else replace(params, adaptive=False)
    adaptive = replace(params, adaptive=True)
    out["fixed"] = _table(enumerate_hypotheses(names, scorer, fixed.threshold_for))
    out["adaptive"] = _table(enumerate_hypotheses(names, scorer, adaptive.threshold_for))
    return out


# -- pictures ---------------------------------------------------------------------
def grey(grid: OccupancyGrid) -> np.ndarray:
    """map_saver colours (occupied black, free white, unknown grey), top row first."""
    s = grid.states()
    img = np.full(s.shape, 205, np.uint8)
    img[s == FREE] = 254
    img[s == OCCUPIED] = 0
    return img[::-1]


def side_by_side(left: np.ndarray, right: np.ndarray, titles: tuple[str, str],
                 max_side: int = 900) -> np.ndarray:
    """Two grey images on one canvas, equally scaled, with titles."""
    h = max(left.shape[0], right.shape[0])
    scale = min(1.0, max_side / max(h, left.shape[1] + right.shape[1], 1)) * 2
    parts = []
    for img, title in zip((left, right), titles, strict=True):
        pad = np.full((h, img.shape[1]), 205, np.uint8)
        pad[:img.shape[0]] = img
        pad = cv2.resize(pad, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        bar = np.full((28, pad.shape[1]), 255, np.uint8)
        cv2.putText(bar, title, (4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 0, 1, cv2.LINE_AA)
        parts.append(np.vstack([bar, pad]))
        parts.append(np.full((parts[-1].shape[0], 8), 255, np.uint8))
    return np.hstack(parts[:-1])


def global_vs_truth(fleet: FleetInput, finals: dict[str, OccupancyGrid], engine: Engine,
                    out: Path) -> str:
    """``out/global_FLEET.png``: ReMMerg's largest hypothesis (left) beside every
    final map placed by the truth (right), both in the frame of the root's first map
    (without truth: the largest root only). Returns the file name."""
    summary = engine.summary()
    roots = render_roots(summary, finals)
    sizes = {r: sum(1 for m in summary["maps"].values() if m["root"] == r) for r in roots}
    root = max(sorted(roots), key=lambda r: sizes[r])
    images = [grey(roots[root])]
    titles = [f"ReMMerg: {sizes[root]} of {len(finals)} maps"]
    if fleet.truth is not None:
        first = engine.tree.leftmost(root)
        order = [first, *(m for m in sorted(finals) if m != first)]  # the canvas follows the first
        poses = {m: fleet.truth[first].inverse() @ fleet.truth[m] for m in order}
        images.append(grey(render_global({m: finals[m] for m in order}, poses)))
        titles.append("truth: every map at its true pose")
    else:
        images.append(np.full((1, 1), 205, np.uint8))
        titles.append("(no truth.json)")
    name = f"global_{fleet.name}.png"
    cv2.imwrite(str(out / name), side_by_side(images[0], images[1], (titles[0], titles[1])))
    return name

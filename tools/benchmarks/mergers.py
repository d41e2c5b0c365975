"""Benchmark of the local mergers side by side: ``tools/bench mergers``.

Accuracy: fleets from every map under ``--maps`` (``tools/dataset.make_fleet``,
several seeds); every unordered pair of each fleet's final maps goes to each
merger. A pair's true overlap is the EvaLIM overlap (cells known in both maps
under the true transform) over the smaller map's known cells.

* success: on pairs with overlap >= ``--min-overlap``, the best candidate within
  2 cells and 3 degrees of the truth (the transform, i.e. at b's frame origin);
  ``on map`` is the same with the RMS displacement of b's known cells instead.
* false accept: the best candidate scores >= the threshold but is wrong (RMS
  displacement of b's known cells > 2 cells, or > 3 degrees), over all pairs,
  including those without true overlap.
* ceiling: EvaLIM hill-climbed from the *true* transform (the local optimum a
  perfect search would return near the truth). Where that optimum is itself more
  than 2 cells off, no merger judged by EvaLIM can succeed on the pair, and one
  that finds the optimum makes a false accept when it scores >= the threshold:
  the maps' own noise (pose error, rasterisation at another yaw) sets the floor.

Time: pairs of N x N cells for each ``--sizes`` N, cut from a world map resampled
so that its known area spans about N / 0.6 cells; median over ``--reps``.

Per-pair records (with each merger's stats: Hough line structure, feature counts)
go to ``--records FILE`` (JSON) for the predictor analysis in docs/bench/mergers.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from remmerg.tools.common import shared_maps

from remmerg.local_merging.local_merger import (
    MergeOptions,
    MergeResult,
    available_mergers,
    get_merger,
)
from remmerg.local_merging.refinement import refine
from remmerg.maps.grid import UNKNOWN, Lattice, OccupancyGrid, warp_grid
from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D

from ..common import cli_entry
from ..dataset import make_fleet

DEFAULT_MAPS = shared_maps()
#: (cells, degrees) steps of the hill-climb from the truth (the ceiling).
_CEILING_STEPS = ((2.0, 1.0), (1.0, 0.5), (0.5, 0.25))


@dataclass(frozen=True)
class BenchConfig:
    maps: Path
    seeds: int
    robots: int
    duration: float
    mergers: tuple[str, ...]
    sizes: tuple[int, ...]
    reps: int
    min_overlap: float
    records: Path | None
    time_map: str
    analyse: Path | None = None
    first_seed: int = 0


def _map_error(t: Rigid2D, truth: Rigid2D, b: OccupancyGrid) -> float:
    """RMS displacement (cells of b) of b's known cells between t and truth."""
    rows, cols = np.nonzero(b.states() != UNKNOWN)
    if rows.size == 0:
        return math.inf
    idx = np.linspace(0, rows.size - 1, min(rows.size, 4000)).astype(int)
    pts = b.lattice.cell_to_world(rows[idx], cols[idx])
    d = t.apply(pts) - truth.apply(pts)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))) / b.resolution)


def _known_centre(g: OccupancyGrid) -> list[float]:
    """World position of the centre of the map's known cells."""
    rows, cols = np.nonzero(g.states() != UNKNOWN)
    return [float(v) for v in g.lattice.cell_to_world(rows.mean(), cols.mean())]


def _judge(t: Rigid2D | None, truth: Rigid2D, a: OccupancyGrid, b: OccupancyGrid) -> dict[str, Any]:
    if t is None:
        return {"ok": False, "ok_map": False, "cells": None, "deg": None, "map_cells": None}
    cell = max(a.resolution, b.resolution)
    d, ang = t.distance(truth)
    deg = math.degrees(ang)
    mc = _map_error(t, truth, b)
    return {"ok": d <= 2 * cell and deg <= 3.0, "ok_map": mc <= 2.0 and deg <= 3.0,
            "cells": d / cell, "deg": deg, "map_cells": mc}


def _rule_verdict(a: OccupancyGrid, b: OccupancyGrid, result: MergeResult) -> dict[str, Any]:
    """The project's acceptance rule (``remmerg.local_merging.acceptance.judge``, default rule) on the
    result: ``{"rule_accepted", "rule_reason"}``; empty when that module is absent."""
    try:
        from remmerg.local_merging.acceptance import judge
    except ImportError:
        return {}
    if not result:
        return {"rule_accepted": False, "rule_reason": result.reason}
    v = judge(a, b, result)
    return {"rule_accepted": bool(v.accepted), "rule_reason": str(v.reason),
            "rule_rival": v.rival}


def _pairs(cfg: BenchConfig) -> list[dict[str, Any]]:
    opts = MergeOptions()
    out = []
    yamls = sorted(cfg.maps.glob("*/*.yaml"))
    for yi, y in enumerate(yamls):
        world = read_map(y)
        for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds):
            fleet = make_fleet(world, cfg.robots, seed=seed, duration=cfg.duration, stages=1)
            names = sorted(fleet.maps)
            for i, na in enumerate(names):
                for nb in names[i + 1:]:
                    a, b = fleet.maps[na], fleet.maps[nb]
                    truth = fleet.relative(na, nb)
                    ev = opts.evaluator(a, b).evaluate(truth)
                    known = min(a.known_count(), b.known_count())
                    cell = max(a.resolution, b.resolution)
                    top, top_ev = refine(opts.evaluator(a, b).evaluate, truth, cell,
                                         steps=_CEILING_STEPS, max_moves=12)
                    rec: dict[str, Any] = {
                        "map": y.parent.name, "seed": seed, "a": na, "b": nb,
                        "cells_a": a.shape, "cells_b": b.shape,
                        "overlap": ev.overlap_cells / known if known else 0.0,
                        "truth_score": ev.score, "truth": truth.as_dict(),
                        "cell": cell, "climbed_score": top_ev.score,
                        "climbed_cells": _map_error(top, truth, b),
                        "b_centre": _known_centre(b), "mergers": {}}
                    for name in cfg.mergers:
                        t0, c0 = time.perf_counter(), time.process_time()
                        r = get_merger(name).propose(a, b, (), opts)
                        dt, dc = time.perf_counter() - t0, time.process_time() - c0
                        best = r.best
                        rec["mergers"][name] = {
                            "time": dt, "cpu": dc, "score": best.score if best else None,
                            **_rule_verdict(a, b, r),
                            "by": best.merger if best else None, "reason": r.reason,
                            "stats": dict(r.stats),
                            "best": best.transform.as_dict() if best else None,
                            "top": [(c.transform.as_dict(), c.score, c.merger)
                                    for c in r.candidates[:8]],
                            **_judge(best.transform if best else None, truth, a, b)}
                    out.append(rec)
            print(f"[{yi + 1}/{len(yamls)}] {y.parent.name} seed {seed}: {len(out)} pairs so far",
                  file=sys.stderr, flush=True)
    return out


def _accuracy_table(recs: list[dict[str, Any]], cfg: BenchConfig, threshold: float) -> str:
    big = [r for r in recs if r["overlap"] >= cfg.min_overlap]
    rule = all("rule_accepted" in m for r in recs for m in r["mergers"].values())
    head = "| merger | success (transform) | success (on map) | false accepts | " \
        "gross false accepts | "
    head += "success after the rule | false accepts after the rule | " if rule else ""
    head += "mean time/pair | max | mean CPU/pair |"
    lines = [f"pairs: {len(recs)} ({len(big)} with overlap >= {cfg.min_overlap:.0%}) from "
             f"{len({r['map'] for r in recs})} maps x {cfg.seeds} seeds x {cfg.robots} robots",
             "", head, "|---" * head.count(" |") + "|"]
    for name in cfg.mergers:
        ms = [r["mergers"][name] for r in recs]
        ok = sum(r["mergers"][name]["ok"] for r in big)
        okm = sum(r["mergers"][name]["ok_map"] for r in big)
        fa = sum(1 for m in ms if m["score"] is not None and m["score"] >= threshold
                 and not m["ok_map"])
        gross = sum(1 for m in ms if _gross(m, threshold))
        row = f"| {name} | {_frac(ok, len(big))} | {_frac(okm, len(big))} | " \
            f"{_frac(fa, len(recs))} | {_frac(gross, len(recs))} | "
        if rule:
            ok_r = sum(r["mergers"][name]["ok_map"] and r["mergers"][name]["rule_accepted"]
                       for r in big)
            fa_r = sum(1 for m in ms if m["rule_accepted"] and not m["ok_map"])
            row += f"{_frac(ok_r, len(big))} | {_frac(fa_r, len(recs))} | "
        times = [m["time"] for m in ms]
        cpu = statistics.mean(m.get("cpu", m["time"]) for m in ms)
        lines.append(row + f"{1000 * statistics.mean(times):.0f} ms | "
                     f"{1000 * max(times):.0f} ms | {1000 * cpu:.0f} ms |")
    lines += _ratio_lines(recs, cfg.mergers)
    return "\n".join(lines)


def _miss_table(recs: list[dict[str, Any]], cfg: BenchConfig, threshold: float) -> str:
    """Why each merger misses pairs with overlap >= min_overlap: no candidate, wrong
    yaw (> 3 degrees), or right yaw but b's cells > 2 cells RMS off; and how many
    of its misses have a truth that itself scores below the threshold (drift)."""
    big = [r for r in recs if r["overlap"] >= cfg.min_overlap]
    singles = [n for n in cfg.mergers if n != "auto"]
    oracle = sum(any(r["mergers"][n]["ok_map"] for n in singles) for r in big)
    lines = [f"oracle (some single merger right on the map): {_frac(oracle, len(big))}", "",
             "| merger | misses | no candidate | wrong yaw | right yaw, shifted | "
             "truth < threshold | 2-5 cells off | a single merger was right |",
             "|---|---|---|---|---|---|---|---|"]
    for name in cfg.mergers:
        miss = [r for r in big if not r["mergers"][name]["ok_map"]]
        none = sum(r["mergers"][name]["score"] is None for r in miss)
        yaw = sum(1 for r in miss if r["mergers"][name]["deg"] is not None
                  and r["mergers"][name]["deg"] > 3.0)
        near = sum(1 for r in miss if r["mergers"][name]["map_cells"] is not None
                   and r["mergers"][name]["map_cells"] <= 5.0 and r["mergers"][name]["deg"] <= 3.0)
        drift = sum(r["truth_score"] < threshold for r in miss)
        other = sum(any(r["mergers"][n]["ok_map"] for n in singles) for r in miss)
        lines.append(f"| {name} | {len(miss)} | {none} | {yaw} | {len(miss) - none - yaw} | "
                     f"{drift} | {near} | {other} |")
    return "\n".join(lines)


def _ceiling_lines(recs: list[dict[str, Any]], cfg: BenchConfig, threshold: float) -> str:
    """What EvaLIM itself allows: its optimum nearest the truth, on the map."""
    if not all("climbed_cells" in r for r in recs):
        return ""
    big = [r for r in recs if r["overlap"] >= cfg.min_overlap]
    near = sum(r["climbed_cells"] <= 2.0 for r in big)
    forced = sum(1 for r in recs if r["overlap"] > 0 and r["climbed_cells"] > 2.0
                 and r["climbed_score"] >= threshold)
    return (f"ceiling: EvaLIM's optimum nearest the truth is within 2 cells on "
            f"{_frac(near, len(big))} of the pairs with overlap >= {cfg.min_overlap:.0%}; "
            f"it scores >= {threshold:.2f} yet lies > 2 cells off on {_frac(forced, len(recs))} "
            f"of all pairs (false accepts for a merger that finds EvaLIM's optimum)")


def _ratio_lines(recs: list[dict[str, Any]], names: tuple[str, ...]) -> list[str]:
    """auto's mean time over the fastest single merger's, wall-clock and CPU."""
    singles = [n for n in names if n != "auto"]
    if "auto" not in names or not singles:
        return []
    out = [""]
    for key in ("time", "cpu"):
        means = {n: statistics.mean(r["mergers"][n].get(key, r["mergers"][n]["time"])
                                    for r in recs) for n in names}
        fastest = min(singles, key=lambda n: means[n])
        out.append(f"auto / fastest single merger ({fastest}), mean {'wall-clock' if key == 'time' else 'CPU'} "
                   f"time per pair: {means['auto'] / means[fastest]:.2f}x")
    return out


def _frac(k: int, n: int) -> str:
    return f"{k}/{n} = {_pct(k, n)}"


def _gross(m: dict[str, Any], threshold: float) -> bool:
    """Accepted and far off: > 5 cells RMS on b's map or > 5 degrees."""
    return m["score"] is not None and m["score"] >= threshold and \
        (m["map_cells"] is None or m["map_cells"] > 5.0 or m["deg"] > 5.0)


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.1f}%" if n else "-"


def _timing_world(path: Path, n: int) -> OccupancyGrid:
    """The map resampled (nearest) so that its known area spans about n / 0.6 cells."""
    g = read_map(path)
    bb = g.known_bbox()
    assert bb is not None
    k = (n / 0.6) / max(bb[2], bb[3])
    st = g.states()[bb[0]:bb[0] + bb[2], bb[1]:bb[1] + bb[3]]
    st = cv2.resize(st.view(np.uint8), None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST).view(np.int8)
    return OccupancyGrid.from_states(st, g.resolution / k)


def _timing_pair(world: OccupancyGrid, n: int) -> tuple[OccupancyGrid, OccupancyGrid]:
    res = world.resolution
    h, w = world.shape
    centre = np.array([w / 2, h / 2]) * res
    x0, y0 = centre - n * res / 2
    pa = Rigid2D(float(x0), float(y0), 0.0)
    a = warp_grid(world, pa.inverse(), Lattice((n, n), res))
    yaw = math.radians(47.0)
    shift = np.array([0.3, 0.2]) * n * res
    c = centre + shift - Rigid2D(0, 0, yaw).apply(np.array([n, n]) * res / 2)
    pb = Rigid2D(float(c[0]), float(c[1]), yaw)
    return a, warp_grid(world, pb.inverse(), Lattice((n, n), res))


def _timing_table(cfg: BenchConfig) -> str:
    opts = MergeOptions()
    lines = ["| merger | " + " | ".join(f"{n}^2" for n in cfg.sizes) + " |",
             "|---|" + "---|" * len(cfg.sizes)]
    cols: dict[str, list[str]] = {m: [] for m in cfg.mergers}
    path = next(iter(sorted(cfg.maps.glob(f"{cfg.time_map}/*.yaml"))))
    for n in cfg.sizes:
        a, b = _timing_pair(_timing_world(path, n), n)
        for name in cfg.mergers:
            ts, cs = [], []
            for _ in range(cfg.reps):
                t0, c0 = time.perf_counter(), time.process_time()
                get_merger(name).propose(a, b, (), opts)
                ts.append(time.perf_counter() - t0)
                cs.append(time.process_time() - c0)
            cols[name].append(f"{1000 * statistics.median(ts):.0f} ms "
                              f"({1000 * statistics.median(cs):.0f} ms CPU)")
        print(f"timing {n}^2 done", file=sys.stderr, flush=True)
    for name in cfg.mergers:
        lines.append(f"| {name} | " + " | ".join(cols[name]) + " |")
    return "\n".join(lines)


def _agree(r: dict[str, Any], m1: dict[str, Any], m2: dict[str, Any]) -> bool:
    """Two mergers' best transforms place b's known centre within 3 cells and 2 degrees."""
    if not m1.get("best") or not m2.get("best") or "b_centre" not in r:
        return False
    t1, t2 = (Rigid2D(**m["best"]) for m in (m1, m2))
    c = np.array(r["b_centre"])
    moved = float(np.hypot(*(t1.apply(c) - t2.apply(c))))
    return moved <= 3 * r["cell"] and t1.distance(t2)[1] <= math.radians(2.0)


def _simulate(recs: list[dict[str, Any]], order: tuple[str, ...], threshold: float,
              stop: bool, trust: dict[str, tuple[str, float]] | None = None,
              agree: bool = False) -> list[dict[str, Any]]:
    """What auto would do with ``order`` on each recorded pair (every merger is
    deterministic, so its recorded result is what auto would get from it)."""
    out = []
    for r in recs:
        ran: list[dict[str, Any]] = []
        best = None
        for name in order:
            m = r["mergers"][name]
            if m["score"] is not None and (best is None or m["score"] > best["score"]):
                best = m
            key, val = (trust or {}).get(name, ("", math.inf))
            if agree and any(_agree(r, m, o) for o in ran):
                best = max([m] + [o for o in ran if _agree(r, m, o)], key=lambda x: x["score"])
                ran.append(m)
                break
            ran.append(m)
            if stop and m["score"] is not None and (m["score"] >= threshold
                                                    or m["stats"].get(key, -math.inf) >= val):
                break
        out.append({"overlap": r["overlap"], "time": sum(m["time"] for m in ran),
                    "best": best or {"score": None, "ok": False, "ok_map": False}})
    return out


def _policy_row(label: str, sims: list[dict[str, Any]], cfg: BenchConfig, threshold: float) -> str:
    big = [s for s in sims if s["overlap"] >= cfg.min_overlap]
    ok = sum(s["best"]["ok"] for s in big)
    okm = sum(s["best"]["ok_map"] for s in big)
    fa = sum(1 for s in sims if s["best"]["score"] is not None and s["best"]["score"] >= threshold
             and not s["best"]["ok_map"])
    gross = sum(1 for s in sims if "map_cells" in s["best"] and _gross(s["best"], threshold))
    t = statistics.mean(s["time"] for s in sims)
    return (f"| {label} | {_pct(ok, len(big))} | {_pct(okm, len(big))} | {_pct(fa, len(sims))} | "
            f"{_pct(gross, len(sims))} | {1000 * t:.0f} ms |")


def analyse(recs: list[dict[str, Any]], cfg: BenchConfig, threshold: float) -> str:
    """auto's possible policies replayed on the records (order, early stop or pool all)."""
    singles = [n for n in recs[0]["mergers"] if n != "auto"]
    lines = ["| policy | success (transform) | success (on map) | false accepts | gross | "
             "mean time |", "|---|---|---|---|---|---|"]
    orders: list[tuple[str, ...]] = [(n,) for n in singles]
    orders += list(itertools.permutations(singles))
    for order in orders:
        lines.append(_policy_row(" > ".join(order) + (" (stop)" if len(order) > 1 else ""),
                                 _simulate(recs, order, threshold, True), cfg, threshold))
    lines.append(_policy_row("all pooled", _simulate(recs, tuple(singles), threshold, False),
                             cfg, threshold))
    trust = {"features": ("inliers", 20.0)}
    for order in list(itertools.permutations(singles)) + list(itertools.permutations(singles, 2)):
        if "features" not in order:
            continue
        label = " > ".join(order)
        lines.append(_policy_row(label + " (stop, trust inliers >= 20)",
                                 _simulate(recs, order, threshold, True, trust), cfg, threshold))
        lines.append(_policy_row(label + " (stop, trust, stop on agreement)",
                                 _simulate(recs, order, threshold, True, trust, True), cfg,
                                 threshold))
    return "\n".join(lines)


def run(cfg: BenchConfig) -> int:
    threshold = MergeOptions().threshold
    if cfg.analyse is not None:
        recs = json.loads(cfg.analyse.read_text())
        print(_accuracy_table(recs, cfg, threshold))
        print()
        print(_miss_table(recs, cfg, threshold))
        print()
        print(_ceiling_lines(recs, cfg, threshold))
        print()
        print(analyse(recs, cfg, threshold))
        return 0
    if cfg.seeds > 0:
        recs = _pairs(cfg)
        print(_accuracy_table(recs, cfg, threshold))
        print()
        print(_miss_table(recs, cfg, threshold))
        print()
        print(_ceiling_lines(recs, cfg, threshold))
        if cfg.records is not None:
            cfg.records.write_text(json.dumps(recs, default=str))
        if len(recs[0]["mergers"]) > 1:
            print()
            print(analyse(recs, cfg, threshold))
    if cfg.sizes:
        print()
        print(f"time per pair (median of {cfg.reps}, map {cfg.time_map} resampled):")
        print(_timing_table(cfg))
    return 0


@cli_entry("bench mergers")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench mergers", description=__doc__.split("\n")[0])
    p.add_argument("--maps", type=Path, default=DEFAULT_MAPS, help="folder of MAP/MAP.yaml")
    p.add_argument("--seeds", type=int, default=3, help="fleets per map (0: timing only)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="seed of the first fleet (dev seeds 0, 1, 2; e.g. 100 for held-out fleets)")
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--duration", type=float, default=300.0, help="simulated seconds per fleet")
    p.add_argument("--mergers", default=None,
                   help="comma-separated; default every registered merger, auto last")
    p.add_argument("--sizes", default="250,1000,2000", help="timing sizes (empty: none)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--min-overlap", type=float, default=0.3)
    p.add_argument("--time-map", default="willow_garage", help="map folder for the timing pairs")
    p.add_argument("--records", type=Path, default=None, help="write per-pair JSON records here")
    p.add_argument("--analyse", type=Path, default=None,
                   help="only replay auto policies on records written by --records")
    args = p.parse_args(argv)
    if args.analyse is not None:
        recs = json.loads(args.analyse.read_text())
        args.mergers = ",".join(recs[0]["mergers"])
        args.seeds = len({r["seed"] for r in recs})
        args.first_seed = min(r["seed"] for r in recs)
    names = args.mergers.split(",") if args.mergers else \
        [n for n in available_mergers() if n != "auto"] + ["auto"]
    cfg = BenchConfig(args.maps, args.seeds, args.robots, args.duration, tuple(names),
                      tuple(int(s) for s in args.sizes.split(",") if s), args.reps,
                      args.min_overlap, args.records, args.time_map, args.analyse,
                      args.first_seed)
    return run(cfg)

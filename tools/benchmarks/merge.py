"""Benchmark of the ReMMerg engine: ``tools/bench merge [--json] [...]``.

Part 1, quality (thesis 5.2-5.3): fleets of simulated robots (3-7 by default; one
3.5 m sensor; with ``--mixed`` three kinds of robot in turn; with ``--lidar``
every robot an 8 m lidar) mapping each world
of a map set of ../shared/maps (``--set``: ``dev`` to tune on, ``heldout`` to report
on, ``old`` = sessions 1-3's seven maps; ``tools.dataset.make_fleet``, cached on
disk), merged by the engine from their final maps (one feed, ``--steps``
iterations) and from their staged maps (5 growing stages, ``--steps`` iterations
after each), ``--modes``. Per fleet: the largest hypothesis, the connectivity
ceilings (largest groups joined through pairs whose true placement overlaps >= 20 %
/ >= 10 % of the smaller map), gross-wrong and near-miss hypotheses of the final
tree, every merge ever accepted and how many were later deleted, loop-closed
accepts, and the right candidates the rule refused, by reason. With ``--decidable``
also the *decidable ceiling* (:func:`decidable_ceiling`): the largest group through
pairs whose truth the rule would accept had the search found it, and why the other
pairs sharing >= 20 % are refused (evidence no rule on the pair can use). With
``--fleet-decidable`` the *fleet-decidable ceiling* (:mod:`.ceilings`): the largest
group an engine that only ever made right merges could build with the rule, judging
whole groups rendered at their true poses as well as pairs of their maps.

A hypothesis <A, B, T> is incorrect when, at the centroid of B's known cells, T
and the true transform (from the dataset's truth) differ by more than
``--tol-cells`` cells, or their yaws by more than ``--tol-deg`` degrees; "gross"
counts those off by more than 20 cells or 10 degrees (wrong merges, as opposed to
a few cells of the robots' own odometry drift). "Largest right" counts only the
maps placed right relative to each other (joined through hypotheses that are not
gross-wrong): a wrong merge adds to "largest", never to it.

Part 2, speed: one engine iteration for 16 robots with maps of 1000 x 1000 cells
(windows of the largest world in random frames): a full tree re-evaluated after
every map changed, an iteration with nothing changed, and one local merge, in CPU
seconds of the process (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from remmerg.tools.common import shared_maps
from remmerg.tools.judging import Judge, centroid, error, largest_connected

from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.global_merging.tree import Hypothesis
from remmerg.local_merging.local_merger import available_mergers
from remmerg.maps.grid import Lattice, OccupancyGrid, warp_array
from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D

from .ceilings import ceilings, decidable_ceiling, fleet_decidable_ceiling

MAPS = shared_maps()
WORLDS = ["freiburg_079", "freiburg_101", "hbrs_athome_lab", "intel_lab", "rplidar_office",
          "sim_nav2_warehouse", "willow_garage"]
#: The split of ../shared/maps used since session 4: rules are tuned on ``dev``
#: (seeds 1-2) and reported on ``heldout`` (maps never tuned on, seeds 101-102).
#: The first seven maps (``old``) were tuned on by sessions 1-3 at seeds 1-2.
MAP_SETS = {
    "old": WORLDS,
    "dev": ["freiburg_079", "intel_lab", "rplidar_office", "sim_nav2_warehouse",
            "waterloo_e7_floor5", "sim_aws_bookstore"],
    "heldout": ["freiburg_101", "hbrs_athome_lab", "willow_garage", "waterloo_e7_floor3",
                "utexas_gdc_floor3", "roomba_home", "sim_aws_small_house"],
}
MAP_SETS["all"] = MAP_SETS["dev"] + MAP_SETS["heldout"]


@dataclass
class FleetResult:
    world: str
    robots: int
    seed: int
    largest: int = 0
    largest_right: int = 0
    final_hyps: int = 0
    incorrect: int = 0
    gross: int = 0
    accepted: int = 0
    deleted: int = 0
    wrong_accepted: int = 0
    wrong_deleted: int = 0
    proposals_rejected: int = 0
    seconds: float = 0.0
    worst_err_cells: float = 0.0
    oracle: int = 0
    mode: str = "staged"
    near: int = 0
    by_loop: int = 0
    ceil20: int = 0
    ceil10: int = 0
    #: :func:`decidable_ceiling` (-1: not measured) and why the other pairs sharing
    #: >= 20 % are not decidable.
    decidable: int = -1
    undecidable: dict[str, int] = field(default_factory=dict)
    #: :func:`fleet_decidable_ceiling` (-1: not measured) and why the groups it
    #: leaves apart are not joined.
    fleet_decidable: int = -1
    fleet_undecidable: dict[str, int] = field(default_factory=dict)
    refused_right: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def largest_pct(self) -> float:
        return 100.0 * self.largest / self.robots

    @property
    def largest_right_pct(self) -> float:
        return 100.0 * self.largest_right / self.robots

    @property
    def rejected_pct(self) -> float:
        return 100.0 * self.deleted / self.accepted if self.accepted else 0.0

    @property
    def incorrect_pct(self) -> float:
        return 100.0 * self.incorrect / self.final_hyps if self.final_hyps else 0.0



def oracle_largest(fleet: Any, params: EngineParams) -> int:
    """Largest set of maps connected by pairs whose *true* transform scores at or
    above the threshold on the final maps: what pairwise merging could reach."""
    names = sorted(fleet.maps)
    opts = params.merge_options()
    links = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
             if opts.evaluator(fleet.maps[a], fleet.maps[b]).evaluate(
                 fleet.truth[a].inverse() @ fleet.truth[b]).score >= params.threshold]
    return largest_connected(names, links)


FLEET_CACHE = Path("/tmp/remmerg-bench-fleets")


def fleet_for(world: str, robots: int, seed: int, duration: float, stages: int,
              kind: str = "short", resolution: float | None = None) -> Any:
    """The dataset fleet of ``world`` (cached on disk: simulating one takes seconds);
    ``kind``: ``short`` (every robot the dataset's 3.5 m sensor), ``mixed`` (robots of
    ``tools.dataset.MIXED_PROFILES`` in turn) or ``lidar`` (every robot the mixed
    fleets' 8 m lidar, ``LIDAR_PROFILE``); ``resolution``: the robots' maps at this
    resolution (None: the world's)."""
    import pickle

    from remmerg.tools.dataset import LIDAR_PROFILE, MIXED_PROFILES, make_fleet

    profiles = {"short": None, "mixed": MIXED_PROFILES, "lidar": (LIDAR_PROFILE,)}[kind]
    tag = ("" if kind == "short" else f"_{kind}") + (f"_res{resolution:g}" if resolution else "")
    # Pickles name their classes' modules: one cache per package layout.
    layout = OccupancyGrid.__module__.replace(".", "-")
    path = FLEET_CACHE / layout / f"{world}_r{robots}_s{seed}_d{duration:.0f}_st{stages}{tag}.pkl"
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        with path.open("rb") as f:
            return pickle.load(f)
    grid = read_map(next((MAPS / world).glob("*.yaml")), require_known=True)
    fleet = make_fleet(grid, robots, seed=seed, duration=duration, stages=stages,
                       resolution=resolution, profiles=profiles)
    fleet.world = None  # the world is re-read when needed; keep the cache small
    tmp = path.with_suffix(".tmp")
    with tmp.open("wb") as f:
        pickle.dump(fleet, f)
    tmp.replace(path)
    return fleet


def engine_params(args: argparse.Namespace, seed: int) -> EngineParams:
    return EngineParams(merger=args.merger, adaptive=args.adaptive, seed=seed,
                        component_merging=args.component_merging,
                        keep_margin=args.keep_margin, ambiguity=args.ambiguity,
                        accept_overlap=args.accept_overlap, probe_rivals=not args.no_probe,
                        rival_mergers=tuple(args.rival_mergers), probe_fits=args.probe_fits,
                        recheck_guard=args.recheck_guard, margin_overlap=args.margin_overlap,
                        min_constraint=args.min_constraint,
                        rival_overlap=args.rival_overlap,
                        recheck_refine=not args.no_retune, **dict(args.param or []))


def run_fleet(world: str, robots: int, seed: int, args: argparse.Namespace,
              final: bool = False) -> FleetResult:
    """One fleet merged by the engine: its staged maps (``final`` False) or only its
    final maps, fed once (as ``remmerg merge final/*.yaml``)."""
    fleet = fleet_for(world, robots, seed, args.duration, args.stages, args.kind, args.resolution)
    judge = Judge(fleet, args.tol_cells, args.tol_deg)
    params = engine_params(args, seed)
    eng = Engine(params)
    res = FleetResult(world, robots, seed, mode="final" if final else "staged")
    wrong_ids: set[str] = set()
    t0 = time.perf_counter()
    stages = [len(s) - 1 for s in fleet.stages.values()][:1] if final else range(args.stages)
    for k in stages:
        for name, st in fleet.stages.items():
            eng.update_map(name, st[min(k, len(st) - 1)], k)
        for _ in range(args.steps):
            for ev in eng.iterate():
                if ev.kind == "accept":
                    res.accepted += 1
                    res.by_loop += ev.merger == "cycle"
                    lm, rm = eng.tree.leftmost(ev.left), eng.tree.leftmost(ev.right)
                    if judge.wrong(lm, rm, ev.transform, gross=True):
                        res.wrong_accepted += 1
                        wrong_ids.add(ev.hypothesis)
                elif ev.kind == "delete":
                    res.deleted += 1
                    res.wrong_deleted += ev.hypothesis in wrong_ids
                elif ev.kind == "reject":
                    res.proposals_rejected += 1
                elif ev.kind == "fail" and ev.transform is not None and ev.reason:
                    lm, rm = eng.tree.leftmost(ev.left), eng.tree.leftmost(ev.right)
                    if not judge.wrong(lm, rm, ev.transform):
                        why = ev.reason.split(":")[0].split(" ")[0]
                        res.refused_right[why] = res.refused_right.get(why, 0) + 1
    res.seconds = time.perf_counter() - t0
    res.ceil20, res.ceil10 = ceilings(fleet, params)
    if args.decidable and (final or "final" not in args.modes.split(",")):
        res.decidable, res.undecidable = decidable_ceiling(fleet, params)
    if args.fleet_decidable and (final or "final" not in args.modes.split(",")):
        res.fleet_decidable, res.fleet_undecidable = fleet_decidable_ceiling(fleet, params)
    summary = eng.summary()
    res.largest = summary["largest"]
    res.final_hyps = len(summary["hypotheses"])
    links = []
    for h in summary["hypotheses"]:
        lm, rm = eng.tree.leftmost(h["left"]), eng.tree.leftmost(h["right"])
        t = Rigid2D(h["x"], h["y"], h["yaw"])
        res.incorrect += judge.wrong(lm, rm, t)
        gross = judge.wrong(lm, rm, t, gross=True)
        d_c, d_a = judge.error(lm, rm, t)
        res.gross += gross
        res.near += (not gross) and d_c > 3.0
        if not gross:
            links.append((lm, rm))
        res.worst_err_cells = max(res.worst_err_cells, d_c)
    res.largest_right = largest_connected(sorted(fleet.maps), links)
    return res


def fleet_specs(args: argparse.Namespace) -> list[tuple[str, int, int]]:
    worlds = args.worlds or MAP_SETS[args.set]
    out = []
    for i, world in enumerate(worlds):
        for seed in range(args.seeds):
            robots = args.min_robots + (i + seed) % (args.max_robots - args.min_robots + 1)
            out.append((world, robots, seed + args.first_seed))
    return out


def _run_one(job: tuple[str, int, int, argparse.Namespace, bool]) -> FleetResult:
    world, robots, seed, args, final = job
    return run_fleet(world, robots, seed, args, final)


def quality(args: argparse.Namespace) -> list[FleetResult]:
    from concurrent.futures import ProcessPoolExecutor

    modes = [m == "final" for m in args.modes.split(",")]
    jobs = [(w, r, s, args, f) for f in modes for w, r, s in fleet_specs(args)]
    # Simulate (and cache) the fleets first, one process each.
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(fleet_for, *zip(*[(w, r, s, args.duration, args.stages, args.kind, args.resolution)
                                         for w, r, s in fleet_specs(args)], strict=True)))
        out = []
        for r in pool.map(_run_one, jobs):
            out.append(r)
            print(f"  {r.mode:6s} {r.world:20s} robots {r.robots} seed {r.seed}: largest "
                  f"{r.largest}/{r.robots} (ceilings {r.ceil20}/{r.ceil10}"
                  f"{f', decidable {r.decidable} {r.undecidable}' if r.decidable >= 0 else ''}"
                  f"{f', fleet-decidable {r.fleet_decidable} {r.fleet_undecidable}' if r.fleet_decidable >= 0 else ''}"
                  f"), gross {r.gross}, "
                  f"near {r.near}, loop-closed {r.by_loop}, refused right {r.refused_right}, {r.seconds:.1f} s",
                  file=sys.stderr, flush=True)
    # The decidable ceiling is of the final maps: measured once per fleet.
    for size, why in (("decidable", "undecidable"), ("fleet_decidable", "fleet_undecidable")):
        measured = {(r.world, r.seed): r for r in out if getattr(r, size) >= 0}
        for r in out:
            if getattr(r, size) < 0 and (m := measured.get((r.world, r.seed))):
                setattr(r, size, getattr(m, size))
                setattr(r, why, getattr(m, why))
    return out


# -- speed ------------------------------------------------------------------------
def window_maps(n: int, size: int, seed: int) -> tuple[dict[str, OccupancyGrid], dict[str, Rigid2D]]:
    """``n`` maps of ``size`` x ``size`` cells: windows of willow_garage, each in a
    random frame (p_world = truth p_map)."""
    world = read_map(MAPS / "willow_garage" / "willow_garage.yaml")
    rng = np.random.default_rng(seed)
    res = world.resolution
    maps, truth = {}, {}
    h, w = world.shape
    for i in range(n):
        frame = Rigid2D(*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi))
        cx, cy = world.lattice.cell_to_world(rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w)
        centre = frame.inverse().apply(np.array([cx, cy]))
        lat = Lattice((size, size), res, Rigid2D(centre[0] - size * res / 2,
                                                 centre[1] - size * res / 2, 0.0))
        lo = warp_array(world.logodds, world.lattice, lat, frame.inverse(), fill=0.0)
        name = f"r{i:02d}"
        maps[name] = OccupancyGrid(lo, res, lat.origin)
        truth[name] = frame
    return maps, truth


def balanced_tree(eng: Engine, truth: dict[str, Rigid2D]) -> None:
    """The true hypothesis tree over every map, pairing neighbours level by level."""
    items = list(truth)
    while len(items) > 1:
        nxt = []
        for a, b in zip(items[::2], items[1::2], strict=False):
            la, lb = eng.tree.leftmost(a), eng.tree.leftmost(b)
            t = truth[la].inverse() @ truth[lb]
            h = Hypothesis.make(a, b, t, 1.0, eng.params.threshold, cell=0.05,
                                versions=eng._versions_of(a, b))
            eng.tree.add(h)
            nxt.append(h.id)
        if len(items) % 2:
            nxt.append(items[-1])
        items = nxt


def _timed_iterate(eng: Engine, maps: dict[str, OccupancyGrid] | None = None,
                   scale: float = 1.0, version: int = 0) -> tuple[float, list[Any]]:
    """Seconds of one ``eng.iterate()`` and its events, after feeding ``maps``
    (log-odds times ``scale``, as version ``version``) when given."""
    for name, g in (maps or {}).items():
        eng.update_map(name, g if scale == 1.0 else g.with_logodds(g.logodds * scale), version)
    # CPU seconds of this process (all its threads): on a shared machine the
    # wall clock carries other jobs' time.
    t0 = time.process_time()
    events = eng.iterate()
    return time.process_time() - t0, events


def speed(args: argparse.Namespace) -> dict[str, float]:
    maps, truth = window_maps(16, 1000, seed=7)
    eng = Engine(EngineParams(merger=args.merger))
    for name, g in maps.items():
        eng.update_map(name, g, 0)
    balanced_tree(eng, truth)
    eng.iterate()  # takes the maps in; every hypothesis holds
    t_reeval, events = _timed_iterate(eng, maps, 1.01, 1)
    kept = sum(e.kind == "evaluate" for e in events)
    t_idle, _ = _timed_iterate(eng)
    # The same, with every hypothesis due for re-judging (as if its maps had grown
    # by recheck_guard): a fresh local merge and the probes for each.
    eng._judged = dict.fromkeys(eng.tree.hypotheses, 1)
    t_rejudge, events = _timed_iterate(eng, maps, 1.02, 2)
    dropped = sum(e.kind == "delete" for e in events)
    fresh = Engine(EngineParams(merger=args.merger))
    t_first, events = _timed_iterate(fresh, maps)
    attempts = sum(e.kind == "propose" for e in events)
    accepted = sum(e.kind == "accept" for e in events)
    return {"reevaluate_15_s": t_reeval, "kept": kept, "idle_s": t_idle,
            "rejudge_15_s": t_rejudge, "rejudge_dropped": dropped,
            "first_iteration_s": t_first, "attempts": attempts, "accepted": accepted,
            "local_merge_s": fresh.t_lok or 0.0}


#: Acceptance rules compared by ``--pair-fleets``.
RULES = {"thesis (no guards)": {"ambiguity": 0.0, "accept_overlap": 0.0},
         "round 1 guards": {"probe_rivals": False, "rival_mergers": (), "recheck_refine": False},
         "defaults": {}}


def pair_acceptance(cache: Path, seeds: list[str], merger: str) -> dict[str, dict[str, int]]:
    """Every pair of every cached ``tools/bench pair`` fleet (``*_sSEED_r4_d300``) as
    a 2-map engine, one iteration, per acceptance rule: accepted merges within 2
    cells / 3 degrees of the truth (right) and beyond (false; gross beyond 5)."""
    from remmerg.tools.dataset import load_fleet

    out = {k: {"pairs": 0, "right": 0, "false": 0, "gross": 0} for k in RULES}
    for d in sorted(cache.glob("*_r4_d300")):
        if d.name.rsplit("_s", 1)[1].split("_")[0] not in seeds:
            continue
        fleet = load_fleet(d)
        names = sorted(fleet.maps)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                truth = fleet.truth[a].inverse() @ fleet.truth[b]
                for rule, kw in RULES.items():
                    eng = Engine(EngineParams(merger=merger, **kw))  # type: ignore[arg-type]
                    eng.update_map(a, fleet.maps[a], 0)
                    eng.update_map(b, fleet.maps[b], 0)
                    out[rule]["pairs"] += 1
                    for e in eng.iterate():
                        if e.kind != "accept":
                            continue
                        t = e.transform if e.left == a else e.transform.inverse()
                        d_c, d_a = error(t, truth, centroid(fleet.maps[b]), fleet.maps[b].resolution)
                        bad = d_c > 2 or d_a > 3
                        out[rule]["false" if bad else "right"] += 1
                        out[rule]["gross"] += bad and (d_c > 5 or d_a > 5)
    return out


def pair_rule(args: argparse.Namespace) -> dict[str, int]:
    """Every pair of every fleet's final maps, the merger's best judged by the rule
    (as ``remmerg pair``'s ``accepted``), pairs without overlap included. Right =
    within ``--tol-cells`` / ``--tol-deg`` of the truth; gross = > 20 cells / 10 deg."""
    from remmerg.local_merging.acceptance import judge
    from remmerg.local_merging.local_merger import get_merger

    out = dict(pairs=0, accepted=0, shared=0, right_shared=0, right_accepted=0, false=0, gross=0)
    for world, robots, seed in fleet_specs(args):
        fleet = fleet_for(world, robots, seed, args.duration, args.stages, args.kind, args.resolution)
        params = engine_params(args, seed)
        opts, rule = params.merge_options(), params.accept_rule(params.threshold)
        judge_t = Judge(fleet, args.tol_cells, args.tol_deg)
        maps = {name: st[-1] for name, st in fleet.stages.items()}
        names = sorted(maps)
        merger = get_merger(params.merger)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                ga, gb = maps[a], maps[b]
                truth = fleet.truth[a].inverse() @ fleet.truth[b]
                r = opts.evaluator(ga, gb).evaluate(truth)
                shared = r.overlap_cells / max(1, min(ga.known_count(), gb.known_count())) >= 0.2
                res = merger.propose(ga, gb, (), opts)
                verdict = judge(ga, gb, res, rule, options=opts)
                best = res.candidates[0].transform if res.candidates else None
                right = best is not None and not judge_t.wrong(a, b, best)
                out["pairs"] += 1
                out["shared"] += shared
                out["right_shared"] += shared and right
                out["right_accepted"] += shared and right and verdict.accepted
                if verdict.accepted:
                    out["accepted"] += 1
                    if not right and best is not None:
                        out["false"] += 1
                        out["gross"] += judge_t.wrong(a, b, best, gross=True)
                        d_c, d_a = judge_t.error(a, b, best)
                        print(f"  false accept {world} seed {seed} {a} + {b}: {d_c:.1f} cells, "
                              f"{d_a:.1f} deg; {verdict.reason}", file=sys.stderr, flush=True)
    return out


def print_quality(rows: list[FleetResult]) -> None:
    dec = any(r.decidable >= 0 for r in rows)
    fdec = any(r.fleet_decidable >= 0 for r in rows)
    print("| mode | world | seed | robots | largest | largest right | ceiling 20 % / 10 % "
          + ("| decidable (not: why) " if dec else "")
          + ("| fleet-decidable (not: why) " if fdec else "")
          + "| gross (>20 cells/10 deg) | near (3-20 cells) | accepted ever | deleted "
          "| wrong accepted / deleted | right candidates refused | time s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if dec else "")
          + ("---|" if fdec else ""))
    for r in rows:
        refused = ", ".join(f"{k} {v}" for k, v in sorted(r.refused_right.items())) or "-"
        why = ", ".join(f"{k} {v}" for k, v in sorted(r.undecidable.items()))
        fwhy = ", ".join(f"{k} {v}" for k, v in sorted(r.fleet_undecidable.items()))
        print(f"| {r.mode} | {r.world} | {r.seed} | {r.robots} | {r.largest} ({r.largest_pct:.0f} %) "
              f"| {r.largest_right} | {r.ceil20} / {r.ceil10} "
              + (f"| {r.decidable}{f' ({why})' if why else ''} " if dec else "")
              + (f"| {r.fleet_decidable}{f' ({fwhy})' if fwhy else ''} " if fdec else "") +
              f"| {r.gross} | {r.near} | {r.accepted} | {r.deleted} "
              f"| {r.wrong_accepted} / {r.wrong_deleted} | {refused} | {r.seconds:.1f} |")
    for mode in sorted({r.mode for r in rows}):
        sel = [r for r in rows if r.mode == mode]
        n = len(sel)

        def pct(f: Any, sel: list[FleetResult] = sel) -> float:
            return sum(100.0 * f(r) / r.robots for r in sel) / len(sel)
        print(f"| **{mode}, mean of {n}** | | | {sum(r.robots for r in sel) / n:.1f} "
              f"| **{pct(lambda r: r.largest):.1f} %** | {pct(lambda r: r.largest_right):.1f} % "
              f"| {pct(lambda r: r.ceil20):.1f} % / {pct(lambda r: r.ceil10):.1f} % "
              + (f"| {pct(lambda r: r.decidable):.1f} % " if dec else "")
              + (f"| {pct(lambda r: r.fleet_decidable):.1f} % " if fdec else "") +
              f"| **{sum(r.gross for r in sel)}** | {sum(r.near for r in sel)} "
              f"| {sum(r.accepted for r in sel)} | {sum(r.deleted for r in sel)} "
              f"| {sum(r.wrong_accepted for r in sel)} / {sum(r.wrong_deleted for r in sel)} | "
              f"| {sum(r.seconds for r in sel) / n:.1f} |")


def _param(text: str) -> tuple[str, Any]:
    name, _, value = text.partition("=")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench merge", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", nargs="*", default=None, help="maps of ../shared/maps (default: --set)")
    p.add_argument("--set", choices=sorted(MAP_SETS), default="dev",
                   help="map set: " + "; ".join(f"{k}: {' '.join(v)}" for k, v in MAP_SETS.items()
                                                if k != "all") + " (default dev)")
    p.add_argument("--modes", default="staged,final",
                   help="staged (stages fed in turn), final (final maps fed once), or both "
                        "(default staged,final)")
    kinds = p.add_mutually_exclusive_group()
    kinds.add_argument("--mixed", dest="kind", action="store_const", const="mixed",
                       help="fleets mixing sensors, ranges, noise and resolutions "
                            "(tools.dataset.MIXED_PROFILES) instead of one short-range sensor")
    kinds.add_argument("--lidar", dest="kind", action="store_const", const="lidar",
                       help="fleets whose every robot has the mixed fleets' 8 m lidar "
                            "(tools.dataset.LIDAR_PROFILE)")
    p.set_defaults(kind="short")
    p.add_argument("--resolution", type=float, default=None, metavar="M",
                   help="the robots map at M metres per cell (default: the world's); the same "
                        "fleets at another scale, e.g. 0.03, test that the rule is scale-correct")
    p.add_argument("--min-robots", type=int, default=3)
    p.add_argument("--max-robots", type=int, default=7)
    p.add_argument("--jobs", type=int, default=2, help="fleets merged in parallel (default 2)")
    p.add_argument("--param", action="append", type=_param, metavar="NAME=VALUE",
                   help="any other EngineParams field (repeatable)")
    p.add_argument("--seeds", type=int, default=1, help="fleets per world (default 1)")
    p.add_argument("--first-seed", type=int, default=1,
                   help="seed of the first fleet per world (default 1; 101 for held-out fleets)")
    p.add_argument("--duration", type=float, default=300.0, help="simulated seconds (default 300)")
    p.add_argument("--stages", type=int, default=5)
    p.add_argument("--steps", type=int, default=10, help="iterations per stage (default 10)")
    p.add_argument("--merger", default="auto" if "auto" in available_mergers() else "hough")
    p.add_argument("--adaptive", action=argparse.BooleanOptionalAction,
                   default=EngineParams().adaptive,
                   help="adaptive threshold, thesis table 5.6 (default: on, as the engine)")
    p.add_argument("--component-merging", action="store_true")
    p.add_argument("--keep-margin", type=float, default=0.0)
    p.add_argument("--ambiguity", type=float, default=EngineParams().ambiguity,
                   help="refuse a merge whose best distinct rival scores within this margin")
    p.add_argument("--accept-overlap", type=float, default=EngineParams().accept_overlap,
                   help="refuse a merge sharing less than this fraction of the smaller map")
    p.add_argument("--no-probe", action="store_true",
                   help="no half-turn / period-shift rival probes (the round-1 guard)")
    p.add_argument("--recheck-guard", type=float, default=EngineParams().recheck_guard,
                   metavar="G", help="judge a passing hypothesis again by the acceptance rule "
                   "each time its maps grew by G of their known cells "
                   f"(default {EngineParams().recheck_guard}; 0: never)")
    p.add_argument("--min-constraint", type=float, default=EngineParams().min_constraint,
                   help="refuse placements whose shared walls pin them in one direction only "
                        f"(default {EngineParams().min_constraint}; 0: no test)")
    p.add_argument("--margin-overlap", type=float, default=EngineParams().margin_overlap,
                   metavar="F", help="below this overlap share the ambiguity margin grows as "
                   f"1/overlap (default {EngineParams().margin_overlap}; 0: fixed margin)")
    p.add_argument("--probe-fits", type=int, default=EngineParams().probe_fits, metavar="N",
                   help="also probe the N strongest other fits of the right map on the left "
                        f"(cross-correlation peaks; default {EngineParams().probe_fits})")
    p.add_argument("--rival-mergers", nargs="*", default=list(EngineParams().rival_mergers),
                   help="mergers asked for a rival placement (none: the round-1 guard)")
    p.add_argument("--rival-overlap", type=float, default=EngineParams().rival_overlap,
                   help="overlap a probe / second-opinion rival needs (fraction of the smaller map)")
    p.add_argument("--no-retune", action="store_true",
                   help="delete a hypothesis under its threshold without retuning it first")
    p.add_argument("--decidable", action="store_true",
                   help="also the decidable ceiling: the largest group through pairs (sharing "
                        ">= 20 %%) whose truth the rule would accept had the search found it, "
                        "and why the others are not (adds a search per such pair)")
    p.add_argument("--fleet-decidable", action="store_true",
                   help="also the fleet-decidable ceiling: the largest group an engine that "
                        "only ever made right merges could build with the rule, judging groups "
                        "rendered at their true poses and pairs of their maps (adds searches)")
    p.add_argument("--tol-cells", type=float, default=3.0)
    p.add_argument("--tol-deg", type=float, default=3.0)
    p.add_argument("--skip-quality", action="store_true")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--json", action="store_true", help="also print the raw numbers as JSON")
    p.add_argument("--pair-fleets", default=None, metavar="SEEDS",
                   help="instead: accepted merges per acceptance rule on the cached pair "
                        "fleets of these comma-separated seeds (tools/bench pair's cache)")
    p.add_argument("--pair-cache", type=Path, default=Path("/tmp/remmerg-bench-pair"))
    p.add_argument("--pair-rule", action="store_true",
                   help="instead: every pair of the fleets' final maps, the merger's best judged "
                        "by the rule (remmerg pair's accepted): false accepts per pair")
    args = p.parse_args(argv)
    if args.pair_fleets:
        res = pair_acceptance(args.pair_cache, args.pair_fleets.split(","), args.merger)
        print(f"merger {args.merger}, pair fleets of seeds {args.pair_fleets}\n")
        print("| acceptance rule | pairs | accepted right | false accepts | of them > 5 cells/deg |")
        print("|---|---|---|---|---|")
        for rule, r in res.items():
            print(f"| {rule} | {r['pairs']} | {r['right']} | {r['false']} "
                  f"({100 * r['false'] / max(r['pairs'], 1):.1f}%) | {r['gross']} |")
        return 0
    if args.pair_rule:
        r = pair_rule(args)
        print(f"merger {args.merger}, set {args.set}, seeds {args.first_seed}-"
              f"{args.first_seed + args.seeds - 1}{'' if args.kind == 'short' else ', ' + args.kind}\n")
        print("| pairs | accepted | right bests accepted (pairs sharing >= 20 %) | "
              "false accepts | of them gross |\n|---|---|---|---|---|")
        print(f"| {r['pairs']} | {r['accepted']} | {r['right_accepted']} of {r['right_shared']} "
              f"(best right in {r['right_shared']} of {r['shared']}) | {r['false']} "
              f"({100 * r['false'] / max(r['pairs'], 1):.1f} %) | {r['gross']} |")
        return 0
    rows = [] if args.skip_quality else quality(args)
    print(f"merger {args.merger}, adaptive {args.adaptive}, component merging "
          f"{args.component_merging}, keep margin {args.keep_margin}, "
          f"ambiguity {args.ambiguity}, accept overlap {args.accept_overlap}, "
          f"min constraint {args.min_constraint}, "
          f"rival probes {not args.no_probe} (other fits {args.probe_fits}), re-judge at growth {args.recheck_guard}, rival mergers {args.rival_mergers}, "
          f"rival overlap {args.rival_overlap}, retune {not args.no_retune}, "
          f"{args.stages} stages x {args.steps} steps, duration {args.duration:.0f} s, robots {args.kind}\n")
    if rows:
        print_quality(rows)
    sp = {} if args.skip_speed else speed(args)
    if sp:
        print("\n| 16 robots, 1000 x 1000 cells each | CPU seconds |\n|---|---|")
        print(f"| iteration re-evaluating a full tree (15 hypotheses, {sp['kept']} held) after "
              f"every map changed | {sp['reevaluate_15_s']:.2f} |")
        print(f"| iteration with nothing changed | {sp['idle_s']:.4f} |")
        print(f"| iteration re-evaluating and re-judging the full tree (fresh local merge + "
              f"probes each; {sp['rejudge_dropped']} dropped) | {sp['rejudge_15_s']:.2f} |")
        print(f"| first iteration from 16 lone maps: {sp['attempts']} attempts, "
              f"{sp['accepted']} accepted | {sp['first_iteration_s']:.2f} |")
        print(f"| running mean of one local merge ({args.merger}), t_lok | "
              f"{sp['local_merge_s']:.2f} |")
    if args.json:
        print(json.dumps({"fleets": [r.__dict__ | {"largest_pct": r.largest_pct} for r in rows],
                          "speed": sp}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

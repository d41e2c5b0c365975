"""Benchmark of local map merging: ``tools/bench pair [--quick] [--seeds N] ...``.

Accuracy and false accepts, on fleets made by :func:`remmerg.tools.dataset.make_fleet`
from every map in ``--maps`` (several seeds): robots drive each real map with a range
sensor and drifting odometry, each map stored in its own random frame with the truth.
Over every pair of a fleet's final maps:

* **found**: among pairs whose true overlap is >= 30 % of the smaller map's known
  area, the share whose best candidate lies within 2 cells and 3 degrees of the
  truth. The translation error is the displacement of b's known-area centre (the
  error at the map, not at a frame origin that may lie metres away), in cells of
  the coarser map. ``in hset`` is the share with *some* candidate that close
  (search recall: the rest lost on EvaLIM's ranking).
* **false accepts**: over all pairs (with or without overlap), the share whose best
  candidate is wrong (not within the tolerance) yet scores >= the 0.95 threshold.

Time per pair (hset 16, one core: ``cv2.setNumThreads(1)``) on pairs of maps of
about 250^2, 1000^2 and 2000^2 cells: a real map scaled so its longer side has that
many cells, against a 70 % crop of itself under a random rigid transform.

Beside the Hough merger, on the same pairs: a plain feature-matching baseline,
the approach of ROS ``multirobot_map_merge`` (m-explore): ORB keypoints on the raw
grid image, ratio-test matches, ``cv2.estimateAffinePartial2D`` with RANSAC, one
transform (scored by one EvaLIM call, included in its time).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from remmerg.tools.benchmarks.pair_baseline import feature_baseline
from remmerg.tools.common import progress, shared_maps

from remmerg.local_merging.acceptance import AcceptRule, judge
from remmerg.local_merging.local_merger import MergeOptions, get_merger
from remmerg.maps.grid import UNKNOWN, Lattice, OccupancyGrid, warp_array, warp_grid
from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D

DEFAULT_MAPS = shared_maps()
SIZES = (250, 1000, 2000)
OVERLAP_MIN = 0.30
TOL_CELLS, TOL_DEG = 2.0, 3.0


# -- the baseline ---------------------------------------------------------------

# -- truth and errors -------------------------------------------------------------

def pair_error(a: OccupancyGrid, b: OccupancyGrid, est: Rigid2D, truth: Rigid2D) -> tuple[float, float]:
    """(displacement of b's known-area centre in cells of the coarser map, yaw error in degrees)."""
    r, c = np.nonzero(b.states() != UNKNOWN)
    centre = b.lattice.cell_to_world(r.mean(), c.mean())
    d = float(np.hypot(*(est.apply(centre) - truth.apply(centre))))
    return d / max(a.resolution, b.resolution), math.degrees(est.distance(truth)[1])


def true_overlap(a: OccupancyGrid, b: OccupancyGrid, truth: Rigid2D) -> float:
    """Cells known in both under the truth over the smaller map's known cells (a's lattice)."""
    ka = a.states() != UNKNOWN
    kb = warp_grid(b, truth, a.lattice).states() != UNKNOWN
    scale = (b.resolution / a.resolution) ** 2
    smaller = min(int(ka.sum()), int((b.states() != UNKNOWN).sum() * scale))
    return float((ka & kb).sum()) / max(1, smaller)


def _close(err: tuple[float, float]) -> bool:
    return err[0] <= TOL_CELLS and err[1] <= TOL_DEG


# -- rows -------------------------------------------------------------------------

@dataclass
class PairRow:
    """One pair of one fleet, both methods."""

    world: str
    seed: int
    a: str
    b: str
    overlap: float
    truth_score: float
    hough_err: tuple[float, float] | None
    hough_score: float
    hough_in_hset: bool
    hough_s: float
    hough_cpu: float
    base_err: tuple[float, float] | None
    base_score: float
    base_s: float
    base_cpu: float
    #: The project's acceptance rule (remmerg.acceptance.judge) on the merger's
    #: result: accepted, refused (score >= threshold but a guard says no), seconds.
    hough_accepted: bool = False
    hough_refused: bool = False
    rule_s: float = 0.0


def _time(fn: Callable[[], object]) -> tuple[object, float, float]:
    """(result, wall seconds, CPU seconds of this process)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def run_pair(a: OccupancyGrid, b: OccupancyGrid, truth: Rigid2D, merger: str,
             opts: MergeOptions) -> dict[str, object]:
    """Both methods on one pair: errors, scores, times."""
    m = get_merger(merger)
    res, t_h, c_h = _time(lambda: m.propose(a, b, (), opts))
    cands = res.candidates  # type: ignore[attr-defined]
    h_err = pair_error(a, b, cands[0].transform, truth) if cands else None
    verdict, t_rule, _ = _time(lambda: judge(a, b, res, AcceptRule(threshold=opts.threshold),  # type: ignore[arg-type]
                                             options=opts))

    def baseline() -> tuple[Rigid2D | None, float]:
        t = feature_baseline(a, b)
        return t, (opts.evaluator(a, b).evaluate(t).score if t is not None else 0.0)

    (t_b, s_b), dt_b, dc_b = _time(baseline)  # type: ignore[misc]
    truth_score = opts.evaluator(a, b).evaluate(truth).score
    return {"truth_score": truth_score,
            "hough_err": h_err, "hough_score": cands[0].score if cands else 0.0,
            "hough_in_hset": any(_close(pair_error(a, b, c.transform, truth)) for c in cands),
            "hough_s": t_h, "hough_cpu": c_h, "base_err": pair_error(a, b, t_b, truth) if t_b is not None else None,
            "base_score": s_b, "base_s": dt_b, "base_cpu": dc_b,
            "hough_accepted": verdict.accepted,  # type: ignore[attr-defined]
            "hough_refused": bool(verdict.refusal), "rule_s": t_rule}  # type: ignore[attr-defined]


def fleet_rows(maps: list[Path], seeds: range, robots: int, duration: float, merger: str,
               opts: MergeOptions, cache: Path | None) -> list[PairRow]:
    """Every pair of every fleet (one fleet per map and seed)."""
    from remmerg.tools.dataset import load_fleet, make_fleet, write_fleet

    rows: list[PairRow] = []
    jobs = [(p, s) for p in maps for s in seeds]
    for path, seed in progress(jobs, desc="fleets", enabled=True):
        name = path.stem
        where = cache / f"{name}_s{seed}_r{robots}_d{int(duration)}" if cache else None
        if where is not None and (where / "truth.json").is_file():
            fleet = load_fleet(where)
        else:
            fleet = make_fleet(read_map(path, require_known=True), robots, seed=seed,
                               duration=duration, stages=1)
            if where is not None:
                write_fleet(fleet, where, world_ref=str(path))
        for ra, rb in itertools.combinations(sorted(fleet.maps), 2):
            a, b, truth = fleet.maps[ra], fleet.maps[rb], fleet.relative(ra, rb)
            out = run_pair(a, b, truth, merger, opts)
            rows.append(PairRow(name, seed, ra, rb, true_overlap(a, b, truth), **out))  # type: ignore[arg-type]
    return rows


# -- timing pairs -------------------------------------------------------------------

def scaled(world: OccupancyGrid, cells: int) -> OccupancyGrid:
    """``world``'s known part resampled (nearest) so its longer side has ``cells`` cells."""
    bb = world.known_bbox()
    assert bb is not None
    r0, c0, h, w = bb
    src = world.lattice.sub(r0, c0, h, w)
    arr = world.logodds[r0:r0 + h, c0:c0 + w]
    res = world.resolution * max(h, w) / cells
    lat = Lattice((max(1, round(h * world.resolution / res)), max(1, round(w * world.resolution / res))),
                  res, src.origin)
    lo = warp_array(arr, src, lat, Rigid2D.identity(), fill=0.0)
    return OccupancyGrid(lo, res, lat.origin, occupied_thresh=world.occupied_thresh,
                         free_thresh=world.free_thresh)


def crop_moved(g: OccupancyGrid, rng: np.random.Generator, frac: float = 0.7
               ) -> tuple[OccupancyGrid, Rigid2D]:
    """A ``frac`` crop of ``g`` seen from a random frame; returns it and the truth (b -> g)."""
    h, w = (int(v * frac) for v in g.shape)
    r0, c0 = int(rng.integers(0, g.shape[0] - h + 1)), int(rng.integers(0, g.shape[1] - w + 1))
    sub = g.lattice.sub(r0, c0, h, w)
    pose = Rigid2D(float(rng.uniform(-20, 20)), float(rng.uniform(-20, 20)),
                   float(rng.uniform(-math.pi, math.pi)))
    lo = g.logodds[r0:r0 + h, c0:c0 + w]
    b = OccupancyGrid(lo, g.resolution, pose.inverse() @ sub.origin,
                      occupied_thresh=g.occupied_thresh, free_thresh=g.free_thresh)
    return b, pose  # p_g = pose p_b


def timing_rows(maps: list[Path], sizes: tuple[int, ...], merger: str, opts: MergeOptions,
                per_size: int) -> list[dict[str, object]]:
    """Time both methods on scaled real maps at each size."""
    rows = []
    worlds = [(p.stem, read_map(p, require_known=True)) for p in maps]
    rng = np.random.default_rng(0)
    jobs = [(n, w) for n in sizes for w in worlds[:per_size]]
    for cells, (name, world) in progress(jobs, desc="timing", enabled=True):
        a = scaled(world, cells)
        b, truth = crop_moved(a, rng)
        out = run_pair(a, b, truth, merger, opts)
        rows.append({"cells": cells, "world": name, "shape": a.shape, **out})
    return rows


# -- report ---------------------------------------------------------------------------

def _pct(num: int, den: int) -> str:
    return f"{100.0 * num / den:.1f}% ({num}/{den})" if den else "n/a"


def _ok(err: tuple[float, float] | None) -> bool:
    return err is not None and _close(err)


def _false_accept(err: tuple[float, float] | None, score: float, threshold: float) -> bool:
    return score >= threshold and not _ok(err)


def _gross(err: tuple[float, float] | None) -> bool:
    """Wrong by more than 5 cells or 5 degrees (not a near miss of the tolerance)."""
    return err is None or err[0] > 5.0 or err[1] > 5.0


def summary(rows: list[PairRow], threshold: float) -> dict[str, object]:
    """The headline figures of both methods."""
    big = [r for r in rows if r.overlap >= OVERLAP_MIN]
    out: dict[str, object] = {"pairs": len(rows), "pairs_overlap_30": len(big),
                              "truth_passes": sum(r.truth_score >= threshold for r in big)}
    for tag in ("hough", "base"):
        errs = [getattr(r, f"{tag}_err") for r in big]
        times = [getattr(r, f"{tag}_s") for r in rows]
        cpus = [getattr(r, f"{tag}_cpu") for r in rows]
        fa = sum(_false_accept(getattr(r, f"{tag}_err"), getattr(r, f"{tag}_score"), threshold)
                 for r in rows)
        gross = sum(_false_accept(getattr(r, f"{tag}_err"), getattr(r, f"{tag}_score"), threshold)
                    and _gross(getattr(r, f"{tag}_err")) for r in rows)
        reach = [getattr(r, f"{tag}_err") for r in big if r.truth_score >= threshold]
        out[tag] = {"found": sum(_ok(e) for e in errs), "false_accepts": fa, "gross_false_accepts": gross,
                    "found_where_truth_passes": sum(_ok(e) for e in reach),
                    "median_ms": 1e3 * statistics.median(times) if times else None,
                    "max_ms": 1e3 * max(times) if times else None,
                    "median_cpu_ms": 1e3 * statistics.median(cpus) if cpus else None}
    out["hough"]["in_hset"] = sum(r.hough_in_hset for r in big)  # type: ignore[index]
    out["rule"] = {
        "bare_accepted_right": sum(r.hough_score >= threshold and _ok(r.hough_err) for r in big),
        "accepted_right": sum(r.hough_accepted and _ok(r.hough_err) for r in big),
        "refused_right": sum(r.hough_refused and _ok(r.hough_err) for r in big),
        "false_accepts": sum(r.hough_accepted and not _ok(r.hough_err) for r in rows),
        "gross_false_accepts": sum(r.hough_accepted and _gross(r.hough_err) for r in rows),
        "refused_wrong": sum(r.hough_refused and not _ok(r.hough_err) for r in rows),
        "median_ms": 1e3 * statistics.median([r.rule_s for r in rows]) if rows else None}
    return out


def format_report(rows: list[PairRow], timing: list[dict[str, object]], threshold: float,
                  merger: str) -> str:
    s = summary(rows, threshold)
    n, nb = s["pairs"], s["pairs_overlap_30"]
    h, b = s["hough"], s["base"]  # type: ignore[assignment]
    nt = s["truth_passes"]
    lines = [f"Fleet pairs: {n} (true overlap >= 30 %: {nb}, of which the true transform itself "
             f"scores >= {threshold}: {nt}); tolerance {TOL_CELLS:g} cells, {TOL_DEG:g} deg", "",
             "| method | found (overlap >= 30 %) | found where truth scores >= threshold "
             "| truth in hset | false accepts (all pairs) | of them gross (> 5 cells or deg) "
             "| median ms | max ms | median CPU ms |", "|---|---|---|---|---|---|---|---|---|"]
    for label, m, hset in ((merger, h, _pct(h["in_hset"], nb)), ("ORB+RANSAC baseline", b, "-")):  # type: ignore[index]
        lines.append(
            f"| {label} | {_pct(m['found'], nb)} | {_pct(m['found_where_truth_passes'], nt)} | "  # type: ignore[index,arg-type]
            f"{hset} | {_pct(m['false_accepts'], n)} | {m['gross_false_accepts']} | "  # type: ignore[index,arg-type]
            f"{m['median_ms']:.0f} | {m['max_ms']:.0f} | {m['median_cpu_ms']:.0f} |")  # type: ignore[index]
    u = s["rule"]  # type: ignore[assignment]
    lines += ["", f"The acceptance rule (remmerg.acceptance: threshold {threshold}, ambiguity and "
              "overlap guards, the constraint test, rival probes) on the same results:", "",
              "| rule | right and accepted (overlap >= 30 %) | right but refused | false accepts "
              "(all pairs) | of them gross | wrong and refused | rule median ms |",
              "|---|---|---|---|---|---|---|",
              f"| bare threshold | {_pct(u['bare_accepted_right'], nb)} | 0 | "  # type: ignore[index]
              f"{_pct(h['false_accepts'], n)} | {h['gross_false_accepts']} | 0 | 0 |",  # type: ignore[index]
              f"| project rule | {_pct(u['accepted_right'], nb)} | {u['refused_right']} | "  # type: ignore[index]
              f"{_pct(u['false_accepts'], n)} | {u['gross_false_accepts']} | {u['refused_wrong']} | "  # type: ignore[index]
              f"{u['median_ms']:.0f} |"]  # type: ignore[index]
    lines += ["",
              "| world | pairs | overlap >= 30 % | found | baseline found | false acc. | baseline false acc. "
              "| false acc. after the rule |",
              "|---|---|---|---|---|---|---|---|"]
    for world in sorted({r.world for r in rows}):
        rs = [r for r in rows if r.world == world]
        big = [r for r in rs if r.overlap >= OVERLAP_MIN]
        lines.append(
            f"| {world} | {len(rs)} | {len(big)} | {sum(_ok(r.hough_err) for r in big)} | "
            f"{sum(_ok(r.base_err) for r in big)} | "
            f"{sum(_false_accept(r.hough_err, r.hough_score, threshold) for r in rs)} | "
            f"{sum(_false_accept(r.base_err, r.base_score, threshold) for r in rs)} | "
            f"{sum(r.hough_accepted and not _ok(r.hough_err) for r in rs)} |")
    if timing:
        lines += ["", f"| cells | pairs | {merger} median ms | {merger} max ms | {merger} median CPU ms "
                      f"| baseline median ms | baseline max ms | baseline median CPU ms | {merger} found "
                      "| baseline found |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for cells in sorted({int(t["cells"]) for t in timing}):  # type: ignore[call-overload]
            ts = [t for t in timing if t["cells"] == cells]
            th = [1e3 * float(t["hough_s"]) for t in ts]  # type: ignore[arg-type]
            tb = [1e3 * float(t["base_s"]) for t in ts]  # type: ignore[arg-type]
            ch = [1e3 * float(t["hough_cpu"]) for t in ts]  # type: ignore[arg-type]
            cb = [1e3 * float(t["base_cpu"]) for t in ts]  # type: ignore[arg-type]
            lines.append(
                f"| {cells}^2 | {len(ts)} | {statistics.median(th):.0f} | {max(th):.0f} | "
                f"{statistics.median(ch):.0f} | {statistics.median(tb):.0f} | {max(tb):.0f} | "
                f"{statistics.median(cb):.0f} | "
                f"{sum(_ok(t['hough_err']) for t in ts)}/{len(ts)} | "  # type: ignore[arg-type]
                f"{sum(_ok(t['base_err']) for t in ts)}/{len(ts)} |")  # type: ignore[arg-type]
    return "\n".join(lines)


# -- command line -------------------------------------------------------------------

@dataclass(frozen=True)
class BenchConfig:
    maps: tuple[Path, ...]
    seeds: range
    robots: int
    duration: float
    merger: str
    sizes: tuple[int, ...]
    timing_maps: int
    cache: Path | None
    json_out: Path | None
    threshold: float


def parse_config(argv: list[str] | None) -> BenchConfig:
    p = argparse.ArgumentParser(prog="tools/bench pair", description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", type=Path, default=DEFAULT_MAPS,
                   help=f"folder of map YAMLs (searched recursively; default {DEFAULT_MAPS})")
    p.add_argument("--seeds", type=int, default=3, help="fleets per map (default 3)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="seeds run from this one (default 0; e.g. 100 for fleets unseen in tuning)")
    p.add_argument("--robots", type=int, default=4, help="robots per fleet (default 4)")
    p.add_argument("--duration", type=float, default=300.0, help="simulated seconds (default 300)")
    p.add_argument("--merger", default="hough", help="local merger to measure (default hough)")
    p.add_argument("--sizes", default=",".join(map(str, SIZES)),
                   help="timing map sizes in cells, comma-separated (default 250,1000,2000)")
    p.add_argument("--timing-maps", type=int, default=7, help="maps per timing size (default 7)")
    p.add_argument("--cache", type=Path, default=Path("/tmp/remmerg-bench-pair"),
                   help="reuse / store generated fleets here ('' to disable)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write all rows as JSON")
    p.add_argument("--process", action="store_true",
                   help="only time `remmerg pair` and the baseline as processes, side by side")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="with --process: run every command N times per pair (medians)")
    p.add_argument("--other-tree", type=Path, default=None, metavar="DIR",
                   help="with --process: also time the remmerg pair of the remmerg package "
                        "in DIR (another version), in the same run")
    p.add_argument("--breakdown", action="store_true",
                   help="with --process: also time the parts of a remmerg pair process "
                        "(interpreter, start-up and reading, the rule without its second opinion)")
    p.add_argument("--no-pyc", action="store_true",
                   help="with --process: children compile the sources on every start "
                        "(PYTHONDONTWRITEBYTECODE, no __pycache__) instead of using bytecode")
    p.add_argument("--quick", action="store_true",
                   help="1 seed, 3 robots, 200 s, timing on 3 maps at 250 and 1000 cells")
    a = p.parse_args(argv)
    maps = tuple(sorted(a.maps.rglob("*.yaml")))
    if a.quick:
        a.seeds, a.robots, a.duration, a.timing_maps, a.sizes = 1, 3, 200.0, 3, "250,1000"
    cache = a.cache if str(a.cache) else None
    return BenchConfig(maps, range(a.first_seed, a.first_seed + a.seeds), a.robots, a.duration, a.merger,
                       tuple(int(v) for v in a.sizes.split(",") if v), a.timing_maps,
                       cache, a.json, MergeOptions().threshold)


def run(cfg: BenchConfig) -> str:
    cv2.setNumThreads(1)
    opts = MergeOptions()
    rows = fleet_rows(list(cfg.maps), cfg.seeds, cfg.robots, cfg.duration, cfg.merger, opts, cfg.cache)
    timing = timing_rows(list(cfg.maps), cfg.sizes, cfg.merger, opts, cfg.timing_maps)
    if cfg.json_out is not None:
        cfg.json_out.write_text(json.dumps({"pairs": [asdict(r) for r in rows], "timing": timing},
                                           default=str, indent=1))
    return format_report(rows, timing, cfg.threshold, cfg.merger)


#: One core: OpenCV is told so in run(); numpy's BLAS only reads these at import.
_ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def main(argv: list[str] | None = None) -> int:
    if any(os.environ.get(k) != v for k, v in _ONE_THREAD.items()):
        # Re-run the same command line with BLAS limited to one thread (numpy is
        # imported already, too late to change it in this process).
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **_ONE_THREAD})
    args = sys.argv[1:] if argv is None else list(argv)
    if "--process" in args:  # remmerg pair as a process beside the baseline as one
        args.remove("--process")
        pyc, breakdown = "--no-pyc" not in args, "--breakdown" in args
        args = [a for a in args if a not in ("--no-pyc", "--breakdown")]
        other, repeat = None, 1
        if "--repeat" in args:
            i = args.index("--repeat")
            repeat = int(args[i + 1])
            del args[i:i + 2]
        if "--other-tree" in args:
            i = args.index("--other-tree")
            other = Path(args[i + 1]).resolve()
            del args[i:i + 2]
            if not (other / "remmerg" / "__init__.py").is_file():
                print(f"tools/bench pair: no remmerg package in {other}", file=sys.stderr)
                return 2
        cfg = parse_config(args)
        from remmerg.tools.benchmarks.pair_process import process_rows, process_table

        sizes = cfg.sizes if "--sizes" in args else (350, 700, 1000, 1400)
        print(process_table(process_rows(list(cfg.maps), sizes, cfg.timing_maps, pyc, breakdown,
                                         other, repeat)))
        return 0
    cfg = parse_config(argv)
    if not cfg.maps:
        print(f"tools/bench pair: no map YAML under {DEFAULT_MAPS}", file=sys.stderr)
        return 2
    print(run(cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())

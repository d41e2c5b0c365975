"""``remmerg experiments FLEET... --out DIR``: the thesis's parameter sweep over fleets.

For every fleet and every configuration of the grid (default the thesis's: d_max
0-3 x hval_min 0.93/0.95/0.97 x hset 8/16/24, 10 steps per stage), ReMMerg runs
over the fleet's stages and is measured (tables 5.1, 5.2, 5.10, 5.11;
:mod:`remmerg.tools.experiments`). At the chosen parameters (d_max 2, 0.95, 16)
it also runs the comparisons (adaptive threshold, component merging, the thesis's
bare acceptance rule, every other local merger) and the full-hypothesis-set
analysis (5.3.1-5.3.3). Writes results.csv, comparisons.csv, tables.md,
analysis.json, heat maps and the global map beside the truth per fleet.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from remmerg.local_merging.local_merger import available_mergers

from .common import ArgumentParser, UsageError, check_out_dir, cli_entry, print_json
from .experiments import (
    CHOSEN,
    THESIS_DMAX,
    THESIS_HSET,
    THESIS_THRESHOLDS,
    VARIANTS,
    Config,
    FleetInput,
    Job,
    JobResult,
    Row,
    check_maps,
    load_fleet_input,
    run_job,
    thesis_grid,
)

PROG = "remmerg experiments"
ALL_MEASURES = ("largest", "incorrect", "rejected", "early_kept")
#: --rules: name -> the grid's variant.
RULES = {"project": "", "thesis": "thesis-rule"}
T = TypeVar("T")


@dataclass(frozen=True)
class ExperimentsConfig:
    fleets: tuple[FleetInput, ...]
    out: Path
    grid: tuple[Config, ...]
    steps: int = 10
    jobs: int = 1
    compare: tuple[str, ...] = ()
    analyse: bool = True
    measures: tuple[str, ...] = ALL_MEASURES
    json: bool = False
    quiet: bool = False
    command: str = ""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description=(
            "The thesis's parameter sweep (tables 5.1, 5.2, 5.10, 5.11) over fleets, with\n"
            "the full-hypothesis-set analysis (5.3) and comparisons at the chosen parameters.\n"
            "Each FLEET is a directory of robot sub-directories of stage maps (as `remmerg\n"
            "sim` / `remmerg dataset` write them; final/ is ignored) and optionally\n"
            "truth.json. Writes DIR/results.csv, comparisons.csv, tables.md, analysis.json,\n"
            "heat_*.png and global_FLEET.png."),
        epilog=(
            "example: remmerg experiments fleets/* --out results --jobs 2\n"
            "columns: fleet,dmax,threshold,hset,maps,largest_pct,incorrect_pct,rejected_pct,\n"
            "         early_kept_pct,seconds,... (incorrect_pct empty without truth)\n"
            'JSON: {"rows": [...], "comparisons": [...], "seconds": wall time}\n'
            "exit status: 0 ok, 2 bad usage or input, 1 internal error\n"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("fleets", nargs="*", type=Path, metavar="FLEET", help="fleet directories")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument("--dmax", default=",".join(map(str, THESIS_DMAX)), metavar="LIST",
                   help="EvaLIM distance thresholds, comma-separated (default 0,1,2,3)")
    p.add_argument("--threshold", default=",".join(map(str, THESIS_THRESHOLDS)), metavar="LIST",
                   help="confirmation thresholds hval_min (default 0.93,0.95,0.97)")
    p.add_argument("--hset", default=",".join(map(str, THESIS_HSET)), metavar="LIST",
                   help="candidates per local merge (default 8,16,24)")
    p.add_argument("--steps", type=int, default=10, metavar="N",
                   help="merging steps (iterations of n - 1 attempts) per stage (default 10)")
    p.add_argument("--jobs", type=int, default=1, metavar="J",
                   help="worker processes (default 1)")
    p.add_argument("--merger", default="hough", metavar="NAME",
                   help="local merger of the grid (default hough, the thesis's; "
                        f"available: {', '.join(available_mergers())})")
    p.add_argument("--compare", default=",".join(VARIANTS), metavar="LIST",
                   help="comparisons at d_max 2, 0.95, hset 16 (or the grid's first "
                        f"configuration): {', '.join(VARIANTS)}; 'none' for none (default all)")
    p.add_argument("--rules", default="project,thesis", metavar="LIST",
                   help="acceptance rules the grid is run with: project (EngineParams' "
                        "defaults; results.csv) and thesis (the bare threshold rule; "
                        "results_thesis_rule.csv) (default both)")
    p.add_argument("--no-analysis", action="store_true",
                   help="skip the full-hypothesis-set analysis (5.3.1-5.3.3)")
    p.add_argument("--measures", default=None, metavar="LIST",
                   help=f"measures to report: {', '.join(ALL_MEASURES)} (default all; "
                        "'incorrect' listed here requires every fleet's truth.json)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar on stderr")
    return p


def parse_list(text: str, flag: str, kind: Callable[[str], T],
               ok: Callable[[T], bool], want: str) -> tuple[T, ...]:
    """A comma-separated list: every item valid, duplicates dropped, not empty."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise UsageError(f"{flag}: empty list (give comma-separated values)")
    out: list[T] = []
    for s in items:
        try:
            v = kind(s)
        except ValueError:
            raise UsageError(f"{flag}: {s!r} is not {want}") from None
        if not ok(v):
            raise UsageError(f"{flag}: {s!r} is not {want}")
        if v not in out:
            out.append(v)
    return tuple(out)


def parse_config(argv: list[str] | None) -> ExperimentsConfig:
    a = build_parser().parse_args(argv)
    if not a.fleets:
        raise UsageError("no FLEET given (directories of robot stage maps)")
    dmax = parse_list(a.dmax, "--dmax", int, lambda v: 0 <= v <= 50, "an integer in [0, 50]")
    thr = parse_list(a.threshold, "--threshold", float, lambda v: 0.0 <= v <= 1.0,
                     "a number in [0, 1]")
    hset = parse_list(a.hset, "--hset", int, lambda v: 1 <= v <= 1000, "an integer in [1, 1000]")
    if a.steps < 1:
        raise UsageError(f"--steps must be >= 1, got {a.steps}")
    if a.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {a.jobs}")
    if a.merger not in available_mergers():
        raise UsageError(f"--merger: unknown merger {a.merger!r}; available: "
                         f"{', '.join(available_mergers())}")
    compare = () if a.compare.strip() == "none" else parse_list(
        a.compare, "--compare", str, lambda v: v in VARIANTS, f"one of {', '.join(VARIANTS)}")
    measures = ALL_MEASURES if a.measures is None else parse_list(
        a.measures, "--measures", str, lambda v: v in ALL_MEASURES,
        f"one of {', '.join(ALL_MEASURES)}")
    rules = parse_list(a.rules, "--rules", str, lambda v: v in RULES, "project or thesis")
    check_out_dir(a.out)
    fleets = [load_fleet_input(p) for p in a.fleets]
    names = [f.name for f in fleets]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise UsageError(f"two fleets are named {dup!r} (fleets are named by their directory)")
    if a.measures is not None and "incorrect" in measures:
        bare = next((f for f in fleets if f.truth is None), None)
        if bare is not None:
            raise UsageError(f"{bare.path}: no truth.json, which --measures incorrect needs")
    for f in fleets:
        check_maps(f)
    grid = [c for r in rules for c in thesis_grid(dmax, thr, hset, a.merger, RULES[r])]
    return ExperimentsConfig(tuple(fleets), a.out, tuple(grid),
                             a.steps, a.jobs, compare, not a.no_analysis, measures, a.json,
                             a.quiet, "remmerg experiments " + shlex.join(argv or sys.argv[1:]))


def chosen_config(grid: tuple[Config, ...]) -> Config:
    """The thesis's chosen parameters if the grid has them, else its first configuration
    (with the project's rule when the grid runs it)."""
    d, t, h = CHOSEN
    pick = [c for c in grid if c.variant == grid[0].variant]
    return next((c for c in pick if (c.d_max, c.threshold, c.hset) == (d, t, h)), pick[0])


def plan(config: ExperimentsConfig) -> list[Job]:
    """Jobs: per fleet, one per d_max (its grid runs, plus the Hough-based comparisons
    and the analysis with the chosen d_max), one per other merger compared."""
    chosen = chosen_config(config.grid)
    jobs = []
    for fleet in config.fleets:
        for d in sorted({c.d_max for c in config.grid}):
            cfgs = [c for c in config.grid if c.d_max == d]
            if d == chosen.d_max:
                cfgs += [Config(chosen.d_max, chosen.threshold, chosen.hset, v, chosen.merger,
                                "compare") for v in config.compare if "merger" not in VARIANTS[v]]
            jobs.append(Job(fleet, cfgs, config.steps, config.out,
                            chosen if d == chosen.d_max and config.analyse else None))
        for v in config.compare:
            merger = VARIANTS[v].get("merger")
            if merger is not None and merger != chosen.merger:
                jobs.append(Job(fleet, [Config(chosen.d_max, chosen.threshold, chosen.hset, v,
                                               merger, "compare")], config.steps, config.out))
    # Large fleets and the comparisons' mergers first: the pool ends together.
    return sorted(jobs, key=lambda j: -len(j.fleet.robots) * len(j.configs))


def _blank(rows: list[Row], measures: tuple[str, ...]) -> None:
    for r in rows:
        if "incorrect" not in measures:
            r.incorrect_pct = r.incorrect = r.inexact_pct = None
        for m in ("largest", "rejected", "early_kept"):
            if m not in measures:
                setattr(r, f"{m}_pct", None)


def execute(jobs: list[Job], n_procs: int, quiet: bool) -> list[JobResult]:
    from tqdm import tqdm

    total = sum(len(j.configs) for j in jobs)
    bar = tqdm(total=total, desc=PROG, unit="run", file=sys.stderr,
               disable=True if quiet else None, dynamic_ncols=True)
    results: list[JobResult] = []
    try:
        if n_procs == 1:
            for j in jobs:
                results.append(run_job(j))
                bar.update(len(j.configs))
        else:
            with ProcessPoolExecutor(max_workers=n_procs) as pool:
                futures = {pool.submit(run_job, j): j for j in jobs}
                for fut in as_completed(futures):
                    results.append(fut.result())
                    bar.update(len(futures[fut].configs))
    finally:
        bar.close()
    return results


def run(config: ExperimentsConfig) -> dict[str, Any]:
    """Run the sweep and write every output; returns the JSON object."""
    import json

    from .experiments_report import tables_md, write_csv, write_plots

    config.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = execute(plan(config), config.jobs, config.quiet)
    wall = time.perf_counter() - t0
    order = {c: i for i, c in enumerate(config.grid)}
    every = [r for res in results for r in res.rows]
    _blank(every, config.measures)
    def key(r: Row) -> tuple[str, int]:
        return r.fleet, order.get(Config(r.dmax, r.threshold, r.hset, r.variant, r.merger), 0)

    grids = {rule: sorted((r for r in every if r.role == "grid" and r.variant == v), key=key)
             for rule, v in RULES.items()}
    grids = {k: v for k, v in grids.items() if v}
    rows = grids.get("project", [])
    comps = sorted((r for r in every if r.role == "compare"), key=lambda r: (r.fleet, r.variant))
    analyses = sorted((res.analysis for res in results if res.analysis), key=lambda a: a["fleet"])
    chosen = chosen_config(config.grid)
    meta = {"command": config.command, "wall_seconds": wall, "jobs": config.jobs,
            "local_merges": sum(r.local_merges for r in every),
            "cached_merges": sum(r.cached_merges for r in every),
            "chosen": (chosen.d_max, chosen.threshold, chosen.hset)}
    write_csv(rows, config.out / "results.csv")
    if "thesis" in grids:
        write_csv(grids["thesis"], config.out / "results_thesis_rule.csv")
    write_csv(comps, config.out / "comparisons.csv")
    (config.out / "analysis.json").write_text(json.dumps(analyses, indent=1) + "\n")
    for rule, rs in grids.items():
        write_plots(rs, config.out, "" if rule == "project" else "thesis_rule_")
    (config.out / "tables.md").write_text(tables_md(grids, comps, analyses, meta) + "\n")
    (config.out / "meta.json").write_text(json.dumps(meta) + "\n")
    if not config.quiet:
        print(f"{PROG}: {sum(map(len, grids.values()))} runs + {len(comps)} comparisons over {len(config.fleets)} "
              f"fleets in {wall:.0f} s; wrote {config.out}", file=sys.stderr)
    return {"rows": [r.as_dict() for r in rows], "comparisons": [r.as_dict() for r in comps],
            "thesis_rule_rows": [r.as_dict() for r in grids.get("thesis", [])],
            "seconds": wall, "local_merges": meta["local_merges"],
            "cached_merges": meta["cached_merges"]}


@cli_entry(PROG)
def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    out = run(config)
    if config.json:
        print_json(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

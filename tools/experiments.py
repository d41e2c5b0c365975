"""The thesis's parameter sweep (tables 5.1, 5.2, 5.10, 5.11) run over fleets.

One *run* is ReMMerg over one fleet with one configuration: every robot's stage k
fed together, then ``steps`` iterations (n - 1 merge attempts each, no time
budget), for every stage -- the thesis's protocol (5.2). Its measures
(:func:`measures`):

* ``largest_pct`` (5.1): local maps in the largest hypothesis of the final tree,
  % of the fleet's maps (0 when the tree holds no hypothesis: a lone map is none).
* ``incorrect_pct`` (5.2): hypotheses of the final tree whose transform is wrong
  against the truth (beyond ``GROSS``: 20 cells at the right map's centroid, or
  10 degrees), % of the final tree's hypotheses; empty without truth.
  ``inexact_pct``: those off by more than 3 cells / 3 degrees but not wrong.
* ``rejected_pct`` (5.10): hypotheses accepted during the run and later rejected
  (deleted with an entry on the rejected list; dependants deleted with them are
  not counted), % of the hypotheses accepted.
* ``early_kept_pct`` (5.11): hypotheses accepted before the last stage (the end of
  mapping) and never deleted afterwards, % of the hypotheses accepted.

Runs of one fleet that share ``d_max`` run in one process, one after another, with
one :class:`~remmerg.local_merging.memo.MemoMerger`: a local merge already made
for the same two maps under options that cannot change its search (for Hough: any
threshold, hset 8 and 16) is not made again, and the engine itself skips attempts
whose inputs did not change. Configurations whose engine parameters coincide run once.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from remmerg.errors import MapFormatError
from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.global_merging.events import Event
from remmerg.local_merging.acceptance import DEFAULT_DECISIVE_FLOOR
from remmerg.local_merging.local_merger import LocalMerger, get_merger
from remmerg.local_merging.memo import MemoMerger
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D

from .common import UsageError
from .judging import GROSS, Judge

__all__ = ["Config", "FleetInput", "Job", "Row", "THESIS_RULE", "VARIANTS", "load_fleet_input",
           "measures", "run_job", "thesis_grid"]

#: The thesis's grid (5.2): d_max x hval_min x hset.
THESIS_DMAX = (0, 1, 2, 3)
THESIS_THRESHOLDS = (0.93, 0.95, 0.97)
THESIS_HSET = (8, 16, 24)
#: The thesis's chosen parameters (d_max, hval_min, hset), used by 5.3.
CHOSEN = (2, 0.95, 16)
#: Tolerance of ``inexact_pct`` (cells, degrees).
INEXACT = (3.0, 3.0)

#: The project's additions to the thesis's acceptance rule, switched off: the
#: thesis's bare rule (accept at or above the threshold, delete below it). Fields
#: the installed EngineParams lacks are left out; everything else keeps its default.
THESIS_RULE: dict[str, Any] = {"ambiguity": 0.0, "accept_overlap": 0.0, "min_constraint": 0.0,
                               "recheck_guard": 0.0, "recheck_refine": False,
                               "settle_cycles": False, "keep_margin": 0.0,
                               "decisive_floor": 0.0, "part_merging": False,
                               "release_decayed": False, "hold_decisive": False,
                               "min_shared_walls": 0.0}

#: Comparisons at the chosen parameters (name -> EngineParams overrides).
VARIANTS: dict[str, dict[str, Any]] = {
    "adaptive": {"adaptive": True},
    "decisive": {"decisive_floor": DEFAULT_DECISIVE_FLOOR},
    "components": {"component_merging": True},
    "parts": {"part_merging": True},
    "thesis-rule": THESIS_RULE,
    "thesis-rule-adaptive": {**THESIS_RULE, "adaptive": True},
    "features": {"merger": "features"},
    "correlation": {"merger": "correlation"},
    "auto": {"merger": "auto"},
}


def known_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(EngineParams)}
    return {k: v for k, v in overrides.items() if k in names}


@dataclass(frozen=True)
class Config:
    """One configuration: the grid's three parameters, a variant, the merger."""

    d_max: int
    threshold: float
    hset: int
    variant: str = ""
    merger: str = "hough"
    #: "grid" (a run of the sweep) or "compare" (a comparison at the chosen parameters).
    role: str = "grid"

    def params(self) -> EngineParams:
        over = known_overrides(VARIANTS.get(self.variant, {}))
        # The thesis's sweep (5.2) is with the fixed threshold, and hval_min is where
        # acceptance starts: "adaptive" and "decisive" (a decisive best under the
        # threshold is accepted, the project's default since session 6) are variants,
        # and so is "parts" (items merged through a pair of their maps, session 7's
        # default): the thesis attempts items as wholes.
        base = EngineParams(d_max=self.d_max, threshold=self.threshold, hset=self.hset,
                            merger=self.merger, adaptive=False, decisive_floor=0.0,
                            part_merging=False)
        return replace(base, **over)


def thesis_grid(d_max: Sequence[int] = THESIS_DMAX, thresholds: Sequence[float] = THESIS_THRESHOLDS,
                hset: Sequence[int] = THESIS_HSET, merger: str = "hough",
                variant: str = "") -> list[Config]:
    """Every combination, d_max slowest (the thesis's table layout)."""
    return [Config(d, t, h, variant, merger) for d in d_max for t in thresholds for h in hset]


@dataclass(frozen=True)
class FleetInput:
    """A FLEET directory: robot -> stage YAMLs (oldest first); truth if given."""

    name: str
    path: Path
    robots: dict[str, tuple[Path, ...]]
    truth: dict[str, Rigid2D] | None

    def stages(self) -> dict[str, list[OccupancyGrid]]:
        return {r: [read_map(p) for p in ps] for r, ps in self.robots.items()}


def _truth(path: Path, robots: Iterable[str]) -> dict[str, Rigid2D]:
    try:
        doc = json.loads(path.read_text())
        maps = doc["maps"]
        truth = {str(n): Rigid2D(float(p["x"]), float(p["y"]), float(p["yaw"]))
                 for n, p in maps.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        why = exc.msg if isinstance(exc, json.JSONDecodeError) else f"{type(exc).__name__} {exc}"
        raise UsageError(f"{path}: not a truth file with \"maps\": {{ROBOT: {{x, y, yaw}}}} "
                         f"({why})") from None
    missing = sorted(set(robots) - set(truth))
    if missing:
        raise UsageError(f"{path}: no pose for robot {missing[0]!r}")
    return truth


def load_fleet_input(path: Path) -> FleetInput:
    """Read a FLEET directory's layout (not the maps: they are read by each job)."""
    if not path.is_dir():
        raise UsageError(f"{path}: not a fleet directory (no such directory)")
    robots: dict[str, tuple[Path, ...]] = {}
    for d in sorted(p for p in path.iterdir() if p.is_dir() and p.name != "final"):
        ys = tuple(sorted(p for p in d.iterdir() if p.suffix.lower() in (".yaml", ".yml")))
        if ys:
            robots[d.name] = ys
    if not robots:
        raise UsageError(f"{path}: no robot directory of stage maps (ROBOT/stage_00.yaml ...)")
    t = path / "truth.json"
    truth = _truth(t, robots) if t.exists() else None
    return FleetInput(path.resolve().name, path, robots, truth)


@dataclass
class Row:
    """One fleet x configuration: the CSV row."""

    fleet: str
    dmax: int
    threshold: float
    hset: int
    maps: int
    largest_pct: float
    incorrect_pct: float | None
    rejected_pct: float
    early_kept_pct: float
    seconds: float
    variant: str = ""
    merger: str = "hough"
    role: str = "grid"
    largest: int = 0
    accepted: int = 0
    rejected: int = 0
    early_kept: int = 0
    final_hypotheses: int = 0
    incorrect: int | None = None
    inexact_pct: float | None = None
    local_merges: int = 0
    cached_merges: int = 0
    same_as: str = ""

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def measures(events: Sequence[tuple[int, Event]], last_stage: int, summary: dict[str, Any],
             n_maps: int, judge: Judge | None) -> dict[str, Any]:
    """The measures of one run from its merge log (each event with the stage it
    happened in) and its final ``summary`` (see the module docstring)."""
    open_accepts: dict[str, list[int]] = {}  # hypothesis id -> indices of its accepts
    accepts: list[tuple[int, bool]] = []  # (stage, still standing)
    rejected = 0
    for stage, e in events:
        if e.kind == "accept":
            open_accepts.setdefault(e.hypothesis, []).append(len(accepts))
            accepts.append((stage, True))
        elif e.kind == "delete":
            rejected += not e.reason.startswith("depends on deleted")
            for i in open_accepts.pop(e.hypothesis, []):
                accepts[i] = (accepts[i][0], False)
    early = sum(kept and stage < last_stage for stage, kept in accepts)
    hyps = summary["hypotheses"]
    largest = summary["largest"] if hyps else 0  # a lone map is no hypothesis (thesis 5.1)
    out: dict[str, Any] = {
        "largest": largest, "accepted": len(accepts), "rejected": rejected,
        "early_kept": early, "final_hypotheses": len(hyps),
        "largest_pct": _pct(largest, n_maps),
        "rejected_pct": _pct(rejected, len(accepts)),
        "early_kept_pct": _pct(early, len(accepts)),
        "incorrect": None, "incorrect_pct": None, "inexact_pct": None,
    }
    if judge is not None:
        wrong = inexact = 0
        for h in hyps:
            lm, rm = _leftmost(h["left"], summary), _leftmost(h["right"], summary)
            t = Rigid2D(h["x"], h["y"], h["yaw"])
            d, a = judge.error(lm, rm, t)
            bad = d > GROSS[0] or a > GROSS[1]
            wrong += bad
            inexact += (not bad) and (d > INEXACT[0] or a > INEXACT[1])
        out.update(incorrect=wrong, incorrect_pct=_pct(wrong, len(hyps)),
                   inexact_pct=_pct(inexact, len(hyps)))
    return out


def _pct(k: int, n: int) -> float:
    return 100.0 * k / n if n else 0.0


def _leftmost(item: str, summary: dict[str, Any]) -> str:
    """The leftmost local map of an item of ``summary`` (a hypothesis's frame)."""
    by_id = {h["id"]: h for h in summary["hypotheses"]}
    while item in by_id:
        item = by_id[item]["left"]
    return item


@dataclass
class RunResult:
    row: Row
    engine: Engine


def run_config(fleet: FleetInput, stages: dict[str, list[OccupancyGrid]], cfg: Config,
               steps: int, merger: LocalMerger, judge: Judge | None) -> RunResult:
    """ReMMerg over ``fleet`` with ``cfg``: the thesis's protocol, measured."""
    eng = Engine(cfg.params(), merger)
    n_stages = max(len(s) for s in stages.values())
    hits0, miss0 = getattr(merger, "hits", 0), getattr(merger, "misses", 0)
    log: list[tuple[int, Event]] = []
    t0 = time.perf_counter()
    for k in range(n_stages):
        for name, st in stages.items():
            eng.update_map(name, st[min(k, len(st) - 1)], k)
        for _ in range(steps):
            log.extend((k, e) for e in eng.iterate())
    seconds = time.perf_counter() - t0
    m = measures(log, n_stages - 1, eng.summary(), len(stages), judge)
    row = Row(fleet.name, cfg.d_max, cfg.threshold, cfg.hset, len(stages),
              m["largest_pct"], m["incorrect_pct"], m["rejected_pct"], m["early_kept_pct"],
              seconds, cfg.variant, cfg.merger, cfg.role, m["largest"], m["accepted"], m["rejected"],
              m["early_kept"], m["final_hypotheses"], m["incorrect"], m["inexact_pct"],
              getattr(merger, "misses", 0) - miss0, getattr(merger, "hits", 0) - hits0)
    return RunResult(row, eng)


@dataclass
class Job:
    """The runs of one fleet that share ``d_max`` (one process, one memo per merger)."""

    fleet: FleetInput
    configs: list[Config]
    steps: int
    out: Path | None = None
    analyse: Config | None = None
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class JobResult:
    rows: list[Row]
    analysis: dict[str, Any] | None = None
    pictures: list[str] = field(default_factory=list)


def run_job(job: Job) -> JobResult:
    """Every configuration of ``job`` in turn, sharing local merges (see the module
    doc); then, for the configuration to analyse, the full hypothesis set and the
    picture of its global map beside the truth."""
    from .experiments_analysis import analyse_fleet, global_vs_truth

    stages = job.fleet.stages()
    finals = {r: s[-1] for r, s in stages.items()}
    judge = None
    if job.fleet.truth is not None:
        from remmerg.tools.dataset import Fleet

        judge = Judge(Fleet(finals, job.fleet.truth, stages), *INEXACT)
    memos: dict[str, MemoMerger] = {}
    done: dict[EngineParams, Row] = {}
    out = JobResult([])
    for cfg in job.configs:
        params = cfg.params()
        if params in done:  # the same engine parameters: the same run
            first = done[params]
            out.rows.append(replace(first, threshold=cfg.threshold, hset=cfg.hset, dmax=cfg.d_max,
                                    variant=cfg.variant, merger=cfg.merger, role=cfg.role,
                                    seconds=0.0,
                                    local_merges=0, cached_merges=0,
                                    same_as=f"{first.role} {first.variant or 'project rule'} "
                                            f"{first.dmax}/{first.threshold:g}/{first.hset}"))
            continue
        memo = memos.setdefault(params.merger, MemoMerger(get_merger(params.merger)))
        res = run_config(job.fleet, stages, cfg, job.steps, memo, judge)
        done[params] = res.row
        out.rows.append(res.row)
        if job.analyse is not None and cfg == job.analyse:
            out.analysis = analyse_fleet(job.fleet.name, finals, cfg, memo, judge, res.engine)
            if job.out is not None:
                out.pictures.append(global_vs_truth(job.fleet, finals, res.engine, job.out))
    return out


def check_maps(fleet: FleetInput) -> None:
    """Read one stage of every robot now, so that a bad map fails before the sweep."""
    for r, ps in fleet.robots.items():
        try:
            read_map(ps[-1])
        except MapFormatError as exc:
            raise UsageError(f"{fleet.path}/{r}: {exc}") from None


def finite(v: float | None) -> float | None:
    return v if v is None or math.isfinite(v) else None

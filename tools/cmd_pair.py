"""``remmerg pair A.yaml B.yaml``: local map merging of two maps.

Proposes up to ``--hset`` rigid transforms placing map B in map A's world frame
(``p_A = R(yaw) p_B + (x, y)``, metres and radians), each scored by EvaLIM, best
first. The best is accepted when its score reaches ``--threshold`` and the
project's acceptance guards (:mod:`remmerg.acceptance`, the same rule as the
engine's) do not refuse it: no distinct placement scoring within ``--ambiguity``
of it, an overlap of at least ``--accept-overlap`` of the smaller map, shared
walls that pin the placement in every direction (``--min-constraint``), and at
least ``--min-shared-walls`` metres of wall to rest on. ``--ambiguity 0
--accept-overlap 0 --min-constraint 0 --min-shared-walls 0`` is the thesis's bare
threshold.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from remmerg.tools.common import (
    D_MAX_HELP,
    ArgumentParser,
    UsageError,
    add_guard_options,
    check_guard_options,
    check_map_file,
    cli_entry,
    print_json,
)
from remmerg.tools.second_opinion import ahead

from remmerg.local_merging.acceptance import AcceptRule, Verdict, judge
from remmerg.local_merging.evalim import DEFAULT_D_MAX
from remmerg.local_merging.local_merger import (
    DEFAULT_HSET,
    DEFAULT_THRESHOLD,
    MergeOptions,
    MergeResult,
    available_mergers,
    get_merger,
)
from remmerg.maps.mapio import read_map

PROG = "remmerg pair"


def default_merger() -> str:
    """``auto`` once several mergers exist (CLI contract), else ``hough``."""
    names = available_mergers()
    return "auto" if "auto" in names else "hough"


@dataclass(frozen=True)
class PairConfig:
    """What ``remmerg pair`` does."""

    map_a: Path
    map_b: Path
    hset: int = DEFAULT_HSET
    d_max: int = DEFAULT_D_MAX
    threshold: float = DEFAULT_THRESHOLD
    merger: str = "hough"
    time_budget: float | None = None
    json: bool = False
    quiet: bool = False
    ambiguity: float = AcceptRule().ambiguity
    accept_overlap: float = AcceptRule().accept_overlap
    min_constraint: float = AcceptRule().min_constraint
    ambiguity_ratio: float = AcceptRule().ambiguity_ratio
    decisive_floor: float = AcceptRule().decisive_floor
    min_shared_walls: float = AcceptRule().min_shared_walls

    def rule(self) -> AcceptRule:
        return AcceptRule(threshold=self.threshold, ambiguity=self.ambiguity,
                          accept_overlap=self.accept_overlap, min_constraint=self.min_constraint,
                          ambiguity_ratio=self.ambiguity_ratio,
                          decisive_floor=self.decisive_floor,
                          min_shared_walls=self.min_shared_walls)


def build_parser() -> argparse.ArgumentParser:
    names = available_mergers()
    p = ArgumentParser(
        prog=PROG,
        description=(
            "Local map merging of two occupancy-grid maps with unknown relative pose.\n"
            "Proposes up to HSET rigid transforms placing map B in map A's frame,\n"
            "p_A = R(yaw) p_B + (x, y) (metres, radians; frames from the YAML origins),\n"
            "each scored by EvaLIM (1 = the maps agree wherever both are known), best\n"
            "first. The best is accepted when its score reaches the threshold and no\n"
            "acceptance guard refuses it: a distinct placement (other candidates, the\n"
            "half-turn, shifts by the map's repeat period) scoring within AMBIGUITY of\n"
            "it, an overlap below ACCEPT_OVERLAP of the smaller map, or shared walls\n"
            "that all run one way (a corridor: constraint below MIN_CONSTRAINT), or\n"
            "less than MIN_SHARED_WALLS metres of wall to rest on. This is the engine's\n"
            "rule; --ambiguity 0 --accept-overlap 0 --min-constraint 0\n"
            "--min-shared-walls 0 is the thesis's bare threshold.\n\n"
            "Mergers: hough (Carpin's Hough spectrum, the thesis's), the others the\n"
            "project has, and auto (every merger's candidates pooled, EvaLIM decides)."),
        epilog=(
            "example: remmerg pair robot0.yaml robot1.yaml --json\n"
            'JSON: {"accepted": bool, "best": {"x","y","yaw","score"} | null,\n'
            '       "candidates": [{"x","y","yaw","score"}, ...]}   (best first, <= hset)\n'
            "exit status: 0 ok (accepted or not), 2 bad usage or unreadable map, "
            "1 internal error\n"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("map_a", metavar="A.yaml", type=Path, help="map A (ROS map_server YAML)")
    p.add_argument("map_b", metavar="B.yaml", type=Path, help="map B, placed into A's frame")
    p.add_argument("--hset", type=int, default=DEFAULT_HSET, metavar="N",
                   help=f"candidates to return, at most (default {DEFAULT_HSET})")
    p.add_argument("--dmax", type=int, default=DEFAULT_D_MAX, metavar="D",
                   help=f"{D_MAX_HELP} (default {DEFAULT_D_MAX})")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, metavar="H",
                   help=f"accept when the best score is >= H, in [0, 1] (default {DEFAULT_THRESHOLD})")
    add_guard_options(p)
    p.add_argument("--merger", default=None, metavar="NAME",
                   help=f"local merger: {', '.join(names)} (default {default_merger()})")
    p.add_argument("--time-budget", type=float, default=None, metavar="S",
                   help="soft wall-clock budget in seconds for the search (default none)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages on stderr")
    return p


def parse_config(argv: list[str] | None) -> PairConfig:
    a = build_parser().parse_args(argv)
    if a.hset < 1:
        raise UsageError(f"--hset must be >= 1, got {a.hset}")
    if a.dmax < 0:
        raise UsageError(f"--dmax must be >= 0, got {a.dmax}")
    if not (math.isfinite(a.threshold) and 0.0 <= a.threshold <= 1.0):
        raise UsageError(f"--threshold must lie in [0, 1], got {a.threshold}")
    if a.time_budget is not None and not (math.isfinite(a.time_budget) and a.time_budget > 0):
        raise UsageError(f"--time-budget must be a positive number of seconds, got {a.time_budget}")
    check_guard_options(a)
    merger = a.merger or default_merger()
    if merger not in available_mergers():
        raise UsageError(f"unknown merger {merger!r}; available: {', '.join(available_mergers())}")
    return PairConfig(a.map_a, a.map_b, a.hset, a.dmax, a.threshold, merger, a.time_budget,
                      a.json, a.quiet, a.ambiguity, a.accept_overlap, a.min_constraint,
                      a.ambiguity_ratio, a.decisive_floor, a.min_shared_walls)


def run(config: PairConfig) -> tuple[MergeResult, Verdict]:
    """Read both maps, run the local merger and apply the acceptance rule."""
    def say(msg: str) -> None:
        if not config.quiet:
            print(f"{PROG}: {msg}", file=sys.stderr, flush=True)

    # Frozen: the mergers and the rule then share each map's tri-state view.
    a = read_map(check_map_file(config.map_a), require_known=True).freeze()
    b = read_map(check_map_file(config.map_b), require_known=True).freeze()
    say(f"A {config.map_a.name} {a.shape[1]}x{a.shape[0]} cells @ {a.resolution} m; "
        f"B {config.map_b.name} {b.shape[1]}x{b.shape[0]} cells @ {b.resolution} m; "
        f"merger {config.merger}")
    opts = MergeOptions(hset=config.hset, d_max=config.d_max, threshold=config.threshold,
                        time_budget=config.time_budget)
    start = time.perf_counter()
    rule = config.rule()
    # The rule's second opinions (Hough when another merger wins) start now, on a
    # second core, instead of after the first merger: same verdict, less wall time.
    second = [n for n in rule.rival_mergers if n != config.merger] \
        if rule.ambiguity > 0 and os.environ.get("REMMERG_PAIR_AHEAD", "1") != "0" else []
    with ahead(second, a, b, opts):
        result = get_merger(config.merger).propose(a, b, (), opts)
        say(f"{len(result.candidates)} candidates in {time.perf_counter() - start:.2f} s"
            + (f" ({result.reason})" if result.reason else ""))
        verdict = judge(a, b, result, rule, options=opts)
    if result:
        say(verdict.reason)
    return result, verdict


def to_json(result: MergeResult, verdict: Verdict) -> dict[str, Any]:
    """The contract's object: accepted, best (or null), candidates."""
    best = result.best
    return {
        "accepted": verdict.accepted,
        "best": best.as_dict() if best is not None else None,
        "candidates": [c.as_dict() for c in result.candidates],
    }


def format_result(result: MergeResult, verdict: Verdict) -> str:
    """A readable table of the candidates."""
    if not result:
        return f"no match: {result.reason or 'no candidate found'}"
    lines = [f"{'#':>3}  {'x (m)':>9}  {'y (m)':>9}  {'yaw (deg)':>9}  {'score':>6}  merger"]
    for i, c in enumerate(result.candidates):
        t = c.transform
        lines.append(f"{i:>3}  {t.x:9.3f}  {t.y:9.3f}  {math.degrees(t.yaw):9.2f}  "
                     f"{c.score:6.4f}  {c.merger}")
    said = "accepted" if verdict.accepted else "not accepted"
    lines.append(f"best {said} at threshold {verdict.threshold}: {verdict.reason}")
    return "\n".join(lines)


@cli_entry(PROG)
def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    import cv2

    # OpenCV on the calling thread: the second opinion's thread is the parallel
    # part, and OpenCV's own pool only adds CPU time on a busy machine (the
    # results do not depend on it). Restored for in-process callers.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        result, verdict = run(config)
    finally:
        cv2.setNumThreads(threads)
    if config.json:
        print_json(to_json(result, verdict))
    else:
        print(format_result(result, verdict))
    return 0


if __name__ == "__main__":
    sys.exit(main())

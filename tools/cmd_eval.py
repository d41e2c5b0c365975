"""``remmerg eval A.yaml B.yaml --x X --y Y --yaw YAW``: EvaLIM score of one transform.

The transform places map B in map A's world frame: ``p_A = R(yaw) p_B + (x, y)``,
metres and radians, both frames given by the maps' YAML origins.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from remmerg.tools.common import (
    D_MAX_HELP,
    ArgumentParser,
    UsageError,
    check_map_file,
    cli_entry,
    print_json,
)

from remmerg.local_merging.evalim import (
    DEFAULT_D_MAX,
    DEFAULT_MIN_OVERLAP,
    DEFAULT_MIN_OVERLAP_FRACTION,
    DEFAULT_W_OCC,
    EvalResult,
    evalim,
)
from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D

PROG = "remmerg eval"


@dataclass(frozen=True)
class EvalConfig:
    """What ``remmerg eval`` evaluates."""

    map_a: Path
    map_b: Path
    transform: Rigid2D
    d_max: int = DEFAULT_D_MAX
    w_occ: float = DEFAULT_W_OCC
    min_overlap: int = DEFAULT_MIN_OVERLAP
    min_overlap_fraction: float = DEFAULT_MIN_OVERLAP_FRACTION
    json: bool = False


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description=(
            "EvaLIM score of placing map B into map A's frame by one given rigid transform\n"
            "p_A = R(yaw) p_B + (x, y) (metres, radians; frames from the maps' YAML origins).\n\n"
            "score = w_occ * s_occ + (1 - w_occ) * s_free, where s_occ (s_free) is the share of\n"
            "occupied (free) cells of each map, among those the other map knows, that find a\n"
            "cell of the same state within d_max cells in the other map (an unknown cell\n"
            "counts one step further), averaged over both directions."),
        epilog="example: remmerg eval a.yaml b.yaml --x 1.5 --y -0.2 --yaw 0.7854 --json\n"
               "exit status: 0 ok, 2 bad usage or unreadable map, 1 internal error\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("map_a", metavar="A.yaml", type=Path, help="map A (ROS map_server YAML)")
    p.add_argument("map_b", metavar="B.yaml", type=Path, help="map B, placed into A's frame")
    p.add_argument("--x", type=float, required=True, help="translation x in metres")
    p.add_argument("--y", type=float, required=True, help="translation y in metres")
    p.add_argument("--yaw", type=float, required=True, help="rotation in radians (counter-clockwise)")
    p.add_argument("--dmax", type=int, default=DEFAULT_D_MAX, metavar="D",
                   help=f"{D_MAX_HELP}; 0 compares cells directly (default {DEFAULT_D_MAX})")
    p.add_argument("--wocc", type=float, default=DEFAULT_W_OCC, metavar="W",
                   help=f"weight of the occupied similarity, in [0, 1] (default {DEFAULT_W_OCC})")
    p.add_argument("--min-overlap", type=int, default=DEFAULT_MIN_OVERLAP, metavar="N",
                   help=f"score 0 when fewer cells are known in both maps (default {DEFAULT_MIN_OVERLAP})")
    p.add_argument("--min-overlap-fraction", type=float, default=DEFAULT_MIN_OVERLAP_FRACTION,
                   metavar="F", help="... or fewer than this fraction of the smaller map's known "
                                     f"cells (default {DEFAULT_MIN_OVERLAP_FRACTION})")
    p.add_argument("--json", action="store_true",
                   help='print one JSON object {"score", "s_occ", "s_free", "overlap_cells"}')
    return p


def parse_config(argv: list[str] | None) -> EvalConfig:
    a = build_parser().parse_args(argv)
    for name in ("x", "y", "yaw", "wocc", "min_overlap_fraction"):
        if not math.isfinite(getattr(a, name)):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number")
    if a.dmax < 0:
        raise UsageError(f"--dmax must be >= 0, got {a.dmax}")
    if not 0.0 <= a.wocc <= 1.0:
        raise UsageError(f"--wocc must lie in [0, 1], got {a.wocc}")
    if a.min_overlap < 0 or not 0.0 <= a.min_overlap_fraction <= 1.0:
        raise UsageError("--min-overlap must be >= 0 and --min-overlap-fraction in [0, 1]")
    return EvalConfig(a.map_a, a.map_b, Rigid2D(a.x, a.y, a.yaw), a.dmax, a.wocc,
                      a.min_overlap, a.min_overlap_fraction, a.json)


def run(config: EvalConfig) -> EvalResult:
    """Read both maps and score the transform."""
    a = read_map(check_map_file(config.map_a), require_known=True)
    b = read_map(check_map_file(config.map_b), require_known=True)
    return evalim(a, b, config.transform, d_max=config.d_max, w_occ=config.w_occ,
                  min_overlap=config.min_overlap,
                  min_overlap_fraction=config.min_overlap_fraction)


def format_result(r: EvalResult) -> str:
    """The one-line human form."""
    line = (f"score {r.score:.4f}  s_occ {r.s_occ:.4f}  s_free {r.s_free:.4f}  "
            f"overlap {r.overlap_cells} cells")
    return f"{line}  ({r.reason})" if r.reason else line


@cli_entry(PROG)
def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    result = run(config)
    if config.json:
        print_json({**result.as_dict(), "reason": result.reason})
    else:
        print(format_result(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

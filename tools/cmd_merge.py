"""``remmerg merge INPUT...``: offline global map merging (ReMMerg) over a fleet.

Each INPUT is a map YAML (a robot's final map; robot id = the YAML stem) or a
directory of one robot's maps over time (its YAML files in name order are the
stages; robot id = the directory name). Stage k of every robot is fed together
(a robot with fewer stages keeps its last one), then ``--steps`` engine
iterations run. An INPUT may also be a ROS bag (rosbag2 directory, ``.mcap``,
``.db3``, ROS 1 ``.bag``): each OccupancyGrid topic is one robot, its messages in
time order its stages (``remmerg.maps.rosbag``). Prints the hypothesis tree (CLI_CONTRACT), optionally writes
every root's global map and the merge log.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from remmerg.tools.apart import Refusal, kept_apart, refusal_of
from remmerg.tools.common import (
    D_MAX_HELP,
    ArgumentParser,
    UsageError,
    add_guard_options,
    check_guard_options,
    check_out_dir,
    cli_entry,
    print_json,
    progress,
    write_trinary,
)

from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.local_merging.evalim import DEFAULT_D_MAX
from remmerg.local_merging.local_merger import DEFAULT_HSET, DEFAULT_THRESHOLD, available_mergers
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import map_id, read_map
from remmerg.maps.render import render_roots

PROG = "remmerg merge"
YAML_SUFFIXES = (".yaml", ".yml")


def default_merger() -> str:
    """``auto`` when registered (CLI contract), else ``hough``."""
    return "auto" if "auto" in available_mergers() else "hough"


@dataclass(frozen=True)
class RobotInput:
    """One robot: its id and its stages (YAML paths, oldest first).

    A robot from a bag has its stages already read: ``grids`` (then ``stages`` holds the
    bag's path once per stage, for messages naming the input).
    """

    robot: str
    stages: tuple[Path, ...]
    grids: tuple[OccupancyGrid, ...] | None = None

    def stage(self, k: int) -> OccupancyGrid:
        """Stage ``k``'s map (read from its file, or from the bag)."""
        return self.grids[k] if self.grids is not None else read_map(self.stages[k])


@dataclass(frozen=True)
class MergeConfig:
    """What ``remmerg merge`` does."""

    robots: tuple[RobotInput, ...]
    steps: int = 10
    params: EngineParams = EngineParams()
    out: Path | None = None
    log: bool = False
    json: bool = False
    quiet: bool = False


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description=(
            "Offline global map merging (ReMMerg) over a fleet's local maps.\n"
            "Builds a hypothesis tree: every merge is a hypothesis <A, B, T>, re-checked\n"
            "as the maps grow; one that stops holding is deleted and remembered as\n"
            "rejected, and no robot's data is lost. INPUT is a map YAML (a robot's final\n"
            "map), a directory of one robot's maps over time (YAMLs in name order), or a\n"
            "ROS bag whose OccupancyGrid topics are robots (/robot1/map -> robot1)."),
        epilog=(
            "example: remmerg merge fleet/r0 fleet/r1 fleet/r2 --out global --json\n"
            'JSON: {"hypotheses": [{"id","left","right","x","y","yaw","score"}, ...],\n'
            '       "roots": [...], "rejected": [{"left","right","x","y","yaw","score"}, ...],\n'
            '       "maps": {"MAP": {"root","x","y","yaw"}}, "largest": int}\n'
            "exit status: 0 ok, 2 bad usage or unreadable map, 1 internal error\n"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("inputs", nargs="+", type=Path, metavar="INPUT",
                   help="a map YAML, a directory of one robot's stage YAMLs, or a ROS bag "
                        "(rosbag2 directory, .mcap, .db3, ROS 1 .bag): each OccupancyGrid "
                        "topic is one robot, its messages its stages")
    p.add_argument("--topics", default=None, metavar="REGEX",
                   help="bags: keep the OccupancyGrid topics matching REGEX only")
    p.add_argument("--steps", type=int, default=10, metavar="N",
                   help="merging iterations after each stage (default 10)")
    p.add_argument("--hset", type=int, default=DEFAULT_HSET, metavar="N",
                   help=f"candidates per local merge (default {DEFAULT_HSET})")
    p.add_argument("--dmax", type=int, default=DEFAULT_D_MAX, metavar="D",
                   help=f"{D_MAX_HELP} (default {DEFAULT_D_MAX})")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, metavar="H",
                   help=f"confirmation threshold hval_min in [0, 1] (default {DEFAULT_THRESHOLD})")
    p.add_argument("--adaptive", action=argparse.BooleanOptionalAction, default=True,
                   help="adaptive threshold: H - 0.002 (k - 2) for a merge of k maps, thesis "
                        "table 5.6 (default: on; --no-adaptive: the fixed H)")
    p.add_argument("--component-merging", action="store_true",
                   help="in a deadlock, try an item against the parts of another")
    p.add_argument("--part-merging", action=argparse.BooleanOptionalAction,
                   default=EngineParams().part_merging,
                   help="in a deadlock, merge two items through a pair of their maps that the "
                        "acceptance rule accepts as two lone maps (default: on; "
                        "--no-part-merging: items only as wholes, the thesis's way)")
    add_guard_options(p)
    p.add_argument("--recheck-guard", type=float, default=EngineParams().recheck_guard,
                   metavar="G", help="judge a passing hypothesis again by the acceptance rule "
                   "each time its maps grew by G of their known cells; an ambiguous one is "
                   f"dropped (default {EngineParams().recheck_guard}; 0: never, the thesis's rule)")
    p.add_argument("--t-max", type=float, default=None, metavar="S",
                   help="time per iteration for merging; attempts = S / mean merge time, "
                        "clamped to [n-1, n(n-1)/2] (default: n-1 attempts)")
    p.add_argument("--seed", type=int, default=0, help="seed of the tie-breaks (default 0)")
    p.add_argument("--merger", default=None, metavar="NAME",
                   help=f"local merger: {', '.join(available_mergers())} "
                        f"(default {default_merger()})")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write every root's global map as DIR/ROOT_ID.yaml + .pgm")
    p.add_argument("--log", action="store_true", help="print the merge log on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return p


def _refuse_final_dir(path: Path, stages: tuple[Path, ...] | list[Path]) -> None:
    """``DIR/final`` of a fleet (``remmerg sim``) holds several robots' final maps, not one
    robot's stages: merging it as one robot would silently give a one-map answer."""
    robots = [p.stem for p in stages if (path.parent / p.stem).is_dir()]
    if len(robots) >= 2 or (path.name == "final" and (path.parent / "truth.json").is_file()):
        raise UsageError(f"{path}: holds the final maps of several robots "
                         f"({', '.join(p.stem for p in stages[:3])}, ...), not one robot's "
                         f"stages; give them as files ({path}/*.yaml) or give the staged "
                         f"directories ({path.parent}/ROBOT)")


def robot_input(path: Path) -> RobotInput:
    """The robot and stages an INPUT stands for."""
    if path.is_dir():
        stages = sorted((p for p in path.iterdir() if p.suffix.lower() in YAML_SUFFIXES
                         and p.is_file()), key=lambda p: p.name)
        if not stages:
            raise UsageError(f"{path}: directory holds no map YAML")
        _refuse_final_dir(path, stages)
        return RobotInput(path.resolve().name, tuple(stages))
    if not path.exists():
        raise UsageError(f"{path}: no such file or directory")
    if path.suffix.lower() not in YAML_SUFFIXES:
        raise UsageError(f"{path}: not a map YAML (expected .yaml) or a directory")
    return RobotInput(map_id(path), (path,))


def robot_inputs(path: Path, *, topics: str | None = None) -> list[RobotInput]:
    """The robots an INPUT stands for: one, or every OccupancyGrid topic of a ROS bag."""
    from remmerg.maps.rosbag import is_bag, read_bag

    if not is_bag(path):
        return [robot_input(path)]
    return [RobotInput(b.robot, (path,) * len(b.stages), b.stages)
            for b in read_bag(path, topics=topics)]


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise UsageError(msg)


def parse_config(argv: list[str] | None) -> MergeConfig:
    a = build_parser().parse_args(argv)
    _check(a.steps >= 0, f"--steps must be >= 0, got {a.steps}")
    _check(a.hset >= 1, f"--hset must be >= 1, got {a.hset}")
    _check(a.dmax >= 0, f"--dmax must be >= 0, got {a.dmax}")
    _check(math.isfinite(a.threshold) and 0.0 <= a.threshold <= 1.0,
           f"--threshold must lie in [0, 1], got {a.threshold}")
    _check(a.t_max is None or (math.isfinite(a.t_max) and a.t_max > 0),
           f"--t-max must be a positive number of seconds, got {a.t_max}")
    check_guard_options(a)
    _check(math.isfinite(a.recheck_guard) and a.recheck_guard >= 0,
           f"--recheck-guard must be >= 0, got {a.recheck_guard}")
    merger = a.merger or default_merger()
    _check(merger in available_mergers(),
           f"unknown merger {merger!r}; available: {', '.join(available_mergers())}")
    check_out_dir(a.out)  # before the merging, not after it
    given = [(r, p) for p in a.inputs for r in robot_inputs(p, topics=a.topics)]
    robots = tuple(r for r, _ in given)
    seen: dict[str, Path] = {}
    for r, p in given:
        _check(r.robot not in seen, f"{p}: robot id {r.robot!r} also given by {seen.get(r.robot)}")
        _check(not r.robot.startswith("h-"), f"{p}: map ids may not start with 'h-'")
        seen[r.robot] = p
    params = EngineParams(hset=a.hset, d_max=a.dmax, threshold=a.threshold, adaptive=a.adaptive,
                          component_merging=a.component_merging,
                          part_merging=a.part_merging, t_max=a.t_max,
                          merger=merger, seed=a.seed, ambiguity=a.ambiguity,
                          accept_overlap=a.accept_overlap, min_constraint=a.min_constraint,
                          recheck_guard=a.recheck_guard, ambiguity_ratio=a.ambiguity_ratio,
                          decisive_floor=a.decisive_floor,
                          min_shared_walls=a.min_shared_walls)
    return MergeConfig(robots, a.steps, params, a.out, a.log, a.json, a.quiet)


def final_maps(robots: tuple[RobotInput, ...], *, quiet: bool = False) -> dict[str, OccupancyGrid]:
    """Every robot's last map, read before any merging so that bad input fails at once.

    A final map that knows no cell is valid input (it stays its own root), but it is
    most likely a mistake: one warning line names it.
    """
    out: dict[str, OccupancyGrid] = {}
    for r in robots:
        path = r.stages[-1]
        out[r.robot] = r.stage(len(r.stages) - 1)
        if out[r.robot].known_count() == 0 and not quiet:
            which = f" (the last stage of {r.robot})" if len(r.stages) > 1 else ""
            print(f"{PROG}: warning: {path}: map has no known (occupied or free) cell{which}; "
                  "it stays its own root", file=sys.stderr)
    return out


def run(config: MergeConfig, engine: Engine | None = None,
        refusals: list[Refusal] | None = None) -> Engine:
    """Feed the stages and iterate; returns the engine (``engine.summary()`` is the output).
    The placements the rule refused are appended to ``refusals`` when given."""
    eng = engine if engine is not None else Engine(config.params)
    n_stages = max(len(r.stages) for r in config.robots)
    last = final_maps(config.robots, quiet=config.quiet)
    total = n_stages * config.steps
    ticks = iter(progress(range(total), total=total, desc=PROG,
                          enabled=False if config.quiet or config.log else None))  # the log shows progress
    for k in range(n_stages):
        for r in config.robots:
            if k < len(r.stages):
                # An early stage may be empty (a robot that just started): allowed.
                final = k == len(r.stages) - 1
                eng.update_map(r.robot, last[r.robot] if final else r.stage(k), k)
        for _ in range(config.steps):
            next(ticks, None)
            for ev in eng.iterate():
                if config.log:
                    print(ev.line(), file=sys.stderr, flush=True)
                if refusals is not None and (refused := refusal_of(eng, ev)) is not None:
                    refusals.append(refused)
    for _ in ticks:  # let the bar finish
        pass
    return eng


def write_globals(eng: Engine, summary: dict[str, Any], out: Path) -> list[Path]:
    """Write every root's global map as OUT/ROOT_ID.yaml (+ .pgm)."""
    out.mkdir(parents=True, exist_ok=True)
    # Standard map_saver files (0 / 254 / 205, default thresholds), whatever the
    # thresholds of the input maps were.
    return [write_trinary(g, out / f"{root}.yaml") for root, g in render_roots(summary, eng.grids).items()]


def describe(summary: dict[str, Any], refusals: list[Refusal] | tuple[Refusal, ...] = ()) -> str:
    """A short human-readable account of the tree: its roots and their maps, and
    for every two roots that stay apart the closest call the rule refused between
    their maps (see :func:`kept_apart`)."""
    n_maps = len(summary["maps"])
    lines = [f"{len(summary['roots'])} root(s) over {n_maps} map(s); largest holds "
             f"{summary['largest']}; {len(summary['hypotheses'])} hypotheses, "
             f"{len(summary['rejected'])} rejected"]
    for root in summary["roots"]:
        members = sorted(m for m, p in summary["maps"].items() if p["root"] == root)
        lines.append(f"  {root}: {' '.join(members)}")
    apart = kept_apart(summary, refusals)
    if apart:
        lines.append("kept apart (the closest refused placement between two roots):")
        lines += [f"  {a} | {b}: {r.score:.3f}, {r.reason}" for a, b, r in apart]
    return "\n".join(lines)


@cli_entry(PROG)
def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    refusals: list[Refusal] = []
    eng = run(config, refusals=refusals)
    summary = eng.summary()
    if config.out is not None:
        written = write_globals(eng, summary, config.out)
        if not config.quiet:
            print(f"{PROG}: wrote {len(written)} global map(s) to {config.out}", file=sys.stderr)
    if config.json:
        print_json(summary)
    else:
        print(describe(summary, refusals))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Test fleets from a map: simulated robots map it, each in its own frame, with ground truth.

``remmerg dataset WORLD.yaml --robots N --seed K --out DIR`` writes the layout of
``remmerg sim`` (CLI_CONTRACT.md)::

    DIR/final/ROBOT.yaml (+ .pgm)     each robot's final map, in its own frame
    DIR/ROBOT/stage_00.yaml ...       growing snapshots
    DIR/truth.json                    {"world": ..., "maps": {ROBOT: {x, y, yaw}}, ...}

Robots start near one random deployment point (so their areas overlap), explore
like a Roomba with a short range sensor (default) or bumper only, and integrate
drifting odometry. Each map frame is the robot's odometry frame placed under a
random rigid transform (any yaw, metres of shift), so no two maps share a frame
and truth.json gives ``p_world = R(yaw) p_map + (x, y)`` for each.

From Python: ``make_fleet(world, n, seed=..., duration=..., stages=...)`` returns a
:class:`Fleet` in memory; ``write_fleet`` stores it, ``load_fleet(DIR)`` reads it back.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from remmerg.errors import MapFormatError
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import read_map, write_map
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.sim import OdometryNoise, RangeSensor, SimRobot
from remmerg.robot_side.world import World, generate_rooms, start_poses

from .common import (
    ArgumentParser,
    UsageError,
    check_map_file,
    check_out_dir,
    cli_entry,
    print_json,
    progress,
    write_trinary,
)

__all__ = ["Fleet", "make_fleet", "write_fleet", "load_fleet", "load_world", "is_generated",
           "robot_names",
           "main", "run"]

#: Fleet-size limit of the commands (start poses are placed in O(n^2); the engine's
#: pairs grow as n^2 too). ``make_fleet`` itself takes any size.
MAX_ROBOTS = 256

#: Dataset defaults: a lidar-like sensor of a few metres, a 10 Hz control loop.
DATASET_RATE = 10.0
DATASET_SENSOR = RangeSensor(max_range=3.5, beams=180, rate=5.0, sigma=0.01)


@dataclass
class Fleet:
    """A fleet's local maps, their true frames, and their stages.

    ``truth[r]`` is the pose of robot r's map frame in the world frame
    (``p_world = truth[r].apply(p_map)``); the true transform placing B in A's frame
    is ``truth[A].inverse() @ truth[B]``.
    """

    maps: dict[str, OccupancyGrid]
    truth: dict[str, Rigid2D]
    stages: dict[str, list[OccupancyGrid]]
    world: OccupancyGrid | None = None
    world_path: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def relative(self, a: str, b: str) -> Rigid2D:
        """True transform of map ``b``'s frame into map ``a``'s."""
        return self.truth[a].inverse() @ self.truth[b]

    def load_world(self) -> OccupancyGrid:
        """The world grid (read from ``world_path`` when not in memory)."""
        if self.world is None:
            if self.world_path is None:
                raise MapFormatError("the fleet has no world map")
            self.world = read_map(self.world_path)
        return self.world


@dataclass(frozen=True)
class RobotProfile:
    """One kind of robot in a mixed fleet: its range sensor, map resolution
    (None: the world's) and odometry."""

    sensor: RangeSensor
    resolution: float | None = None
    noise: OdometryNoise = field(default_factory=OdometryNoise)


#: A fleet mixing sensors, ranges, noise levels and resolutions: a short-range
#: sensor (the dataset default), a noisier 8 m lidar, and a 6 m sensor mapping at
#: 0.1 m with worse odometry and rarer absolute fixes.
LIDAR_PROFILE = RobotProfile(RangeSensor(max_range=8.0, beams=360, rate=5.0, sigma=0.03))

MIXED_PROFILES = (
    RobotProfile(DATASET_SENSOR),
    LIDAR_PROFILE,
    RobotProfile(RangeSensor(max_range=6.0, beams=240, rate=5.0, sigma=0.02), 0.1,
                 OdometryNoise(scale_sigma=0.003, base_sigma=0.003, wheel_sigma=0.003,
                               glyph_interval=10.0)),
)


def robot_names(n: int) -> list[str]:
    """``robot00``, ``robot01``, ...: ids that sort in robot order."""
    return [f"robot{i:02d}" for i in range(n)]


def _random_frame(rng: np.random.Generator, shift: float) -> Rigid2D:
    x, y = rng.uniform(-shift, shift, 2)
    return Rigid2D(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))


def _run(robots: dict[str, SimRobot], duration: float, stages: int, rate: float,
         on_progress: Callable[[float], None] | None,
         on_stage: Callable[[int, str, OccupancyGrid], None] | None = None,
         ) -> dict[str, list[OccupancyGrid]]:
    """Step all robots together; snapshot their maps at ``stages`` equal time steps
    (handed to ``on_stage`` instead, when given: only the last one is kept)."""
    snapshots: dict[str, list[OccupancyGrid]] = {n: [] for n in robots}
    steps = max(1, int(round(duration * rate)))
    stage_at: dict[int, int] = {}  # step -> snapshots taken there (several if steps < stages)
    for k in range(stages):
        i = max(1, int(round(steps * (k + 1) / stages)))
        stage_at[i] = stage_at.get(i, 0) + 1
    per_second = max(1, int(round(rate)))
    dt = 1.0 / rate
    taken = 0
    for i in range(1, steps + 1):
        for r in robots.values():
            r.step(dt)
        for _ in range(stage_at.get(i, 0)):
            for n, r in robots.items():
                if on_stage is None:
                    snapshots[n].append(r.map)
                else:
                    snapshots[n] = [r.map]
                    on_stage(taken, n, snapshots[n][0])
            taken += 1
        if on_progress is not None and (i % per_second == 0 or i == steps):
            on_progress(i / steps)
    return snapshots


def make_fleet(world: OccupancyGrid, n_robots: int, *, seed: int, duration: float = 300.0,
               stages: int = 5, sensor: str = "range", resolution: float | None = None,
               rate: float = DATASET_RATE, spread: float | None = None,
               noise: OdometryNoise | None = None, range_sensor: RangeSensor | None = None,
               frame_shift: float = 10.0, profiles: Sequence[RobotProfile] | None = None,
               on_progress: Callable[[float], None] | None = None,
               on_stage: Callable[[int, str, OccupancyGrid], None] | None = None) -> Fleet:
    """Simulate ``n_robots`` mapping ``world`` for ``duration`` seconds.

    Parameters
    ----------
    world
        The true map (occupied and unknown cells are walls).
    n_robots, seed
        Fleet size; the seed fixes everything (starts, frames, motion, noise).
    duration, stages
        Simulated seconds, and the number of growing snapshots kept per robot
        (the last one is the final map).
    sensor
        ``"range"`` (default, ``range_sensor``) or ``"bump"`` (thesis-faithful).
    resolution
        Map cell size; default the world's.
    rate
        Control / footprint rate in Hz (the thesis's robots ran at 50).
    spread
        Start poses within this many metres of one deployment point; default a
        quarter of the world's diagonal, at least 2 m.
    noise
        Odometry error model; default :class:`OdometryNoise` (glyph fixes every 5 s).
    frame_shift
        Each map frame is placed under a random transform with any yaw and up to
        this many metres of shift per axis.
    profiles
        Robots of different kinds: robot i gets ``profiles[i % len(profiles)]``
        (its range sensor, map resolution and odometry), overriding
        ``range_sensor``, ``resolution`` and ``noise``; a fleet that mixes sensors.
    on_progress
        Called with the fraction done after each simulated second.
    on_stage
        Called with (stage index, robot, map) for every snapshot, which the fleet then
        does not keep (its ``stages`` hold the final map only): long fleets written
        as they are simulated.
    """
    if n_robots < 1:
        raise ValueError(f"n_robots must be at least 1, got {n_robots}")
    if stages < 1 or duration <= 0:
        raise ValueError("stages must be >= 1 and duration > 0")
    w = World.from_grid(world)
    rng = np.random.default_rng(seed)
    if spread is None:
        h, wd = world.shape
        spread = max(2.0, 0.25 * math.hypot(h, wd) * world.resolution)
    starts = start_poses(w, n_robots, rng, spread=spread)
    names = robot_names(n_robots)
    frames = [_random_frame(rng, frame_shift) for _ in names]
    child_seeds = rng.integers(0, 2**31 - 1, n_robots)
    mix = list(profiles or [RobotProfile(range_sensor or DATASET_SENSOR, resolution,
                                         noise or OdometryNoise())])
    robots = [
        SimRobot(w, s, seed=int(cs), sensor=sensor,
                 resolution=mix[i % len(mix)].resolution or world.resolution,
                 rate=rate, noise=mix[i % len(mix)].noise,
                 range_sensor=mix[i % len(mix)].sensor, map_frame=f)
        for i, (s, f, cs) in enumerate(zip(starts, frames, child_seeds, strict=True))
    ]
    snapshots = _run(dict(zip(names, robots, strict=True)), duration, stages, rate, on_progress,
                     on_stage)
    return Fleet(
        maps={n: s[-1] for n, s in snapshots.items()},
        truth={n: r.map_to_world for n, r in zip(names, robots, strict=True)},
        stages=snapshots,
        world=world,
        meta={"robots": n_robots, "seed": seed, "duration": duration, "stages": stages,
              "sensor": sensor, "rate": rate,
              "starts": {n: s.as_dict() for n, s in zip(names, starts, strict=True)}},
    )


def write_fleet(fleet: Fleet, out: str | Path, *, world_ref: str | None = None) -> Path:
    """Write the CLI_CONTRACT layout under ``out``; returns the truth.json path."""
    root = Path(out)
    (root / "final").mkdir(parents=True, exist_ok=True)
    for name, grid in fleet.maps.items():
        write_trinary(grid, root / "final" / f"{name}.yaml")
        stage_dir = root / name
        stage_dir.mkdir(exist_ok=True)
        stages = fleet.stages.get(name, [])
        width = max(2, len(str(len(stages) - 1)))  # names sort in stage order past 99
        for k, g in enumerate(stages):
            write_trinary(g, stage_dir / f"stage_{k:0{width}d}.yaml")
    ref = world_ref if world_ref is not None else fleet.world_path
    doc: dict[str, Any] = {"world": ref, "maps": {n: t.as_dict() for n, t in fleet.truth.items()}}
    if fleet.world_path is not None:
        doc["world_path"] = str(Path(fleet.world_path).resolve())
    doc.update({k: v for k, v in fleet.meta.items() if k not in doc})
    path = root / "truth.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def _pose(d: Any, where: str) -> Rigid2D:
    try:
        return Rigid2D(float(d["x"]), float(d["y"]), float(d["yaw"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise MapFormatError(f"bad pose {where}: {exc}") from None


def load_fleet(directory: str | Path) -> Fleet:
    """Read a fleet written by ``remmerg sim`` / ``remmerg dataset`` (or :func:`write_fleet`)."""
    root = Path(directory)
    tpath = root / "truth.json"
    try:
        doc = json.loads(tpath.read_text())
    except FileNotFoundError:
        raise MapFormatError("no truth.json (not a fleet directory)", tpath) from None
    except json.JSONDecodeError as exc:
        raise MapFormatError(f"not JSON: {exc}", tpath) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("maps"), dict):
        raise MapFormatError('expected an object with a "maps" object', tpath)
    truth = {str(n): _pose(p, f"of {n!r} in {tpath}") for n, p in doc["maps"].items()}
    maps: dict[str, OccupancyGrid] = {}
    stages: dict[str, list[OccupancyGrid]] = {}
    for name in sorted(truth):
        maps[name] = read_map(root / "final" / f"{name}.yaml")
        stages[name] = [read_map(p) for p in sorted((root / name).glob("stage_*.yaml"))]
    world_path = None
    for cand in (doc.get("world_path"), doc.get("world")):
        if isinstance(cand, str):
            p = Path(cand)
            for full in ((p,) if p.is_absolute() else (root / p, p)):
                if full.is_file():
                    world_path = str(full)
                    break
        if world_path:
            break
    meta = {k: v for k, v in doc.items() if k not in ("maps", "world_path")}
    return Fleet(maps, truth, stages, world_path=world_path, meta=meta)


def is_generated(spec: str) -> bool:
    """True for a generated-world spec (``rooms:...`` or ``generated[:SEED]``)."""
    return spec.startswith("rooms:") or spec == "generated" or spec.startswith("generated:")


def load_world(spec: str, out: Path | None = None) -> tuple[OccupancyGrid, str]:
    """A world from a map YAML, or generated: ``rooms:SEED`` or ``rooms:SEED:ROWSxCOLS``.

    ``generated[:SEED]`` (the robot node's spelling) is ``rooms:SEED``.

    A generated world is written to ``out/world.yaml`` (when ``out`` is given) and
    referred to as ``world.yaml``. Returns (grid, the reference for truth.json).
    """
    if is_generated(spec) and spec.startswith("generated"):  # the robot node's spelling
        spec = "rooms:" + (spec.partition(":")[2] or "0")
    if spec.startswith("rooms:"):
        parts = spec.split(":")
        try:
            seed = int(parts[1])
            rows, cols = (int(v) for v in parts[2].lower().split("x")) if len(parts) > 2 else (2, 3)
            if len(parts) > 3 or rows < 1 or cols < 1:
                raise ValueError
        except (ValueError, IndexError):
            raise UsageError(f"bad generated world {spec!r}: use rooms:SEED or rooms:SEED:ROWSxCOLS") from None
        grid = generate_rooms(seed, rows=rows, cols=cols)
        if out is None:
            return grid, spec
        out.mkdir(parents=True, exist_ok=True)
        write_map(grid, out / "world.yaml")
        return grid, "world.yaml"
    return read_map(check_map_file(spec, "world map"), require_known=True), spec


def add_fleet_args(p: argparse.ArgumentParser, *, sensor: str, duration: float | None,
                   rate: float, resolution: float | None) -> None:
    """Options shared by ``remmerg sim`` and ``remmerg dataset``."""
    p.add_argument("world", metavar="WORLD", help="world map YAML, or rooms:SEED[:ROWSxCOLS]")
    p.add_argument("--robots", type=int, required=True, metavar="N",
                   help=f"number of robots, 1..{MAX_ROBOTS} (ids robot00, robot01, ...)")
    if duration is None:
        p.add_argument("--duration", type=float, required=True, metavar="S", help="simulated seconds")
    else:
        p.add_argument("--duration", type=float, default=duration, metavar="S",
                       help=f"simulated seconds (default {duration:g})")
    p.add_argument("--seed", type=int, default=0, metavar="K",
                   help="random seed: fixes starts, frames, motion, noise (default 0)")
    p.add_argument("--stages", type=int, default=5, metavar="M", help="growing snapshots per robot (default 5)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="output directory: DIR/final/ROBOT.yaml, DIR/ROBOT/stage_KK.yaml, "
                        "DIR/truth.json")
    p.add_argument("--sensor", choices=("bump", "range"), default=sensor,
                   help=f"bump (thesis) or range (short lidar) (default {sensor})")
    p.add_argument("--resolution", type=float, default=resolution, metavar="M",
                   help="map cell size in metres (default: "
                   + (f"{resolution:g})" if resolution else "the world's)"))
    p.add_argument("--rate", type=float, default=rate, metavar="HZ",
                   help=f"control and footprint-mapping rate in Hz (default {rate:g})")
    p.add_argument("--spread", type=float, default=None, metavar="M",
                   help="start all robots within this many metres of one point "
                        "(default: a quarter of the world's diagonal, at least 2)")
    p.add_argument("--no-glyphs", action="store_true",
                   help="no absolute (glyph) pose fixes: odometry drifts freely")
    p.add_argument("--odometry-noise", type=float, default=1.0, metavar="FACTOR",
                   help="scale the default odometry error sigmas (0: perfect wheels)")
    p.add_argument("--json", action="store_true",
                   help='print one JSON object {"out", "robots", "maps"} on stdout')


def _check(args: argparse.Namespace) -> None:
    if not 1 <= args.robots <= MAX_ROBOTS:
        raise UsageError(f"--robots must lie in [1, {MAX_ROBOTS}], got {args.robots}")
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.spread is not None and not (math.isfinite(args.spread) and args.spread > 0):
        raise UsageError(f"--spread must be a positive number of metres, got {args.spread}")
    if not 1 <= args.stages <= 1000:
        raise UsageError(f"--stages must lie in [1, 1000], got {args.stages}")
    if args.resolution is not None and not (math.isfinite(args.resolution) and args.resolution > 0):
        raise UsageError(f"--resolution must be positive, got {args.resolution}")
    if not (math.isfinite(args.odometry_noise) and args.odometry_noise >= 0):
        raise UsageError(f"--odometry-noise must be >= 0, got {args.odometry_noise}")
    if not 1.0 <= args.rate <= 1000.0:
        raise UsageError(f"--rate must lie in [1, 1000] Hz, got {args.rate}")


def run_fleet_command(args: argparse.Namespace, *, label: str,
                      range_sensor: RangeSensor | None = None) -> int:
    """Shared body of ``remmerg sim`` and ``remmerg dataset``."""
    _check(args)
    check_out_dir(args.out)  # before simulating, not after
    world, ref = load_world(args.world, args.out)
    bar = iter(progress(range(101), desc=label, total=101))
    done = [0]

    def tick(frac: float) -> None:
        while done[0] <= int(frac * 100):
            next(bar, None)
            done[0] += 1

    base, k = OdometryNoise(), args.odometry_noise
    noise = OdometryNoise(base.scale_sigma * k, base.base_sigma * k, base.wheel_sigma * k,
                          None if args.no_glyphs else base.glyph_interval, base.glyph_sigma)
    fleet = make_fleet(world, args.robots, seed=args.seed, duration=args.duration,
                       stages=args.stages, sensor=args.sensor, resolution=args.resolution,
                       rate=args.rate, spread=args.spread, noise=noise,
                       range_sensor=range_sensor, on_progress=tick)
    for _ in bar:  # finish the bar
        pass
    fleet.world_path = str(args.out / ref) if is_generated(args.world) else ref
    write_fleet(fleet, args.out, world_ref=ref)
    if args.json:
        print_json({"out": str(args.out), "robots": sorted(fleet.maps),
                    "maps": {n: t.as_dict() for n, t in fleet.truth.items()}})
    else:
        print(f"{label}: wrote {len(fleet.maps)} maps to {args.out}", file=sys.stderr)
    return 0


@dataclass(frozen=True)
class DatasetConfig:
    args: argparse.Namespace


def run(config: DatasetConfig) -> int:
    """Generate one dataset fleet."""
    return run_fleet_command(config.args, label="remmerg dataset")


@cli_entry("remmerg dataset")
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="remmerg dataset", description=(__doc__ or "").split("\n\n")[0] + "\n\nWrites the layout "
                       "of 'remmerg sim' (DIR/final/ROBOT.yaml, DIR/ROBOT/stage_KK.yaml, "
                       "DIR/truth.json);\nthe defaults make lidar-like maps at the world's "
                       "resolution, at 10 Hz.", formatter_class=argparse.RawDescriptionHelpFormatter)
    add_fleet_args(p, sensor="range", duration=300.0, rate=DATASET_RATE, resolution=None)
    args = p.parse_args(argv)
    return run(DatasetConfig(args))

"""Benchmarks of the simulator: speed (x real time), map quality, dataset generation time.

    tools/bench sim [--quick] [--figure docs/img/sim_room_map.png]

Tables (markdown) on stdout:
1. speed: N robots stepped together at the thesis's 50 Hz, as x real time;
2. quality: one robot maps a known room for 10 simulated minutes; EvaLIM of its
   map against the ground truth in the same frame (d_max 2), with and without
   glyph fixes, bump and range sensors;
3. datasets: seconds to make one fleet (4 robots, 300 s) from each shared map.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
from remmerg.tools.common import shared_maps

from remmerg.local_merging.evalim import evalim
from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid, warp_grid
from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.mapping import FilterParams
from remmerg.robot_side.sim import OdometryNoise, RangeSensor, SimRobot
from remmerg.robot_side.world import World, generate_rooms, start_poses

from ..dataset import make_fleet

MAPS = shared_maps()


def speed(n: int, sensor: str, duration: float, rate: float = 50.0) -> tuple[float, float]:
    """(simulated seconds per CPU second, per wall second) for ``n`` robots on one core."""
    w = World.from_grid(generate_rooms(0))
    starts = start_poses(w, n, np.random.default_rng(0))
    robots = [SimRobot(w, s, seed=i, sensor=sensor, rate=rate) for i, s in enumerate(starts)]
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(int(duration * rate)):
        for r in robots:
            r.step()
    return duration / (time.process_time() - c0), duration / (time.perf_counter() - t0)


def room_run(seed: int, sensor: str, glyphs: bool,
             free_rule: str = "decrease") -> tuple[float, SimRobot, OccupancyGrid]:
    """10 simulated minutes in a one-room world (0.1 m cells, thesis set-up)."""
    world = generate_rooms(seed, rows=1, cols=1, resolution=0.1, boxes=3)
    w = World.from_grid(world)
    start = start_poses(w, 1, np.random.default_rng(seed))[0]
    noise = OdometryNoise() if glyphs else OdometryNoise(glyph_interval=None)
    r = SimRobot(w, start, seed=seed, sensor=sensor, resolution=0.1, rate=50.0, noise=noise,
                 map_frame=Rigid2D(0.0, 0.0, 0.0), filter_params=FilterParams(free_rule=free_rule))
    r.run(600.0)
    return evalim(r.map, world, r.map_to_world.inverse(), d_max=2).score, r, world


def picture(robot: SimRobot, world: OccupancyGrid, path: Path, scale: int = 6) -> None:
    """The robot's map beside the true room in the same frame, with its path's end pose."""
    m = robot.map
    truth = warp_grid(world, robot.map_to_world.inverse(), m.lattice)

    a, b = _img(m, scale), _img(truth, scale)
    p = m.lattice.world_to_cell(np.array([robot.pose.x, robot.pose.y]))
    centre = (int((p[1] + 0.5) * scale), int((m.shape[0] - p[0] - 0.5) * scale))
    rad = int(robot.geometry.radius / m.resolution * scale)
    cv2.circle(a, centre, rad, (40, 40, 220), 2)
    tip = (int(centre[0] + rad * math.cos(robot.pose.yaw)), int(centre[1] - rad * math.sin(robot.pose.yaw)))
    cv2.line(a, centre, tip, (40, 40, 220), 2)
    gap = np.full((a.shape[0], 12, 3), 255, np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack([a, gap, b]))


def _img(g: OccupancyGrid, scale: int) -> np.ndarray:
    s = g.states()[::-1]
    im = np.full(s.shape + (3,), 160, np.uint8)
    im[s == FREE] = 255
    im[s == OCCUPIED] = 0
    return cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def fleet_picture(path: Path, scale: int = 2) -> None:
    """Four robots' range maps of ``rooms:2``, each in its own frame, then all placed by truth."""
    world = generate_rooms(2)
    fleet = make_fleet(world, 4, seed=1, duration=300.0, stages=1)
    tiles = [_img(g, scale) for g in fleet.maps.values()]
    fused = np.zeros(world.shape, np.float32)
    for name, g in fleet.maps.items():
        fused += warp_grid(g, fleet.truth[name], world.lattice).logodds
    tiles.append(_img(world.with_logodds(fused), scale))
    h = max(t.shape[0] for t in tiles)
    row = [np.pad(t, ((0, h - t.shape[0]), (0, 12), (0, 0)), constant_values=255) for t in tiles]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack(row))


def speeds(dur: float) -> None:
    print("\n| robots | sensor | rate | x real time (CPU time) | x real time (wall) |\n"
          "|---|---|---|---|---|")
    for n, sensor in ((1, "bump"), (8, "bump"), (1, "range"), (8, "range")):
        cpu, wall = speed(n, sensor, dur)
        print(f"| {n} | {sensor} | 50 Hz | {cpu:.0f} | {wall:.0f} |", flush=True)


def quality(args: argparse.Namespace) -> None:
    seeds = range(3) if args.quick else range(8)
    print("\n| sensor | free update | glyph fixes | seeds | EvaLIM min | mean | max "
          "| occupied cells (mean) |\n|---|---|---|---|---|---|---|---|")
    best = None
    cases = (("bump", True, "decrease"), ("bump", False, "decrease"), ("bump", True, "bayes"),
             ("range", True, "decrease"))
    for sensor, glyphs, rule in cases:
        scores, occ = [], []
        for s in seeds:
            score, robot, world = room_run(s, sensor, glyphs, rule)
            scores.append(score)
            occ.append(int(np.count_nonzero(robot.map.states() == OCCUPIED)))
            if (sensor, glyphs, rule, s) == ("bump", True, "decrease", 0):
                best = (robot, world)
        print(f"| {sensor} | {rule} | {'every 5 s' if glyphs else 'none'} | {len(scores)} | "
              f"{min(scores):.3f} | {np.mean(scores):.3f} | {max(scores):.3f} | {np.mean(occ):.0f} |",
              flush=True)
    if args.figure is not None and best is not None:
        picture(*best, args.figure)


def datasets(duration: float, seeds: range = range(1)) -> None:
    """Time to make a fleet per shared map, and how much its robots' maps overlap."""
    for seed in seeds:
        _datasets(duration, seed)


def _datasets(duration: float, seed: int) -> None:
    print(f"\nseed {seed}")
    print(f"\n| map | cells | fleet (4 robots, {duration:g} s, range): CPU s | wall s "
          "| pairs with overlap >= 30% | EvaLIM of the true transform on them (mean, min) "
          "| of them >= 0.95 | maps vs world (min) |\n|---|---|---|---|---|---|---|---|")
    for yaml in sorted(MAPS.glob("*/*.yaml")):
        world = read_map(yaml)
        c0, t0 = time.process_time(), time.perf_counter()
        fleet = make_fleet(world, 4, seed=seed, duration=duration, stages=5)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        scores = []
        for a, b in itertools.combinations(sorted(fleet.maps), 2):
            ga, gb = fleet.maps[a], fleet.maps[b]
            r = evalim(ga, gb, fleet.relative(a, b), min_overlap=0, min_overlap_fraction=0.0)
            if r.overlap_cells >= 0.3 * min(ga.known_count(), gb.known_count()):
                scores.append(r.score)
        vs_world = min(evalim(g, world, fleet.truth[n].inverse()).score for n, g in fleet.maps.items())
        sc = f"{np.mean(scores):.3f}, {min(scores):.3f}" if scores else "-"
        print(f"| {yaml.stem} | {world.shape[0]}x{world.shape[1]} | {cpu:.1f} | {wall:.1f} "
              f"| {len(scores)}/6 | {sc} | {sum(v >= 0.95 for v in scores)} | {vs_world:.3f} |",
              flush=True)


def merge_check(seeds: range, duration: float) -> None:
    """End to end: ``remmerg sim``-style fleets of rooms:2 through ``remmerg merge``.

    For each map merged into a root, the error of its pose (relative to the root's
    reference map) against the ground truth.
    """
    import tempfile

    from .. import cmd_merge
    from ..dataset import write_fleet

    print(f"\nrooms:2, 4 robots, {duration:g} s, 0.1 m cells, 50 Hz; remmerg merge defaults\n")
    print("| sensor | seed | maps merged (of 4) | roots | worst error (m, deg) |\n|---|---|---|---|---|")
    for sensor in ("range", "bump"):
        for seed in seeds:
            fleet = make_fleet(generate_rooms(2), 4, seed=seed, duration=duration, stages=5,
                               sensor=sensor, resolution=0.1, rate=50.0, range_sensor=RangeSensor())
            with tempfile.TemporaryDirectory() as tmp:
                write_fleet(fleet, tmp)
                cfg = cmd_merge.parse_config([f"{tmp}/{n}" for n in sorted(fleet.maps)] + ["-q"])
                summary = cmd_merge.run(cfg).summary()
            worst, merged = (0.0, 0.0), 0
            for name, pose in summary["maps"].items():
                members = [m for m, q in summary["maps"].items() if q["root"] == pose["root"]]
                if len(members) < 2:
                    continue
                merged += 1
                ref = next(m for m in members if Rigid2D(**{k: summary["maps"][m][k]
                           for k in ("x", "y", "yaw")}).close_to(Rigid2D(), dist=1e-9, angle=1e-9))
                est = Rigid2D(pose["x"], pose["y"], pose["yaw"])
                d, a = est.distance(fleet.relative(ref, name))
                worst = (max(worst[0], d), max(worst[1], math.degrees(a)))
            print(f"| {sensor} | {seed} | {merged} | {len(summary['roots'])} | "
                  f"{worst[0]:.2f}, {worst[1]:.1f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench sim", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer seeds and shorter runs")
    p.add_argument("--figure", type=Path, default=None, help="write the room-map picture here")
    p.add_argument("--fleet-figure", type=Path, default=None,
                   help="write a picture of a 4-robot range fleet here")
    p.add_argument("--only", choices=("speed", "quality", "datasets", "merge"), action="append",
                   help="run only these parts (repeatable)")
    args = p.parse_args(argv)
    parts = set(args.only or ("speed", "quality", "datasets", "merge"))
    dur = 20.0 if args.quick else 60.0
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if "speed" in parts:
        speeds(dur)
    if "quality" in parts:
        quality(args)
    if args.fleet_figure is not None:
        fleet_picture(args.fleet_figure)
    if "datasets" in parts:
        datasets(100.0 if args.quick else 300.0, range(1 if args.quick else 2))
    if "merge" in parts:
        merge_check(range(1, 2 if args.quick else 5), 300.0 if args.quick else 600.0)
    return 0

"""Benchmark of EvaLIM: ``tools/bench evalim [--sizes 250 1000 2000] [--runs N]``.

Two N x N maps cut from one synthetic building so that they overlap by half,
d_max 2, one OpenCV thread. Times the one-shot ``evalim`` (builds the pair's
masks, then scores) at the true transform and the cached
``PairEvaluator.evaluate`` at a rotated transform (10 deg, 0.5 m off); prints the
median (and the minimum) of N runs.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np

from remmerg.local_merging.evalim import PairEvaluator, evalim
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.maps.transform import Rigid2D

RES = 0.05


def building(rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """A tri-state map like a SLAM map: rooms of free space, walls, unknown outside."""
    rng = np.random.default_rng(seed)
    s = np.full((rows, cols), UNKNOWN, np.int8)
    m = max(2, rows // 20)
    s[m:rows - m, m:cols - m] = FREE
    step = max(8, min(rows, cols) // 8)
    for r in range(m, rows - m, step):
        s[r, m:cols - m] = OCCUPIED
    for c in range(m, cols - m, step):
        s[m:rows - m, c] = OCCUPIED
    # Doors in the walls, and a few unexplored rooms.
    for r in range(m, rows - m, step):
        for c in range(m, cols - m, step):
            s[r + 1:r + step // 3, c] = FREE
            s[r, c + 1:c + step // 3] = FREE
            if rng.random() < 0.25:
                s[r + 1:r + step, c + 1:c + step] = UNKNOWN
    s[0:m + 1, :] = np.where(s[0:m + 1, :] == FREE, OCCUPIED, s[0:m + 1, :])
    return s


def pair(n: int) -> tuple[OccupancyGrid, OccupancyGrid, Rigid2D]:
    """Maps A = columns [0, n), B = columns [n/2, 3n/2) of one building; the true
    transform B -> A (both in the building's frame) is the identity."""
    world = building(n, n + n // 2)
    a = OccupancyGrid.from_states(world[:, :n], RES)
    b = OccupancyGrid.from_states(world[:, n // 2:n // 2 + n], RES, Rigid2D(RES * (n // 2), 0.0, 0.0))
    return a, b, Rigid2D.identity()


def timed_ms(fn: Callable[[], object], runs: int) -> tuple[float, float]:
    """(median, min) wall time in ms; the min shows the cost on an idle core."""
    fn()  # warm caches and lazy imports
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times), 1000.0 * min(times)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench evalim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 2000])
    p.add_argument("--runs", type=int, default=11, help="runs per figure (median)")
    p.add_argument("--dmax", type=int, default=2)
    a = p.parse_args(argv)
    cv2.setNumThreads(1)
    print(f"EvaLIM, two N x N maps overlapping by half, d_max {a.dmax}, 1 thread, "
          f"median of {a.runs} runs")
    print(f"{'N':>6} {'overlap':>9} {'evalim ms (min)':>16} {'evaluate ms (min)':>18} "
          f"{'build ms (min)':>15} {'score':>6}")
    for n in a.sizes:
        ga, gb, truth = pair(n)
        rot = Rigid2D(0.5, -0.3, math.radians(10)) @ truth
        one = timed_ms(lambda: evalim(ga, gb, truth, d_max=a.dmax), a.runs)  # noqa: B023
        build = timed_ms(lambda: PairEvaluator(ga, gb, d_max=a.dmax), a.runs)  # noqa: B023
        ev = PairEvaluator(ga, gb, d_max=a.dmax)
        cached = timed_ms(lambda: ev.evaluate(rot), a.runs)  # noqa: B023
        r = ev.evaluate(truth)
        cols = [f"{m:7.2f} ({lo:5.2f})" for m, lo in (one, cached, build)]
        print(f"{n:>6} {r.overlap_cells:>9} {cols[0]:>16} {cols[1]:>18} {cols[2]:>15} "
              f"{r.score:>6.3f}")
    return 0

"""Benchmark of glyph localization: random true poses -> rendered ceiling views -> pose fits.

    tools/bench glyphs [--poses 200] [--seed 0] [--noise 2] [--height-error 0] [--tilt-error 0]

Each pose is drawn uniformly inside the glyph grid with a uniform heading; the
upward camera image is rendered from it (remmerg.robot_side.glyphs.render_ceiling_view),
the real ArUco detector runs on it, and the planar fit's error against the
true pose is recorded. Prints one table (errors in mm / degrees, times in ms).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence

import numpy as np
from remmerg.tools.common import cli_entry

from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import (
    Camera,
    GlyphMap,
    detect_glyphs,
    fit_glyph_pose,
    render_ceiling_view,
)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tools/bench glyphs", description=__doc__.split("\n\n")[0])
    p.add_argument("--poses", type=int, default=200, help="random poses (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=2.0, help="image noise sigma, grey levels")
    p.add_argument("--ceiling", type=float, default=2.4, help="ceiling above the camera (m)")
    p.add_argument("--height-error", type=float, default=0.0,
                   help="error (m) of the ceiling height the fit assumes")
    p.add_argument("--tilt-error", type=float, default=0.0,
                   help="unknown camera tilt (degrees, random direction) in every image")
    p.add_argument("--grid", type=int, nargs=2, default=(6, 6), metavar=("ROWS", "COLS"))
    p.add_argument("--spacing", type=float, default=1.0, help="glyph spacing (m)")
    p.add_argument("--size", type=float, default=0.2, help="glyph side (m)")
    return p


def _stats(values: Sequence[float]) -> tuple[float, float, float, float]:
    a = np.asarray(values, float)
    if a.size == 0:
        return (math.nan,) * 4
    return float(a.mean()), float(np.median(a)), float(np.percentile(a, 95)), float(a.max())


@cli_entry("tools/bench glyphs")
def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    rows, cols = a.grid
    gm = GlyphMap.grid((0.0, 0.0), (rows, cols), a.spacing, size=a.size)
    cam = Camera()
    rng = np.random.default_rng(a.seed)
    render_ceiling_view(Rigid2D(), gm, cam, a.ceiling)   # warm the per-camera ray cache
    pos, ang, used, t_r, t_d, t_f = [], [], [], [], [], []
    for k in range(a.poses):
        truth = Rigid2D(rng.uniform(0, (cols - 1) * a.spacing), rng.uniform(0, (rows - 1) * a.spacing),
                        rng.uniform(-math.pi, math.pi))
        phi = rng.uniform(-math.pi, math.pi)
        tilt = (math.radians(a.tilt_error) * math.cos(phi), math.radians(a.tilt_error) * math.sin(phi))
        t0 = time.perf_counter()
        img = render_ceiling_view(truth, gm, cam, a.ceiling, noise_sigma=a.noise, rng=a.seed + k,
                                  tilt=tilt)
        t1 = time.perf_counter()
        dets = detect_glyphs(img)
        t2 = time.perf_counter()
        fix = fit_glyph_pose(dets, gm, cam, a.ceiling + a.height_error)
        t3 = time.perf_counter()
        t_r.append(t1 - t0)
        t_d.append(t2 - t1)
        t_f.append(t3 - t2)
        if fix is None:
            continue
        d, th = fix.pose.distance(truth)
        pos.append(1000.0 * d)
        ang.append(math.degrees(th))
        used.append(len(fix.ids))
    print(f"glyph localization: {a.poses} random poses, {rows}x{cols} glyphs of {a.size} m every "
          f"{a.spacing} m, ceiling {a.ceiling} m (assumed {a.ceiling + a.height_error} m), "
          f"{cam.width}x{cam.height} camera fx {cam.fx}, noise sigma {a.noise}, "
          f"unknown tilt {a.tilt_error} deg")
    print(f"{'metric':<28}{'mean':>10}{'median':>10}{'p95':>10}{'max':>10}")
    for name, vals in (("position error (mm)", pos), ("heading error (deg)", ang),
                       ("glyphs per fix", used)):
        print(f"{name:<28}" + "".join(f"{v:>10.3f}" for v in _stats(vals)))
    for name, vals in (("render (ms)", t_r), ("detect (ms)", t_d), ("fit (ms)", t_f)):
        print(f"{name:<28}" + "".join(f"{1000 * v:>10.2f}" for v in _stats(vals)))
    print(f"{'located':<28}{len(pos)}/{a.poses} ({100.0 * len(pos) / max(a.poses, 1):.1f} %)")
    return 0

"""Benchmark of the Roomba source's glyph localization: pose error with and without glyph fixes.

    tools/bench roomba_glyphs [--laps 2] [--fps 5] [--scale-error 0.02] [--yaw-error 0.03]
                              [--blind 0.3 0.45] [--seed 0]

A robot drives laps of a 3 m x 2 m rounded rectangle at 0.3 m/s under a 5 x 6
grid of ceiling glyphs. The upward camera's frames are rendered from the true
poses (remmerg.robot_side.glyphs.render_ceiling_view, the default 640x480 camera) into a
directory, which the node's own frame source (remmerg.node.camera.ImageDirectory)
replays on a simulated clock into the node's GlyphLocalizer, together with
odometry that drifts: each step's travel scaled by 1 + scale error, its turn by
1 + yaw error, plus Gaussian noise. In the ``--blind`` stretch (fractions of
the path) the ceiling shows no glyph. Prints the error against the truth in the
robot's map frame, odometry alone versus fused, per metre of path and overall.
"""

from __future__ import annotations

import argparse
import logging
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
from remmerg.node.camera import GlyphLocalizer, ImageDirectory
from remmerg.tools.common import cli_entry

from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import Camera, GlyphMap, render_ceiling_view

SPEED = 0.3   # m/s, the explorer's straight-run speed
CEILING = 2.4


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tools/bench roomba_glyphs", description=__doc__.split("\n\n")[0])
    p.add_argument("--laps", type=int, default=2)
    p.add_argument("--fps", type=float, default=5.0, help="camera frame rate (Hz)")
    p.add_argument("--odometry-hz", type=float, default=20.0, help="odometry updates per second")
    p.add_argument("--scale-error", type=float, default=0.02, help="relative travel error of odometry")
    p.add_argument("--yaw-error", type=float, default=0.03, help="relative turn error of odometry")
    p.add_argument("--blind", type=float, nargs=2, default=(0.3, 0.45), metavar=("FROM", "TO"),
                   help="stretch of the path (fractions) with no glyph in view")
    p.add_argument("--seed", type=int, default=0)
    return p


def _path(laps: int, step: float) -> list[Rigid2D]:
    """Poses every ``step`` m along laps of a 3 x 2 m rectangle with 0.5 m corner arcs."""
    out, p = [], Rigid2D(1.0, 1.0, 0.0)
    r = 0.5
    for _ in range(laps):
        for straight in (2.0, 1.0, 2.0, 1.0):
            for _ in range(round(straight / step)):
                out.append(p)
                p = p @ Rigid2D(step, 0.0, 0.0)
            n = round(0.5 * math.pi * r / step)
            for _ in range(n):
                out.append(p)
                turn = 0.5 * math.pi / n
                p = p @ Rigid2D(r * math.sin(turn), r * (1 - math.cos(turn)), turn)
    out.append(p)
    return out


def _odometry(truth: list[Rigid2D], a: argparse.Namespace, rng: np.random.Generator) -> list[Rigid2D]:
    out = [Rigid2D.identity()]
    for p, q in zip(truth, truth[1:], strict=False):
        d = p.inverse() @ q
        s = 1.0 + a.scale_error + rng.normal(0.0, 0.01)
        out.append(out[-1] @ Rigid2D(s * d.x, s * d.y, d.yaw * (1.0 + a.yaw_error) + rng.normal(0, 0.002)))
    return out


def _render(truth: list[Rigid2D], every: int, blind: tuple[int, int], gm: GlyphMap, out: Path) -> None:
    cam, none = Camera(), GlyphMap({}, gm.dictionary)
    for j, k in enumerate(range(0, len(truth), every)):
        shown = none if blind[0] <= k < blind[1] else gm
        img = render_ceiling_view(truth[k], shown, cam, CEILING, noise_sigma=2.0, rng=k)
        cv2.imwrite(str(out / f"{j:05d}.png"), img)


@cli_entry("tools/bench roomba_glyphs")
def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    logging.getLogger("remmerg.camera").setLevel(logging.ERROR)   # "replay ended" is expected
    rng = np.random.default_rng(a.seed)
    step = SPEED / a.odometry_hz
    every = max(1, round(a.odometry_hz / a.fps))
    truth = _path(a.laps, step)
    odom = _odometry(truth, a, rng)
    blind = (int(a.blind[0] * len(truth)), int(a.blind[1] * len(truth)))
    gm = GlyphMap.grid((-0.5, -0.5), (5, 6), 1.0, size=0.2)
    want = [truth[0].inverse() @ p for p in truth]
    with tempfile.TemporaryDirectory() as tmp:
        _render(truth, every, blind, gm, Path(tmp))
        t = [0.0]
        loc = GlyphLocalizer(ImageDirectory(Path(tmp), fps=a.odometry_hz / every, clock=lambda: t[0]),
                             gm, Camera(), CEILING)
        rows = []
        for k in range(len(truth)):
            t[0] = k / a.odometry_hz + 1e-6
            fused = loc.update(odom[k])
            rows.append((k * step, *odom[k].distance(want[k]), *fused.distance(want[k])))
    _report(np.asarray(rows), a, loc, blind, step)
    return 0


def _report(r: np.ndarray, a: argparse.Namespace, loc: GlyphLocalizer, blind: tuple[int, int],
            step: float) -> None:
    print(f"path {r[-1, 0]:.1f} m in {len(r)} odometry steps, {loc.frames_seen} frames, "
          f"{loc.fuser.fixes} fixes, {loc.fuser.refused} refused, {loc.no_glyph} without glyphs; "
          f"blind from {blind[0] * step:.1f} to {blind[1] * step:.1f} m")
    print("\n| path (m) | odometry pos (mm) | fused pos (mm) | odometry yaw (deg) | fused yaw (deg) |")
    print("|---|---|---|---|---|")
    marks = np.unique(np.searchsorted(r[:, 0], np.arange(0.0, r[-1, 0] + 1e-9, 2.0)).clip(0, len(r) - 1))
    for i in marks:
        d, oy, fd, fy = r[i, 0], r[i, 2], r[i, 3], r[i, 4]
        print(f"| {d:.1f} | {1000 * r[i, 1]:.0f} | {1000 * fd:.1f} | {math.degrees(oy):.2f} | "
              f"{math.degrees(fy):.3f} |")
    seen = np.ones(len(r), bool)
    seen[blind[0]:blind[1]] = False
    print("\n| pose | mean pos (mm) | p95 pos (mm) | max pos (mm) | mean yaw (deg) | max yaw (deg) |")
    print("|---|---|---|---|---|---|")
    for name, sel, c in (("odometry only", slice(None), 1), ("fused, all steps", slice(None), 3),
                         ("fused, glyphs in view", seen, 3), ("fused, blind stretch", ~seen, 3)):
        pos, yaw = 1000 * r[sel, c], np.degrees(r[sel, c + 1])
        if pos.size == 0:
            continue
        print(f"| {name} | {pos.mean():.1f} | {np.percentile(pos, 95):.1f} | {pos.max():.1f} | "
              f"{yaw.mean():.3f} | {yaw.max():.3f} |")

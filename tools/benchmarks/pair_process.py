"""``remmerg pair`` as a process beside the feature baseline as a process, in one run.

``tools/bench pair --process [--sizes 350,700,1000,1400] [--timing-maps 3]``: crops of
real maps (``scaled`` to the size, a 70 % crop under a random rigid transform, as the
timing table of ``tools/bench pair``) written as map files; for each pair, in
alternation, ``remmerg pair A B --json -q``, the same with the rule's second
opinion computed after the first merger (``REMMERG_PAIR_AHEAD=0``, as before) and ``python -m
remmerg.tools.benchmarks.pair_baseline A B`` (ORB + RANSAC
``estimateAffinePartial2D``, multirobot_map_merge's way). Reported: median wall and
CPU seconds per call (CPU from ``wait4``: robust on a shared machine, where wall
times include waiting for a core), the ratio, and how many pairs each solved
(within 2 cells and 3 degrees of the truth).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["process_rows", "process_table"]


def _call(argv: list[str], **env: str) -> tuple[str, float, float]:
    """(stdout, wall seconds, CPU seconds of the child) of one process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         env=dict(os.environ, OPENCV_LOG_LEVEL="SILENT", **env))
    assert p.stdout is not None
    out = p.stdout.read().decode()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return out, time.perf_counter() - t0, ru.ru_utime + ru.ru_stime


def process_rows(maps: list[Path], sizes: tuple[int, ...], per_size: int) -> list[dict[str, Any]]:
    """One row per pair: both methods' wall / CPU seconds and errors."""
    from remmerg.tools.benchmarks.pair import crop_moved, pair_error, scaled

    from remmerg.maps.mapio import read_map, write_map
    from remmerg.maps.transform import Rigid2D

    rng = np.random.default_rng(0)
    worlds = [(p.stem, read_map(p, require_known=True)) for p in maps[:per_size]]
    rows = []
    with tempfile.TemporaryDirectory(prefix="remmerg-pair-proc-") as tmp:
        for cells in sizes:
            for name, world in worlds:
                a = scaled(world, cells)
                b, truth = crop_moved(a, rng)
                pa = write_map(a, Path(tmp) / f"{name}_{cells}_a.yaml")
                pb = write_map(b, Path(tmp) / f"{name}_{cells}_b.yaml")
                row: dict[str, Any] = {"world": name, "cells": cells, "shape": a.shape}
                pair = [sys.executable, "-m", "remmerg.tools.cli", "pair", str(pa), str(pb),
                        "--json", "-q"]
                runs = {"pair": (pair, {}), "serial": (pair, {"REMMERG_PAIR_AHEAD": "0"}),
                        "baseline": ([sys.executable, "-m", "remmerg.tools.benchmarks.pair_baseline",
                                      str(pa), str(pb)], {})}
                for method, (argv, env) in runs.items():
                    out, wall, cpu = _call(argv, **env)
                    obj = json.loads(out) if out.strip() else None
                    est = obj.get("best") if method != "baseline" and obj else obj
                    err = None if not est else pair_error(
                        a, b, Rigid2D(est["x"], est["y"], est["yaw"]), truth)
                    row[method] = {"wall": wall, "cpu": cpu, "err": err,
                                   "ok": err is not None and err[0] <= 2.0 and err[1] <= 3.0}
                print(f"bench pair --process: {name} {cells}: pair {row['pair']['wall']:.2f} s, "
                      f"baseline {row['baseline']['wall']:.2f} s", file=sys.stderr, flush=True)
                rows.append(row)
    return rows


def process_table(rows: list[dict[str, Any]]) -> str:
    """Medians per size and overall."""
    lines = ["| cells (longer side) | pairs | remmerg pair wall / CPU (s) | same, second opinion "
             "after (s) | baseline wall / CPU (s) | ratio wall / CPU | solved pair / baseline |",
             "|---|---|---|---|---|---|---|"]
    groups = sorted({r["cells"] for r in rows})
    for label, sel in [*((str(c), [r for r in rows if r["cells"] == c]) for c in groups),
                       ("all", rows)]:
        med = {m: {k: statistics.median(r[m][k] for r in sel) for k in ("wall", "cpu")}
               for m in ("pair", "serial", "baseline")}
        ok = {m: sum(r[m]["ok"] for r in sel) for m in ("pair", "baseline")}
        lines.append(f"| {label} | {len(sel)} | {med['pair']['wall']:.2f} / {med['pair']['cpu']:.2f} "
                     f"| {med['serial']['wall']:.2f} / {med['serial']['cpu']:.2f} "
                     f"| {med['baseline']['wall']:.2f} / {med['baseline']['cpu']:.2f} | "
                     f"{med['pair']['wall'] / med['baseline']['wall']:.2f} / "
                     f"{med['pair']['cpu'] / med['baseline']['cpu']:.2f} | "
                     f"{ok['pair']}/{len(sel)} / {ok['baseline']}/{len(sel)} |")
    return "\n".join(lines)

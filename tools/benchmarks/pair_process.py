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

Both run from compiled bytecode, as installed packages do (pip compiles them):
the children get a ``PYTHONPYCACHEPREFIX`` in the run's temporary folder, and one
unmeasured call of each writes it. Where ``PYTHONDONTWRITEBYTECODE`` is set and the
source tree has no ``__pycache__`` (this project's machines), every process would
otherwise compile the package's modules again (~0.02 s CPU for ``remmerg pair``,
less for the baseline, which imports three of them); ``--no-pyc`` measures that.

``--other-tree DIR`` adds the ``remmerg pair`` of another version (DIR holds its
``remmerg`` package, put first on ``PYTHONPATH``) to the same run, with whether its
JSON output equals this version's; ``--breakdown`` adds the parts of a ``remmerg
pair`` process (:mod:`remmerg.tools.benchmarks.pair_parts`); ``--repeat N`` runs
every command N times per pair, in turn, and keeps each one's median.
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


def _call(argv: list[str], base: dict[str, str], **env: str) -> tuple[str, float, float]:
    """(stdout, wall seconds, CPU seconds of the child) of one process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         env=dict(base, OPENCV_LOG_LEVEL="SILENT", **env))
    assert p.stdout is not None
    out = p.stdout.read().decode()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return out, time.perf_counter() - t0, ru.ru_utime + ru.ru_stime


def _environment(tmp: str, pyc: bool) -> dict[str, str]:
    """The children's environment: with ``pyc``, bytecode cached under ``tmp``."""
    env = dict(os.environ)
    if pyc:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(Path(tmp) / "pycache")
    return env


def process_rows(maps: list[Path], sizes: tuple[int, ...], per_size: int,
                 pyc: bool = True, breakdown: bool = False,
                 other: Path | None = None, repeat: int = 1) -> list[dict[str, Any]]:
    """One row per pair: both methods' wall / CPU seconds and errors; with
    ``breakdown`` also the parts of :mod:`remmerg.tools.benchmarks.pair_parts`; with
    ``other`` (a folder holding another version's ``remmerg`` package) also that
    version's ``remmerg pair``, and whether its JSON equals this one's. Each command
    runs ``repeat`` times per pair (all of them in turn), the medians kept."""
    from remmerg.tools.benchmarks.pair import crop_moved, pair_error, scaled

    from remmerg.maps.mapio import read_map, write_map
    from remmerg.maps.transform import Rigid2D

    rng = np.random.default_rng(0)
    worlds = [(p.stem, read_map(p, require_known=True)) for p in maps[:per_size]]
    rows = []
    with tempfile.TemporaryDirectory(prefix="remmerg-pair-proc-") as tmp:
        base = _environment(tmp, pyc)
        warm = True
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
                if other is not None:
                    runs["other"] = (pair, {"PYTHONPATH": str(other)})
                if breakdown:
                    parts = [sys.executable, "-m", "remmerg.tools.benchmarks.pair_parts"]
                    runs |= {"interpreter": ([sys.executable, "-c", "pass"], {}),
                             "startup": ([*parts, "startup", str(pa), str(pb)], {}),
                             "no_second": ([*parts, "no-second-opinion", str(pa), str(pb)], {})}
                if warm:  # writes the bytecode (with pyc), loads the files: not measured
                    for argv, env in runs.values():
                        _call(argv, base, **env)
                    warm = False
                outs: dict[str, str] = {}
                times: dict[str, list[tuple[float, float]]] = {m: [] for m in runs}
                for _ in range(max(1, repeat)):  # in alternation, the medians kept
                    for method, (argv, env) in runs.items():
                        out, wall, cpu = _call(argv, base, **env)
                        times[method].append((wall, cpu))
                        outs.setdefault(method, out)  # the first call's answer is scored
                for method, out in outs.items():
                    wall = statistics.median(t[0] for t in times[method])
                    cpu = statistics.median(t[1] for t in times[method])
                    obj = json.loads(out) if out.strip() else None
                    est = obj if method == "baseline" else obj.get("best") if obj else None
                    err = None if not est else pair_error(
                        a, b, Rigid2D(est["x"], est["y"], est["yaw"]), truth)
                    row[method] = {"wall": wall, "cpu": cpu, "err": err,
                                   "ok": err is not None and err[0] <= 2.0 and err[1] <= 3.0}
                print(f"bench pair --process: {name} {cells}: pair {row['pair']['wall']:.2f} s, "
                      f"baseline {row['baseline']['wall']:.2f} s", file=sys.stderr, flush=True)
                row["load"] = os.getloadavg()[0]
                if other is not None:
                    row["other"]["same"] = outs["other"] == outs["pair"]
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
    if rows and "other" in rows[0]:
        lines += _other(rows)
    if rows and "startup" in rows[0]:
        lines += _breakdown(rows)
    loads = [r["load"] for r in rows if "load" in r]
    if loads:
        lines.append(f"\nload average (1 min) during the run: {min(loads):.1f}-{max(loads):.1f}")
    return "\n".join(lines)


def _breakdown(rows: list[dict[str, Any]]) -> list[str]:
    """Medians over all pairs of each part (``--breakdown``)."""
    def med(m: str, k: str) -> float:
        return statistics.median(r[m][k] for r in rows)

    parts = [("interpreter alone (`python -c pass`)", "interpreter"),
             ("start-up + both maps read (imports, command line, every merger registered)",
              "startup"),
             ("`remmerg pair`, the rule without its second opinion (not the project's rule)",
              "no_second"),
             ("`remmerg pair`", "pair"), ("baseline (start-up, reading, ORB + RANSAC)", "baseline")]
    out = ["", "| part (median of all pairs) | wall (s) | CPU (s) |", "|---|---|---|"]
    out += [f"| {label} | {med(m, 'wall'):.3f} | {med(m, 'cpu'):.3f} |" for label, m in parts]
    search = med("pair", "cpu") - med("startup", "cpu")
    second = med("pair", "cpu") - med("no_second", "cpu")
    out.append(f"\nCPU of `remmerg pair` after its start-up (search + rule): {search:.3f} s, of "
               f"which the second opinion ~{second:.3f} s; the baseline's whole process: "
               f"{med('baseline', 'cpu'):.3f} s.")
    return out


def _other(rows: list[dict[str, Any]]) -> list[str]:
    """This version's ``remmerg pair`` beside the other tree's (``--other-tree``)."""
    def med(m: str, k: str, sel: list[dict[str, Any]]) -> float:
        return statistics.median(r[m][k] for r in sel)

    out = ["", "| cells | other tree's remmerg pair wall / CPU (s) | this tree's (s) | "
               "CPU this / other | same JSON |", "|---|---|---|---|---|"]
    groups = sorted({r["cells"] for r in rows})
    for label, sel in [*((str(c), [r for r in rows if r["cells"] == c]) for c in groups),
                       ("all", rows)]:
        out.append(f"| {label} | {med('other', 'wall', sel):.2f} / {med('other', 'cpu', sel):.2f} "
                   f"| {med('pair', 'wall', sel):.2f} / {med('pair', 'cpu', sel):.2f} | "
                   f"{med('pair', 'cpu', sel) / med('other', 'cpu', sel):.2f} | "
                   f"{sum(r['other']['same'] for r in sel)}/{len(sel)} |")
    return out

"""What ``remmerg experiments`` writes: results.csv, comparisons.csv, tables.md, PNGs.

Tables follow the thesis's layout (rows hset; columns d_max, and within each the
thresholds hval_min), each cell the mean over the fleets, and the thesis's own
published table beside ours (:data:`THESIS`, copied from the thesis summary:
means over its three environment configurations).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .experiments import CHOSEN, Row

#: Columns of results.csv: the contract's first, then ours.
COLUMNS = ["fleet", "dmax", "threshold", "hset", "maps", "largest_pct", "incorrect_pct",
           "rejected_pct", "early_kept_pct", "seconds", "variant", "merger", "role", "largest",
           "accepted", "rejected", "early_kept", "final_hypotheses", "incorrect", "inexact_pct",
           "local_merges", "cached_merges", "same_as"]

MEASURES = {"largest_pct": ("5.1", "maps in the largest hypothesis (%)"),
            "incorrect_pct": ("5.2", "incorrect merges, % of the final tree's hypotheses"),
            "rejected_pct": ("5.10", "rejected hypotheses, % of those accepted"),
            "early_kept_pct": ("5.11", "hypotheses proposed before the end of mapping and "
                                       "never rejected, % of those accepted"),
            "seconds": ("", "seconds per run (with the shared local merges)")}

#: The thesis's tables (hset -> 12 values: d_max 0..3 x hval_min 0.93, 0.95, 0.97).
THESIS: dict[str, dict[int, tuple[float, ...]]] = {
    "5.1": {8: (0, 0, 0, 45.37, 18.51, 7.4, 49.07, 52.77, 45.37, 45.83, 45.37, 37.96),
            16: (0, 0, 0, 60.18, 18.51, 7.4, 64.81, 64.81, 37.96, 68.05, 68.05, 56.48),
            24: (0, 0, 0, 49.07, 25.92, 7.4, 68.51, 68.51, 60.18, 60.64, 79.16, 71.29)},
    "5.2": {8: (0, 0, 0, 0, 0, 0, 0, 0, 0, 66.66, 66.66, 33.33),
            16: (0, 0, 0, 0, 0, 0, 0, 0, 0, 100.0, 100.0, 33.33),
            24: (0, 0, 0, 0, 0, 0, 0, 0, 0, 66.66, 66.66, 33.33)},
    "5.10": {8: (0, 0, 0, 7.41, 0, 0, 15.0, 13.89, 35.55, 40.47, 27.38, 35.08),
             16: (0, 0, 0, 7.41, 11.11, 16.67, 26.67, 11.43, 36.9, 38.65, 36.41, 23.61),
             24: (0, 0, 0, 9.52, 11.11, 16.67, 32.94, 11.43, 25.83, 50.43, 38.89, 19.44)},
    "5.11": {8: (0, 0, 0, 26.19, 16.67, 0, 68.25, 54.92, 50, 51.67, 58.33, 80),
             16: (0, 0, 0, 26.19, 33.33, 0, 39.05, 48.81, 44.44, 68.33, 77.38, 80.16),
             24: (0, 0, 0, 68.89, 27.78, 0, 50.79, 50.79, 68.25, 30, 79.17, 82.74)},
}
THESIS_DMAX, THESIS_THR, THESIS_HSET = (0, 1, 2, 3), (0.93, 0.95, 0.97), (8, 16, 24)


def _cell(v: Any) -> str:
    return "" if v is None else (repr(round(v, 9)) if isinstance(v, float) else str(v))


def write_csv(rows: Sequence[Row], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for r in rows:
            d = r.as_dict()
            w.writerow([_cell(d[c]) for c in COLUMNS])


def mean_grid(rows: Sequence[Row], measure: str) -> dict[tuple[int, float, int], float | None]:
    """(d_max, threshold, hset) -> the measure's mean over the fleets that have it."""
    acc: dict[tuple[int, float, int], list[float]] = {}
    for r in rows:
        v = getattr(r, measure)
        acc.setdefault((r.dmax, r.threshold, r.hset), [])
        if v is not None:
            acc[r.dmax, r.threshold, r.hset].append(float(v))
    return {k: (sum(v) / len(v) if v else None) for k, v in acc.items()}


def _axes(rows: Sequence[Row]) -> tuple[list[int], list[float], list[int]]:
    return (sorted({r.dmax for r in rows}), sorted({r.threshold for r in rows}),
            sorted({r.hset for r in rows}))


def grid_table(rows: Sequence[Row], measure: str, digits: int = 1) -> str:
    """One measure in the thesis's layout, means over the fleets."""
    dmax, thr, hset = _axes(rows)
    g = mean_grid(rows, measure)
    head = "| hset \\ d_max: hval_min | " + " | ".join(f"{d}: {t:g}" for d in dmax for t in thr)
    lines = [head + " |", "|---" * (1 + len(dmax) * len(thr)) + "|"]
    for h in hset:
        vals = [g.get((d, t, h)) for d in dmax for t in thr]
        lines.append(f"| {h} | " + " | ".join("-" if v is None else f"{v:.{digits}f}" for v in vals)
                     + " |")
    return "\n".join(lines)


def thesis_table(number: str) -> str:
    t = THESIS[number]
    head = "| hset \\ d_max: hval_min | " + " | ".join(f"{d}: {h:g}" for d in THESIS_DMAX
                                                      for h in THESIS_THR)
    lines = [head + " |", "|---" * 13 + "|"]
    lines += [f"| {h} | " + " | ".join(f"{v:g}" for v in t[h]) + " |" for h in THESIS_HSET]
    return "\n".join(lines)


def fleet_table(rows: Sequence[Row], comparisons: Sequence[Row],
                chosen: tuple[int, float, int] = CHOSEN) -> str:
    """Means over the fleets at the chosen parameters: the grid's run and every variant."""
    d, t, h = chosen
    sel = [r for r in rows if (r.dmax, r.threshold, r.hset) == (d, t, h)] + list(comparisons)
    variants = ["grid"] + sorted({r.variant for r in comparisons}, key=_variant_order)
    lines = ["| variant | fleets | maps in largest (%) | incorrect (%) | rejected (%) "
             "| early kept (%) | s / run |", "|---|---|---|---|---|---|---|"]
    for v in variants:
        rs = [r for r in sel if (r.variant or "grid") == v]
        if not rs:
            continue
        inc = [r.incorrect_pct for r in rs if r.incorrect_pct is not None]
        lines.append(
            f"| {v} | {len(rs)} | {_mean([r.largest_pct for r in rs]):.1f} "
            f"| {'-' if not inc else f'{_mean(inc):.1f}'} | {_mean([r.rejected_pct for r in rs]):.1f} "
            f"| {_mean([r.early_kept_pct for r in rs]):.1f} | {_mean([r.seconds for r in rs]):.1f} |")
    return "\n".join(lines)


def per_fleet_table(rows: Sequence[Row], comparisons: Sequence[Row],
                    chosen: tuple[int, float, int] = CHOSEN) -> str:
    """Maps in the largest hypothesis (of n) and wrong merges, per fleet and variant."""
    d, t, h = chosen
    sel = [r for r in rows if (r.dmax, r.threshold, r.hset) == (d, t, h)] + list(comparisons)
    variants = ["grid"] + sorted({r.variant for r in comparisons}, key=_variant_order)
    fleets = sorted({r.fleet for r in sel})
    lines = ["| fleet | maps | " + " | ".join(variants) + " |", "|---" * (2 + len(variants)) + "|"]
    for f in fleets:
        cells = []
        for v in variants:
            r = next((r for r in sel if r.fleet == f and (r.variant or "grid") == v), None)
            cells.append("-" if r is None else f"{r.largest}" + (
                f" ({r.incorrect} wrong)" if r.incorrect else ""))
        n = next(r.maps for r in sel if r.fleet == f)
        lines.append(f"| {f} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _variant_order(v: str) -> tuple[int, str]:
    from .experiments import VARIANTS

    order = list(VARIANTS)
    return (order.index(v) if v in order else len(order), v)


def _mean(v: Sequence[float]) -> float:
    return sum(v) / len(v) if v else 0.0


def analysis_tables(a: dict[str, Any]) -> str:
    """Possibility sets, map shares per level and deadlocks of one fleet (5.3-5.9)."""
    names = a["maps"]
    out = [f"#### {a['fleet']} ({len(names)} maps)", ""]
    edges = ", ".join(f"{e['a']}+{e['b']} {e['score']:.3f}"
                      + ("" if e["right"] is None else (" right" if e["right"] else " WRONG"))
                      for e in a["edges"]) or "none"
    out.append(f"Possibility edges (best candidate on the final maps >= threshold): {edges}.")
    out.append("Possibility sets: " + "; ".join("{" + ", ".join(s) + "}" for s in a["sets"]) + ".")
    if "fixed" not in a:
        out.append(f"Hypotheses not enumerated: {a.get('skipped')}.")
        return "\n".join(out)
    fx, ad = a["fixed"], a["adaptive"]
    out.append(f"ReMMerg's largest hypothesis: {_hyp(a['remmerg_largest'])} maps; the largest the "
               f"possibility edges allow: {_hyp(fx['largest'])} (fixed threshold), "
               f"{_hyp(ad['largest'])} "
               "(adaptive)" + (" -- enumeration truncated at the join cap" if fx["truncated"]
                               or ad["truncated"] else "") + ".")
    out += ["", "Map count in hypotheses (%), fixed threshold (tables 5.3-5.5):", "",
            "| level | " + " | ".join(names) + " |", "|---" * (1 + len(names)) + "|"]
    for k, row in fx["map_shares"].items():
        if k != "total" and not fx["levels"].get(k):
            continue
        out.append(f"| {k} | " + " | ".join(f"{row[m]:.1f}" for m in names) + " |")
    out += ["", "Deadlocks before (fixed) and after (adaptive) the change (tables 5.7-5.9):", "",
            "| maps in hypothesis | hypotheses | deadlocks | % | hypotheses (adaptive) "
            "| deadlocks | % |", "|---|---|---|---|---|---|---|"]
    tot = [0, 0, 0, 0]
    for k in sorted(fx["deadlocks"], key=int):
        h1, d1 = fx["levels"][k], fx["deadlocks"][k]
        h2, d2 = ad["levels"][k], ad["deadlocks"][k]
        tot = [tot[0] + h1, tot[1] + d1, tot[2] + h2, tot[3] + d2]
        out.append(f"| {k} | {h1} | {d1} | {_pc(d1, h1)} | {h2} | {d2} | {_pc(d2, h2)} |")
    out.append(f"| total | {tot[0]} | {tot[1]} | {_pc(tot[1], tot[0])} | {tot[2]} | {tot[3]} "
               f"| {_pc(tot[3], tot[2])} |")
    n = str(len(names))
    out.append(f"\nHypotheses over all {n} maps: {fx['levels'].get(n, 0)} (fixed), "
               f"{ad['levels'].get(n, 0)} (adaptive).")
    return "\n".join(out)


def analysis_summary(analyses: Sequence[dict[str, Any]], comparisons: Sequence[Row],
                     thesis_grid: Sequence[Row], chosen: tuple[int, float, int]) -> str:
    """One line per fleet: the edges, the best the possibility edges allow, ReMMerg's
    largest hypothesis with each rule, and the deadlock shares."""
    def largest(rows: Sequence[Row], fleet: str, variant: str | None = None) -> str:
        r = next((r for r in rows if r.fleet == fleet and (variant is None or r.variant == variant)
                  and (r.dmax, r.threshold, r.hset) == tuple(chosen)), None)
        return "-" if r is None else str(r.largest)

    lines = ["| fleet | maps | edges (wrong) | possibility sets | best allowed: fixed / adaptive "
             "| ReMMerg: project rule / adaptive | thesis rule / adaptive "
             "| deadlocks % fixed / adaptive |", "|---" * 8 + "|"]
    for a in analyses:
        f = a["fleet"]
        wrong = sum(e["right"] is False for e in a["edges"])
        sets = " ".join(str(len(s)) for s in a["sets"])
        if "fixed" in a:
            fx, ad = a["fixed"], a["adaptive"]
            best = f"{_hyp(fx['largest'])} / {_hyp(ad['largest'])}"
            d = [(sum(t["deadlocks"].values()), sum(v for k, v in t["levels"].items()
                                                     if k in t["deadlocks"])) for t in (fx, ad)]
            dead = f"{_pc(*d[0])} / {_pc(*d[1])}"
        else:
            best = dead = "-"
        lines.append(f"| {f} | {len(a['maps'])} | {len(a['edges'])} ({wrong}) | {sets} | {best} "
                     f"| {_hyp(a['remmerg_largest'])} / {largest(comparisons, f, 'adaptive')} "
                     f"| {largest(thesis_grid, f)} / {largest(comparisons, f, 'thesis-rule-adaptive')} "
                     f"| {dead} |")
    return "\n".join(lines)


def _hyp(k: int) -> int:
    """Maps in a largest hypothesis: a count of 1 (one lone map) is no hypothesis."""
    return k if k >= 2 else 0


def _pc(k: int, n: int) -> str:
    return f"{100.0 * k / n:.1f}" if n else "0"


# -- heat maps --------------------------------------------------------------------
def heatmap(rows: Sequence[Row], measure: str, path: Path, title: str,
            vmax: float | None = 100.0) -> None:
    """The measure's grid of means as a colour map (OpenCV), values written in."""
    dmax, thr, hset = _axes(rows)
    g = mean_grid(rows, measure)
    cols = [(d, t) for d in dmax for t in thr]
    cw, ch, left, top = 64, 40, 60, 60
    img = np.full((top + ch * len(hset) + 10, left + cw * len(cols) + 10, 3), 255, np.uint8)
    vals = [v for v in g.values() if v is not None]
    hi = vmax if vmax is not None else max(vals, default=1.0) or 1.0
    for i, h in enumerate(hset):
        cv2.putText(img, str(h), (8, top + ch * i + 26), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        for j, (d, t) in enumerate(cols):
            v = g.get((d, t, h))
            x0, y0 = left + cw * j, top + ch * i
            if v is None:
                colour = (220, 220, 220)
            else:
                lvl = np.uint8(255 * min(1.0, max(0.0, v / hi)))
                colour = tuple(int(c) for c in cv2.applyColorMap(
                    np.array([[lvl]], np.uint8), cv2.COLORMAP_VIRIDIS)[0, 0])
            cv2.rectangle(img, (x0, y0), (x0 + cw - 2, y0 + ch - 2), colour, -1)
            txt = "-" if v is None else f"{v:.0f}" if hi > 10 else f"{v:.2f}"
            dark = v is not None and v / hi > 0.6
            cv2.putText(img, txt, (x0 + 10, y0 + 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 0, 0) if dark else (255, 255, 255), 1, cv2.LINE_AA)
    for j, (d, t) in enumerate(cols):
        cv2.putText(img, f"{t:g}", (left + cw * j + 8, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1)
        if t == thr[0]:
            cv2.putText(img, f"d_max {d}", (left + cw * j + 8, top - 28),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(img, "hset", (8, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def write_plots(rows: Sequence[Row], out: Path, prefix: str = "") -> list[str]:
    names = []
    for m, (tab, what) in MEASURES.items():
        if all(getattr(r, m) is None for r in rows):
            continue
        name = f"heat_{prefix}{m}.png"
        heatmap(rows, m, out / name, f"{what}" + (f" (thesis table {tab})" if tab else ""),
                None if m == "seconds" else 100.0)
        names.append(name)
    return names


def tables_md(grids: dict[str, Sequence[Row]], comparisons: Sequence[Row],
              analyses: Sequence[dict[str, Any]], meta: dict[str, Any]) -> str:
    """The whole report: sweep tables beside the thesis's, comparisons, analyses."""
    every = [r for rs in grids.values() for r in rs]
    fleets = sorted({r.fleet for r in every})
    rows = grids.get("project") or next(iter(grids.values()), [])
    out = [f"# remmerg experiments: {len(fleets)} fleets, {len(every)} runs of the grid, "
           f"{len(comparisons)} comparisons", "",
           f"Command: `{meta.get('command', '')}`", "",
           f"Fleets: {', '.join(fleets)}. Wall time {meta.get('wall_seconds', 0):.0f} s "
           f"with {meta.get('jobs', 1)} processes; local merges made "
           f"{meta.get('local_merges', 0)}, served from the shared cache "
           f"{meta.get('cached_merges', 0)}.", ""]
    label = {"project": "the project's acceptance rule (EngineParams' defaults)",
             "thesis": "the thesis's bare rule (threshold only)"}
    for m, (tab, what) in MEASURES.items():
        if all(getattr(r, m) is None for r in every):
            continue
        out += [f"## {what}" + (f" (thesis table {tab})" if tab else ""), ""]
        for rule, rs in grids.items():
            out += [f"Ours, {label.get(rule, rule)} (mean over the fleets):", "",
                    grid_table(rs, m), ""]
        if tab:
            out += ["Thesis (mean over its three environments):", "", thesis_table(tab), ""]
    chosen = meta.get("chosen", CHOSEN)
    if comparisons:
        d, t, h = chosen
        out += [f"## Comparisons at d_max {d}, hval_min {t}, hset {h}", "",
                fleet_table(rows, comparisons, chosen), "",
                "Maps in the largest hypothesis (wrong merges in the final tree), per fleet:", "",
                per_fleet_table(rows, comparisons, chosen), ""]
    if analyses:
        out += ["## The full hypothesis set (thesis 5.3.1-5.3.3)", "",
                analysis_summary(analyses, comparisons, grids.get("thesis", []), chosen), ""]
        for a in analyses:
            out += [analysis_tables(a), ""]
    return "\n".join(out)


def read_rows(path: Path) -> list[Row]:
    """Rows back from a CSV written by :func:`write_csv`."""
    ints = {"dmax", "hset", "maps", "largest", "accepted", "rejected", "early_kept",
            "final_hypotheses", "incorrect", "local_merges", "cached_merges"}
    text = {"fleet", "variant", "merger", "role", "same_as"}
    out = []
    with path.open(newline="") as f:
        for d in csv.DictReader(f):
            kw: dict[str, Any] = {}
            for k, v in d.items():
                kw[k] = v if k in text else None if v == "" else int(v) if k in ints else float(v)
            out.append(Row(**kw))
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m remmerg.tools.experiments_report DIR``: tables.md again from DIR's files."""
    import json
    import sys

    d = Path((argv if argv is not None else sys.argv[1:])[0])
    grids = {"project": read_rows(d / "results.csv")}
    if (d / "results_thesis_rule.csv").exists():
        grids["thesis"] = read_rows(d / "results_thesis_rule.csv")
    meta = json.loads((d / "meta.json").read_text()) if (d / "meta.json").exists() else {}
    analyses = json.loads((d / "analysis.json").read_text())
    (d / "tables.md").write_text(tables_md(grids, read_rows(d / "comparisons.csv"), analyses,
                                           meta) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""tools/bench mergers: the tables computed from per-pair records."""

from __future__ import annotations

from typing import Any

from remmerg.tools.benchmarks.mergers import (
    BenchConfig,
    _accuracy_table,
    _miss_table,
    _ratio_lines,
    _simulate,
)


def _m(score: float | None, ok: bool, time: float, *, rule: bool | None = None,
       cells: float = 0.5) -> dict[str, Any]:
    rec: dict[str, Any] = {"score": score, "ok": ok, "ok_map": ok, "time": time, "cpu": time / 2,
                           "map_cells": cells, "deg": 0.1, "stats": {}, "best": None}
    if rule is not None:
        rec["rule_accepted"] = rule
    return rec


def _cfg(names: tuple[str, ...]) -> BenchConfig:
    return BenchConfig(maps=None, seeds=1, robots=4, duration=300.0, mergers=names,  # type: ignore[arg-type]
                       sizes=(), reps=1, min_overlap=0.3, records=None, time_map="x")


def _records(with_rule: bool) -> list[dict[str, Any]]:
    r = (lambda v: v) if with_rule else (lambda v: None)
    return [
        {"map": "m", "seed": 0, "overlap": 0.8, "truth_score": 0.99, "mergers": {
            "features": _m(0.97, True, 0.010, rule=r(True)),
            "auto": _m(0.97, True, 0.012, rule=r(True))}},
        {"map": "m", "seed": 0, "overlap": 0.5, "truth_score": 0.93, "mergers": {
            "features": _m(0.96, False, 0.010, rule=r(False), cells=9.0),  # wrong, refused by the rule
            "auto": _m(0.98, True, 0.030, rule=r(True))}},
        {"map": "m", "seed": 0, "overlap": 0.0, "truth_score": 0.0, "mergers": {
            "features": _m(0.70, False, 0.010, rule=r(False), cells=99.0),
            "auto": _m(0.955, False, 0.040, rule=r(True), cells=99.0)}},  # wrong and accepted
    ]


def test_accuracy_table_counts_successes_false_accepts_and_the_rule() -> None:
    table = _accuracy_table(_records(True), _cfg(("features", "auto")), 0.95)
    rows = {line.split(" | ")[0].strip("| "): line for line in table.splitlines()
            if line.startswith("| features") or line.startswith("| auto")}
    assert "success after the rule" in table and "false accepts after the rule" in table
    # features: 1 of 2 right; 1 bare false accept (0.96, 9 cells) that the rule refuses.
    assert rows["features"].startswith("| features | 1/2 = 50.0% | 1/2 = 50.0% | 1/3 = 33.3% | "
                                       "1/3 = 33.3% | 1/2 = 50.0% | 0/3 = 0.0% |")
    # auto: 2 of 2 right; the no-overlap pair is a false accept before and after the rule.
    assert rows["auto"].startswith("| auto | 2/2 = 100.0% | 2/2 = 100.0% | 1/3 = 33.3% | "
                                   "1/3 = 33.3% | 2/2 = 100.0% | 1/3 = 33.3% |")


def test_without_rule_verdicts_the_table_keeps_the_bare_columns_only() -> None:
    table = _accuracy_table(_records(False), _cfg(("features", "auto")), 0.95)
    assert "after the rule" not in table and "| features | 1/2 = 50.0% |" in table


def test_ratio_of_auto_to_the_fastest_single_merger() -> None:
    lines = _ratio_lines(_records(True), ("features", "auto"))
    # auto 82 ms / 3 vs features 30 ms / 3, wall-clock and CPU alike.
    assert any("(features)" in s and "wall-clock" in s and "2.73x" in s for s in lines)
    assert any("CPU" in s and "2.73x" in s for s in lines)
    assert _ratio_lines(_records(True), ("features",)) == []


def test_replayed_policy_stops_at_the_first_accepted_merger() -> None:
    recs = _records(True)
    sims = _simulate(recs, ("features", "auto"), 0.95, stop=True)
    assert [s["time"] for s in sims] == [0.010, 0.010, 0.010 + 0.040]
    assert sims[2]["best"]["score"] == 0.955


def test_miss_table_says_why_each_merger_missed() -> None:
    table = _miss_table(_records(True), _cfg(("features", "auto")), 0.95)
    # One pair with overlap that features misses: right yaw, 9 cells off, its truth
    # scores 0.93 (drifted maps), and no other single merger is in the records.
    assert "oracle (some single merger right on the map): 1/2 = 50.0%" in table
    assert "| features | 1 | 0 | 0 | 1 | 1 | 0 | 0 |" in table
    assert "| auto | 0 | 0 | 0 | 0 | 0 | 0 | 0 |" in table


def test_ceiling_counts_pairs_whose_evalim_optimum_near_the_truth_is_off() -> None:
    from remmerg.tools.benchmarks.mergers import _ceiling_lines

    recs = _records(True)
    assert _ceiling_lines(recs, _cfg(("auto",)), 0.95) == ""  # records without the climb
    for r, (cells, score) in zip(recs, ((0.6, 0.99), (3.1, 0.97), (0.0, 0.0)), strict=True):
        r["climbed_cells"], r["climbed_score"] = cells, score
    line = _ceiling_lines(recs, _cfg(("auto",)), 0.95)
    # Of the 2 overlapping pairs, the first's optimum is on the truth, the second's
    # 3.1 cells off while scoring 0.97: a forced false accept; the no-overlap pair
    # is never one.
    assert "within 2 cells on 1/2 = 50.0%" in line
    assert "> 2 cells off on 1/3 = 33.3%" in line

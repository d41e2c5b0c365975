"""tools/bench service: the memory slope of its samples and its tables (no processes)."""

from __future__ import annotations

import math

import pytest
from remmerg.tools.benchmarks.service import Sampler, _scale_table


def _sampler(rows: list[dict]) -> Sampler:
    s = Sampler(launcher=None, every=30.0)
    s.rows = rows
    return s


def test_memory_is_start_end_and_the_least_squares_slope_per_ten_minutes():
    rows = [{"t": t, "merger_mb": [100.0 + t / 60], "workers_mb": [50.0, 70.0 + (t > 0)],
             "robots_mb": [], "merger_cpu": t / 2, "workers_cpu": 0.0, "robots_cpu": 0.0}
            for t in (0.0, 30.0, 60.0, 90.0)]
    s = _sampler(rows)
    start, end, slope = s.memory("merger")
    assert (start, end) == (100.0, 101.5) and slope == pytest.approx(10.0)  # 1 MiB per minute
    assert s.memory("workers")[:2] == (60.0, 60.5)  # the mean of the group's processes
    assert all(math.isnan(x) for x in s.memory("robots"))  # no such process
    assert s.cpu("merger") == 45.0


def test_the_scale_table_has_a_row_per_run():
    row = {"robots": 4, "robots_from": "replay", "workers": 0, "duration": 60.0,
           "to_one_tree_s": 5.0, "tree_p50": 0.1, "tree_p95": 0.2, "merger_cpu_share": 0.3,
           "worker_cpu_share": 0.0, "robots_cpu_share": 0.05, "bench_cpu_share": 0.01,
           "attempts_per_s": 0.5, "worker_merges_per_s": 0.0, "worker_cpu_per_merge": math.nan,
           "merger_cpu_per_attempt": 0.6, "map_bytes_per_s": 4000.0, "tree_bytes_per_s": 9000.0,
           "work_bytes_out_per_s": 0.0, "work_bytes_in_per_s": 0.0,
           "merger_mb": (100.0, 110.0), "worker_mb": (math.nan, math.nan), "robot_mb": (80.0, 81.0),
           "slope_mb_per_10min": {"merger": 100.0, "workers": math.nan, "robots": 10.0},
           "loads": [[1.0, 1.0, 1.0], [2.0, 1.0, 1.0]], "load": 2.0}
    lines = _scale_table([row, {**row, "workers": 2, "worker_cpu_share": 0.2,
                                "worker_merges_per_s": 1.5, "worker_cpu_per_merge": 0.1}]).splitlines()
    assert len(lines) == 4 and all(line.count("|") == lines[0].count("|") for line in lines)
    assert "| 4 | replay | 0 | 60 | 5 |" in lines[2] and "100 -> 110 (+100.0)" in lines[2]
    assert "1.0-2.0 |" in lines[2] and "| 1.50 | 0.10 |" in lines[3]


def test_bench_memory_plans() -> None:
    from remmerg.tools.benchmarks.memory import DEFAULT_PLAN, parse_plan

    assert parse_plan("300:3,898/899:4") == [300, 300, 300, 898, 899, 898, 899]
    assert parse_plan("5") == [5]
    plan = parse_plan(DEFAULT_PLAN)
    assert plan[:12] == [320] * 12 and plan[-2:] == [620, 620] and len(plan) == 12 + 2 * 15
    with pytest.raises(ValueError):
        parse_plan("3:-1")

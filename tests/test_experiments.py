"""``remmerg experiments``: the grid, every measure, the hypothesis-set analysis, bad input.

The fleet is test_engine's staged fleet (three robots, three stages, an exhaustive
merger): with the thesis's bare rule its first stage is ambiguous, a wrong merge
is made there and deleted later, and the final tree is one right hypothesis over
all three maps -- the answers are known by construction.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from remmerg.tools import cmd_experiments, experiments_report
from remmerg.tools.experiments import (
    THESIS_RULE,
    Config,
    known_overrides,
    measures,
    thesis_grid,
)
from remmerg.tools.judging import Judge
from test_engine import RES, STAGES, TRUTH, GridMerger, crop

import remmerg.local_merging.local_merger
from remmerg.global_merging.engine import EngineParams
from remmerg.global_merging.events import Event
from remmerg.global_merging.possibility import (
    Edge,
    enumerate_hypotheses,
    possibility_sets,
    set_poses,
)
from remmerg.local_merging.hough import HoughMerger
from remmerg.local_merging.local_merger import MergeOptions
from remmerg.local_merging.memo import MemoMerger
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import write_map
from remmerg.maps.transform import Rigid2D


@pytest.fixture(autouse=True)
def grid_merger(monkeypatch):
    monkeypatch.setitem(remmerg.local_merging.local_merger._REGISTRY, "grid", GridMerger)


def write_fleet(root: Path, *, truth: dict[str, Rigid2D] | None = TRUTH) -> Path:
    for name in STAGES[0]:
        d = root / name
        d.mkdir(parents=True)
        for k, stage in enumerate(STAGES):
            write_map(crop(name, *stage[name]), d / f"stage_{k:02d}.yaml")
    if truth is not None:
        (root / "truth.json").write_text(json.dumps({"maps": {n: t.as_dict()
                                                             for n, t in truth.items()}}))
    return root


# -- the grid ---------------------------------------------------------------------
def test_the_default_grid_is_the_thesis_s_36_configurations():
    grid = thesis_grid()
    assert len(grid) == 36
    assert {c.d_max for c in grid} == {0, 1, 2, 3}
    assert {c.threshold for c in grid} == {0.93, 0.95, 0.97}
    assert {c.hset for c in grid} == {8, 16, 24}
    assert [c.d_max for c in grid[:9]] == [0] * 9  # d_max slowest, as the tables
    p = grid[0].params()
    assert (p.d_max, p.threshold, p.hset, p.merger) == (0, 0.93, 8, "hough")
    assert p.ambiguity == EngineParams().ambiguity  # the project's rule unless a variant says


def test_the_thesis_rule_variant_turns_the_project_s_additions_off():
    p = Config(2, 0.95, 16, "thesis-rule").params()
    for name, value in known_overrides(THESIS_RULE).items():
        assert getattr(p, name) == value
    assert Config(2, 0.95, 16, "adaptive").params().threshold_for(4) == pytest.approx(0.946)


# -- the measures -------------------------------------------------------------------
def tiny(n: int = 12) -> OccupancyGrid:
    states = np.zeros((n, n), np.int8)
    states[0, :] = 100
    return OccupancyGrid.from_states(states, RES)


def test_measures_from_a_log_whose_answers_are_known():
    ident = Rigid2D.identity()
    ev = [
        (0, Event("accept", 1, "A", "B", "h1", ident)),
        (0, Event("accept", 1, "C", "D", "h2", ident)),
        (1, Event("accept", 2, "h1", "E", "h3", ident)),
        (2, Event("delete", 3, "A", "B", "h1", ident, reason="score 0.9 < threshold 0.95")),
        (2, Event("delete", 3, "h1", "E", "h3", ident, reason="depends on deleted h1")),
        (2, Event("accept", 3, "h2", "A", "h4", ident)),
    ]
    summary = {"largest": 3, "hypotheses": [
        {"id": "h2", "left": "C", "right": "D", "x": 0.0, "y": 0.0, "yaw": 0.0},
        {"id": "h4", "left": "h2", "right": "A", "x": 0.0, "y": 0.0, "yaw": 0.0}]}
    maps = {n: tiny() for n in "ABCDE"}
    # C, D and E share a frame; A's true frame is 5 m away: h4 (C + A) is wrong.
    truth = {n: Rigid2D.identity() for n in "BCDE"} | {"A": Rigid2D(5.0, 0.0, 0.0)}
    judge = Judge(type("F", (), {"maps": maps, "truth": truth})(), 3.0, 3.0)
    m = measures(ev, 2, summary, 5, judge)
    assert m["largest_pct"] == pytest.approx(60.0)  # 3 of 5 maps
    assert m["accepted"] == 4
    assert m["rejected"] == 1 and m["rejected_pct"] == pytest.approx(25.0)  # h1, not h3
    assert m["early_kept"] == 1 and m["early_kept_pct"] == pytest.approx(25.0)  # h2 only
    assert m["incorrect"] == 1 and m["incorrect_pct"] == pytest.approx(50.0)
    assert measures(ev, 2, summary, 5, None)["incorrect_pct"] is None
    empty = measures([], 2, {"largest": 1, "hypotheses": []}, 5, None)
    assert (empty["rejected_pct"], empty["early_kept_pct"]) == (0.0, 0.0)
    assert empty["largest_pct"] == 0.0  # lone maps: no hypothesis, as the thesis counts


# -- the full hypothesis set ------------------------------------------------------------
def scorer(edges: set[frozenset[int]], score: float = 1.0, three: float | None = None):
    """Joins possible when an edge links the two sides; score ``three`` for 3-map joins."""
    def join(m1: int, m2: int) -> float | None:
        if not any(m1 >> a & 1 and m2 >> b & 1 or m1 >> b & 1 and m2 >> a & 1
                   for a, b in map(tuple, edges)):
            return None
        return three if three is not None and (m1 | m2).bit_count() == 3 else score
    return join


def test_a_complete_graph_allows_every_tree():
    names = list("ABCD")
    edges = {frozenset((i, j)) for i in range(4) for j in range(i + 1, 4)}
    hs = enumerate_hypotheses(names, scorer(edges), lambda k: 0.95)
    # (2k - 3)!! trees over k labelled maps, C(4, k) sets of k maps.
    assert hs.level_counts() == {2: 6, 3: 4 * 3, 4: 15}
    assert hs.largest() == 4 and sum(hs.deadlocks().values()) == 0
    assert all(v == pytest.approx(50.0) for v in hs.map_shares()[2].values())


def test_a_path_and_an_isolated_map_deadlock_everything():
    names = list("ABCD")  # A - B - C, D alone
    hs = enumerate_hypotheses(names, scorer({frozenset((0, 1)), frozenset((1, 2))}),
                              lambda k: 0.95)
    assert hs.level_counts() == {2: 2, 3: 2, 4: 0}  # AB, BC; [AB]+C and A+[BC]
    assert hs.deadlocks() == {2: 2, 3: 2}  # no hypothesis holds D: all are deadlocks
    shares = hs.map_shares()
    assert shares[2] == {"A": 50.0, "B": 100.0, "C": 50.0, "D": 0.0}
    assert shares[0]["A"] == pytest.approx(75.0) and shares[0]["D"] == 0.0
    assert hs.largest_sets() == [["A", "B", "C"]]
    closed = enumerate_hypotheses(names[:3], scorer({frozenset((0, 1)), frozenset((1, 2))}),
                                  lambda k: 0.95)
    assert closed.deadlocks() == {2: 0}


def test_the_adaptive_threshold_admits_a_join_just_under_the_fixed_one():
    edges = {frozenset((0, 1)), frozenset((1, 2))}
    fixed = EngineParams(threshold=0.95, adaptive=False)
    adaptive = EngineParams(threshold=0.95, adaptive=True)
    join = scorer(edges, three=0.949)
    assert enumerate_hypotheses("ABC", join, fixed.threshold_for).largest() == 2
    hs = enumerate_hypotheses("ABC", join, adaptive.threshold_for)
    assert hs.largest() == 3 and hs.deadlocks() == {2: 0}
    capped = enumerate_hypotheses("ABC", join, adaptive.threshold_for, max_joins=1)
    assert capped.truncated


def test_possibility_sets_and_poses_along_the_edges():
    t1, t2 = Rigid2D(1.0, 0.0, math.pi / 2), Rigid2D(0.0, 2.0, 0.3)
    edges = [Edge("A", "B", t1, 0.97), Edge("B", "C", t2, 0.96)]
    assert possibility_sets(list("ABCD"), edges) == [["A", "B", "C"], ["D"]]
    poses = set_poses(["A", "B", "C"], edges)
    assert poses["C"].close_to(t1 @ t2, dist=1e-9, angle=1e-9)


# -- the shared local merges ------------------------------------------------------------
def test_hough_searches_alike_for_every_threshold_and_hset_8_and_16():
    h = HoughMerger()
    key = h.proposal_key
    assert key(MergeOptions(hset=8, threshold=0.93)) == key(MergeOptions(hset=16, threshold=0.97))
    assert key(MergeOptions(hset=16)) != key(MergeOptions(hset=24))
    assert key(MergeOptions(d_max=1)) != key(MergeOptions(d_max=2))
    g = GridMerger()  # the base: every option matters
    assert g.proposal_key(MergeOptions(threshold=0.93)) != g.proposal_key(MergeOptions())


def test_a_remembered_search_gives_the_fresh_answer_and_still_skips_rejected():
    a, b = crop("A", *STAGES[-1]["A"]), crop("B", *STAGES[-1]["B"])
    memo = MemoMerger(GridMerger())
    fresh = GridMerger().propose(a, b, (), MergeOptions(hset=8))
    first = memo.propose(a, b, (), MergeOptions(hset=8))
    again = memo.propose(a, b, (), MergeOptions(hset=8))
    assert (memo.misses, memo.hits) == (1, 1)
    assert first.candidates == fresh.candidates == again.candidates
    best = first.best.transform
    skipped = memo.propose(a, b, (best,), MergeOptions(hset=8))
    assert memo.hits == 2 and all(not c.transform.close_to(best, dist=0.1, angle=0.02)
                                  for c in skipped.candidates)


# -- the command ------------------------------------------------------------------------
def test_the_command_measures_the_staged_fleet(tmp_path, capsys):
    fleet = write_fleet(tmp_path / "staged")
    out = tmp_path / "out"
    argv = [str(fleet), "--out", str(out), "--merger", "grid", "--dmax", "2", "--threshold",
            "0.95", "--hset", "8,16", "--steps", "3", "--compare", "thesis-rule", "-q", "--json"]
    assert cmd_experiments.main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {(r["hset"], r["variant"]): r for r in doc["rows"] + doc["comparisons"]}
    assert set(rows) == {(8, ""), (16, ""), (16, "thesis-rule")}
    bare = rows[16, "thesis-rule"]
    # The thesis's rule: a wrong merge on stage 0, deleted later; one right tree at the end.
    assert bare["largest_pct"] == 100.0 and bare["incorrect_pct"] == 0.0
    assert bare["rejected"] >= 1 and 0.0 < bare["rejected_pct"] < 100.0
    assert bare["early_kept_pct"] < 100.0
    with (out / "results.csv").open() as f:
        table = list(csv.DictReader(f))
    assert list(table[0])[:10] == ["fleet", "dmax", "threshold", "hset", "maps", "largest_pct",
                                   "incorrect_pct", "rejected_pct", "early_kept_pct", "seconds"]
    assert len(table) == 2 and table[0]["fleet"] == "staged" and table[0]["maps"] == "3"
    for name in ("tables.md", "comparisons.csv", "analysis.json", "heat_largest_pct.png",
                 "global_staged.png"):
        assert (out / name).stat().st_size > 0
    (analysis,) = json.loads((out / "analysis.json").read_text())
    assert analysis["fixed"]["largest"] >= analysis["remmerg_largest"] or analysis["fixed"]["truncated"]
    report = (out / "tables.md").read_text()
    assert "Thesis (mean over its three environments)" in report
    assert experiments_report.main([str(out)]) == 0  # the report again, from the files
    assert (out / "tables.md").read_text() == report


def test_a_fleet_without_truth_leaves_incorrect_empty(tmp_path, capsys):
    fleet = write_fleet(tmp_path / "bare", truth=None)
    argv = [str(fleet), "--out", str(tmp_path / "o"), "--merger", "grid", "--dmax", "2",
            "--threshold", "0.95", "--hset", "8", "--steps", "1", "--compare", "none",
            "--no-analysis", "-q", "--json"]
    assert cmd_experiments.main(argv) == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    assert row["incorrect_pct"] is None
    assert (tmp_path / "o" / "results.csv").read_text().splitlines()[1].split(",")[6] == ""


@pytest.mark.parametrize("extra, needle", [
    ([], "no FLEET given"),
    (["FLEET", "--dmax", ","], "--dmax: empty list"),
    (["FLEET", "--threshold", ""], "--threshold: empty list"),
    (["FLEET", "--hset", "0"], "--hset: '0' is not"),
    (["FLEET", "--threshold", "high"], "--threshold: 'high' is not"),
    (["BARE", "--measures", "largest,incorrect"], "no truth.json, which --measures incorrect"),
    (["MISSING"], "not a fleet directory"),
    (["EMPTY"], "no robot directory"),
    (["FLEET", "--compare", "magic"], "--compare: 'magic' is not"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, needle):
    paths = {"FLEET": write_fleet(tmp_path / "f"), "BARE": write_fleet(tmp_path / "b", truth=None),
             "MISSING": tmp_path / "nowhere", "EMPTY": tmp_path / "empty"}
    (tmp_path / "empty").mkdir()
    argv = [str(paths.get(a, a)) for a in extra] + ["--out", str(tmp_path / "o")]
    assert cmd_experiments.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "o").exists()


def test_help(capsys):
    with pytest.raises(SystemExit) as exc:
        cmd_experiments.main(["--help"])
    assert exc.value.code == 0
    assert "--threshold LIST" in capsys.readouterr().out

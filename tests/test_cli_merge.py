"""``remmerg merge``: JSON shape, staged input, --out, --log, bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from remmerg.tools import cmd_merge
from test_engine import STAGES, GridMerger, crop, true_rel

import remmerg.local_merging.local_merger
from remmerg.maps.mapio import read_map, write_map
from remmerg.maps.transform import Rigid2D


@pytest.fixture(autouse=True)
def grid_merger(monkeypatch):
    """Make the test merger available by name, for these tests only."""
    monkeypatch.setitem(remmerg.local_merging.local_merger._REGISTRY, "grid", GridMerger)


def staged_fleet(root: Path) -> list[Path]:
    """One directory per robot, stage_00.yaml ... (the staged fleet of test_engine)."""
    dirs = []
    for name in STAGES[0]:
        d = root / name
        d.mkdir(parents=True)
        for k, stage in enumerate(STAGES):
            write_map(crop(name, *stage[name]), d / f"stage_{k:02d}.yaml")
        dirs.append(d)
    return dirs


def run_json(capsys, argv: list[str]) -> dict:
    assert cmd_merge.main(argv + ["--json", "--merger", "grid", "-q"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    return json.loads(out)


def test_staged_fleet_json_shape_out_and_log(tmp_path, capsys):
    dirs = staged_fleet(tmp_path / "fleet")
    out_dir = tmp_path / "global"
    # The thesis's acceptance rule (no ambiguity / overlap guards), so stage 0's
    # ambiguous merges are made and later undone.
    thesis = ["--ambiguity", "0", "--accept-overlap", "0"]
    doc = run_json(capsys, [str(d) for d in dirs] + ["--steps", "3", "--out", str(out_dir), "--log",
                                                     *thesis])
    assert {"hypotheses", "roots", "rejected", "maps", "largest"} <= set(doc)
    for h in doc["hypotheses"]:
        assert {"id", "left", "right", "x", "y", "yaw", "score"} <= set(h)
    for r in doc["rejected"]:
        assert {"left", "right", "x", "y", "yaw", "score"} <= set(r)
    assert doc["largest"] == 3 and len(doc["roots"]) == 1 and doc["rejected"]
    assert set(doc["maps"]) == {"A", "B", "C"}
    (root,) = doc["roots"]
    frame = [m for m, p in doc["maps"].items() if p == {"root": root, "x": 0.0, "y": 0.0, "yaw": 0.0}]
    assert frame, "the root's frame is its leftmost map's"
    for m, p in doc["maps"].items():
        assert Rigid2D(p["x"], p["y"], p["yaw"]).close_to(true_rel(frame[0], m), dist=0.15,
                                                          angle=math.radians(3))
    glob = read_map(out_dir / f"{root}.yaml")
    assert glob.known_count() >= max(read_map(d / "stage_02.yaml").known_count() for d in dirs)


def test_the_remmerg_command_exits_2_on_a_missing_map(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "remmerg.tools.cli", "merge",
                           str(tmp_path / "nope.yaml"), "--json"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        f"remmerg merge: error: {tmp_path / 'nope.yaml'}: no such file or directory"]


def test_log_is_readable_on_stderr(tmp_path, capsys):
    dirs = staged_fleet(tmp_path / "fleet")
    assert cmd_merge.main([str(d) for d in dirs] + ["--steps", "2", "--log", "-q", "--merger",
                                                    "grid", "--ambiguity", "0"]) == 0
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert any(" accept " in ln for ln in lines) and any(" delete " in ln for ln in lines)
    assert all(ln.startswith("[") for ln in lines)
    assert "largest holds 3" in cap.out


def test_final_map_files_as_inputs(tmp_path, capsys):
    paths = []
    for name in ("A", "C"):
        paths.append(write_map(crop(name, *STAGES[2][name]), tmp_path / f"{name}.yaml"))
    doc = run_json(capsys, [str(p) for p in paths] + ["--steps", "2"])
    assert doc["largest"] == 2 and set(doc["maps"]) == {"A", "C"}


@pytest.mark.parametrize("make_bad, needle", [
    (lambda d: d / "missing.yaml", "no such file"),
    (lambda d: (d / "empty").mkdir() or d / "empty", "holds no map YAML"),
    (lambda d: (d / "bad.yaml").write_text("image: [\n") and d / "bad.yaml", "bad.yaml"),
    (lambda d: (d / "x.txt").write_text("hi") and d / "x.txt", "not a map YAML"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, make_bad, needle):
    good = write_map(crop("A", 0, 30), tmp_path / "A.yaml")
    bad = make_bad(tmp_path)
    assert cmd_merge.main([str(good), str(bad), "--merger", "grid", "--json"]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert len(cap.err.strip().splitlines()) == 1 and needle in cap.err


def test_bad_options_exit_2(tmp_path, capsys):
    good = write_map(crop("A", 0, 30), tmp_path / "A.yaml")
    for extra in (["--threshold", "2"], ["--merger", "nope"], ["--steps", "-1"],
                  ["--ambiguity", "-1"], ["--recheck-guard", "-0.1"], ["--recheck-guard", "nan"]):
        assert cmd_merge.main([str(good), *extra]) == 2
    assert cmd_merge.main([str(good), str(good), "--merger", "grid"]) == 2  # same robot twice
    with pytest.raises(SystemExit) as exc:
        cmd_merge.main(["--bogus"])
    assert exc.value.code == 2
    capsys.readouterr()


def test_a_map_with_no_known_cell_is_its_own_root(tmp_path, capsys):
    from remmerg.maps.grid import OccupancyGrid

    empty = write_map(OccupancyGrid(np.zeros((5, 5), np.float32), 0.1), tmp_path / "E.yaml")
    good = write_map(crop("A", 0, 30), tmp_path / "A.yaml")
    doc = run_json(capsys, [str(good), str(empty)])
    assert sorted(doc["roots"]) == ["A", "E"] and doc["largest"] == 1


def test_the_account_says_why_two_roots_stay_apart(tmp_path, capsys):
    # Two robots in a room that looks the same after a half-turn: the truth has a
    # rival as good, so the rule keeps them apart, and the account says so with
    # the closest call's score and reason.
    from test_rivals import symmetric_room, window

    world = symmetric_room()
    paths = [write_map(window(world, 0, 80), tmp_path / "A.yaml"),
             write_map(window(world, 0, 80, frame_x=3.0), tmp_path / "B.yaml")]
    assert cmd_merge.main([str(p) for p in paths] + ["--steps", "2", "--merger", "hough", "-q"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("2 root(s) over 2 map(s); largest holds 1")
    i = lines.index("kept apart (the closest refused placement between two roots):")
    (apart,) = lines[i + 1:]
    assert apart.startswith("  A | B: ") and "ambiguous" in apart


def test_kept_apart_takes_the_latest_closest_call_and_skips_split_sides():
    from remmerg.tools.cmd_merge import Refusal, kept_apart

    summary = {"roots": ["h1", "C", "D"],
               "maps": {"A": {"root": "h1"}, "B": {"root": "h1"}, "C": {"root": "C"},
                        "D": {"root": "D"}}}
    fs = frozenset
    refusals = [Refusal(1, fs({"A"}), fs({"C"}), 0.99, "early, on smaller maps"),
                Refusal(5, fs({"C"}), fs({"A", "B"}), 0.90, "later, weaker"),
                Refusal(5, fs({"C"}), fs({"B"}), 0.93, "later, the closest"),
                Refusal(6, fs({"A"}), fs({"B"}), 0.97, "inside one root: not apart"),
                Refusal(7, fs({"A", "X"}), fs({"D"}), 0.99, "a side with a map gone")]
    assert [(a, b, r.reason) for a, b, r in kept_apart(summary, refusals)] == [
        ("h1", "C", "later, the closest")]

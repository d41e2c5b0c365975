"""``remmerg pair``: the JSON of the CLI contract, the table, exit statuses."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from remmerg.tools import cmd_pair
from remmerg.tools.cli import main as remmerg_main
from test_hough import OFFICE, error, moved_map, plan_map

from remmerg.local_merging.local_merger import available_mergers
from remmerg.maps.grid import FREE
from remmerg.maps.transform import Rigid2D

TRUTH = Rigid2D(1.2, -0.7, math.radians(35.0))


@pytest.fixture
def pair(tmp_map):
    a = plan_map(OFFICE, region=(0, 0, 7.5, 7))
    b = moved_map(OFFICE, TRUTH, region=(3, 0, 10, 7))
    pa = tmp_map(a.states(), "a", resolution=a.resolution,
                 origin=(a.origin.x, a.origin.y, a.origin.yaw))
    pb = tmp_map(b.states(), "b", resolution=b.resolution,
                 origin=(b.origin.x, b.origin.y, b.origin.yaw))
    return a, b, pa, pb


def run_json(capsys, argv):
    code = cmd_pair.main(argv)
    out = capsys.readouterr()
    assert code == 0, out.err
    lines = out.out.strip().splitlines()
    assert len(lines) == 1  # exactly one JSON object on stdout
    return json.loads(lines[0]), out.err


def test_json_shape_and_answer(pair, capsys):
    a, b, pa, pb = pair
    doc, err = run_json(capsys, [str(pa), str(pb), "--merger", "hough", "--hset", "5", "--json"])
    assert set(doc) == {"accepted", "best", "candidates"}
    assert set(doc["best"]) == {"x", "y", "yaw", "score"}
    assert 1 <= len(doc["candidates"]) <= 5
    assert all(set(c) == {"x", "y", "yaw", "score"} for c in doc["candidates"])
    assert doc["best"] == doc["candidates"][0]
    scores = [c["score"] for c in doc["candidates"]]
    assert scores == sorted(scores, reverse=True)
    assert doc["best"]["score"] >= 0.95
    best = Rigid2D(doc["best"]["x"], doc["best"]["y"], doc["best"]["yaw"])
    d, ang = error(a, b, best, TRUTH)
    assert d <= 1.0 and ang <= 1.0
    assert doc["accepted"] is True
    assert "merger hough" in err  # progress goes to stderr


def test_threshold_decides_accepted(pair, capsys):
    _, _, pa, pb = pair
    doc, _ = run_json(capsys, [str(pa), str(pb), "--merger", "hough", "--threshold", "1.0",
                               "--json", "-q"])
    assert doc["accepted"] is (doc["best"]["score"] >= 1.0)


def test_an_ambiguous_best_is_not_accepted_unless_the_guards_are_off(tmp_map, capsys):
    # A room that looks the same after a half-turn: both placements score ~1.
    from test_rivals import RES, symmetric_room

    w = symmetric_room()
    pa = tmp_map(w, "a", resolution=RES)
    pb = tmp_map(w, "b", resolution=RES, origin=(3.0, 0.0, 0.0))
    doc, err = run_json(capsys, [str(pa), str(pb), "--merger", "hough", "--json"])
    assert doc["best"]["score"] >= 0.95 and doc["accepted"] is False
    assert "refused: ambiguous" in err
    doc, _ = run_json(capsys, [str(pa), str(pb), "--merger", "hough", "--json", "-q",
                               "--ambiguity", "0", "--accept-overlap", "0"])
    assert doc["accepted"] is True  # the thesis's bare threshold


@pytest.mark.parametrize("flag", ["--ambiguity", "--accept-overlap", "--decisive-floor"])
def test_guard_flags_are_checked(pair, capsys, flag):
    _, _, pa, pb = pair
    assert cmd_pair.main([str(pa), str(pb), flag, "1.5"]) == 2
    assert "must lie in [0, 1]" in capsys.readouterr().err


def test_a_negative_wall_length_is_refused_in_one_line(pair, capsys):
    _, _, pa, pb = pair
    assert cmd_pair.main([str(pa), str(pb), "--min-shared-walls", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--min-shared-walls must be >= 0 metres" in err and len(err.strip().splitlines()) == 1


def test_no_match_is_null_best(tmp_map, capsys):
    a = plan_map(OFFICE)
    pa = tmp_map(a.states(), "a", origin=(a.origin.x, a.origin.y, 0.0))
    pf = tmp_map(np.full((40, 40), FREE, np.int8), "free")
    doc, _ = run_json(capsys, [str(pa), str(pf), "--merger", "hough", "--json", "-q"])
    assert doc == {"accepted": False, "best": None, "candidates": []}
    assert cmd_pair.main([str(pa), str(pf), "--merger", "hough", "-q"]) == 0
    assert "no match: map b has no occupied cells" in capsys.readouterr().out


def test_table_output(pair, capsys):
    _, _, pa, pb = pair
    assert cmd_pair.main([str(pa), str(pb), "--merger", "hough", "--hset", "3", "-q"]) == 0
    out = capsys.readouterr().out
    assert "yaw (deg)" in out and "best accepted at threshold 0.95: score" in out
    assert len([ln for ln in out.splitlines() if ln.strip()[:1].isdigit()]) <= 3


def test_through_the_dispatcher(pair, capsys):
    _, _, pa, pb = pair
    assert remmerg_main(["pair", str(pa), str(pb), "--merger", "hough", "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["accepted"] is True


def test_default_merger_follows_the_contract():
    expected = "auto" if "auto" in available_mergers() else "hough"
    assert cmd_pair.default_merger() == expected
    cfg = cmd_pair.parse_config(["a.yaml", "b.yaml"])
    assert cfg.merger == expected and cfg.hset == 16 and cfg.d_max == 2 and cfg.threshold == 0.95


def test_missing_file_exits_2_with_one_line(pair, tmp_path, capsys):
    _, _, pa, _ = pair
    missing = tmp_path / "nope.yaml"
    assert cmd_pair.main([str(pa), str(missing), "--json"]) == 2
    err = capsys.readouterr()
    assert err.out == ""
    lines = err.err.strip().splitlines()
    assert lines[-1].startswith("remmerg pair: error:") and "nope.yaml" in lines[-1]
    assert "Traceback" not in err.err


def test_malformed_yaml_exits_2(pair, tmp_path, capsys):
    _, _, pa, _ = pair
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: [unclosed\n")
    assert cmd_pair.main([str(pa), str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "Traceback" not in err


@pytest.mark.parametrize("args", [["--hset", "0"], ["--threshold", "1.5"], ["--dmax", "-1"],
                                  ["--merger", "no-such-merger"]])
def test_bad_options_exit_2(pair, capsys, args):
    _, _, pa, pb = pair
    assert cmd_pair.main([str(pa), str(pb), *args]) == 2
    assert "remmerg pair: error:" in capsys.readouterr().err


#: Top-level packages a ``remmerg pair`` process never needs: the node's I/O
#: (zenoh, msgpack, serial, bags), the experiments' progress bar, PyYAML and
#: logging (map files are read without them), concurrent.futures.
NOT_IMPORTED_BY_PAIR = ("zenoh", "msgpack", "serial", "rosbags", "tqdm", "yaml", "logging",
                        "concurrent")
#: ... nor these parts of remmerg: the node package, the engine, other commands.
NOT_IMPORTED_BY_PAIR_REMMERG = ("remmerg.node", "remmerg.global_merging", "remmerg.robot_side",
                                "remmerg.codec", "remmerg.tools.cmd_merge", "remmerg.tools.sim",
                                "remmerg.tools.experiments", "remmerg.maps.render")


def test_a_pair_process_imports_only_what_it_runs(pair):
    import subprocess
    import sys

    _, _, pa, pb = pair
    code = (
        "import sys\n"
        "from remmerg.tools.cli import main\n"
        f"code = main(['pair', {str(pa)!r}, {str(pb)!r}, '--json', '-q'])\n"
        "assert code == 0, code\n"
        "print(' '.join(sorted(sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    mods = out.stdout.strip().splitlines()[-1].split()
    assert "remmerg.local_merging.auto" in mods  # it did run the default merger
    bad = [m for m in mods if m.split(".")[0] in NOT_IMPORTED_BY_PAIR
           or any(m == p or m.startswith(p + ".") for p in NOT_IMPORTED_BY_PAIR_REMMERG)]
    assert bad == []

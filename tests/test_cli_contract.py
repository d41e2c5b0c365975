"""The CLI contract across commands: one error line and exit 2 on every kind of bad input,
one JSON object on stdout, standard map files out (QA regressions of round 2)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from remmerg.tools import cmd_eval, cmd_merge, cmd_pair, dataset, sim
from remmerg.tools.common import write_trinary

from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.maps.mapio import read_map, write_map
from remmerg.maps.transform import Rigid2D

ROS_KEYS = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}


def _room() -> np.ndarray:
    s = np.full((40, 50), UNKNOWN, np.int8)
    s[3:37, 3:47] = FREE
    s[3, 3:47] = s[36, 3:47] = OCCUPIED
    s[3:37, 3] = s[3:37, 46] = OCCUPIED
    s[10:25, 20] = OCCUPIED
    s[18, 20:35] = OCCUPIED
    return s


def call(main: Callable[[list[str]], int], argv: list[str]) -> int:
    """Exit status of ``main(argv)``, argparse's SystemExit included."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.fixture
def maps(tmp_path: Path, tmp_map) -> dict[str, Path]:
    """A good map and one file for every kind of bad input."""
    good = tmp_map(_room(), "good", resolution=0.1)
    text = good.read_text()
    out = {"good": good, "good2": tmp_map(_room(), "good2", resolution=0.1)}
    out["missing"] = tmp_path / "missing.yaml"
    out["directory"] = tmp_path / "dir.yaml"
    out["directory"].mkdir()
    for name, body in {
        "garbage": "image: [unclosed\n  : : :\n",
        "no_resolution": "\n".join(ln for ln in text.splitlines() if "resolution" not in ln),
        "nan_origin": text.replace("origin: [0.0, 0.0, 0.0]", "origin: [.nan, 0.0, 0.0]"),
        "empty_file": "",
    }.items():
        out[name] = tmp_path / f"{name}.yaml"
        out[name].write_text(body)
    pgm = good.with_suffix(".pgm").read_bytes()
    (tmp_path / "short.pgm").write_bytes(pgm[: len(pgm) // 2])  # header says more than it holds
    out["short_image"] = tmp_path / "short.yaml"
    out["short_image"].write_text(text.replace("good.pgm", "short.pgm"))
    out["empty_map"] = tmp_map(np.full((10, 10), UNKNOWN, np.int8), "empty", resolution=0.1)
    return out


def assert_one_error_line(capsys, *names: str) -> str:
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert "Traceback" not in cap.err
    for n in names:
        assert n in lines[0], (n, lines[0])
    return lines[0]


BAD_MAPS = ["missing", "directory", "garbage", "no_resolution", "nan_origin", "empty_file",
            "short_image"]


@pytest.mark.parametrize("case", BAD_MAPS + ["empty_map"])
@pytest.mark.parametrize("command", ["eval", "pair"])
def test_bad_map_gives_one_line_naming_the_file(maps, capsys, case, command):
    bad = maps[case]
    argv = [str(maps["good"]), str(bad), "--json"]
    if command == "eval":
        code = call(cmd_eval.main, [*argv, "--x", "0", "--y", "0", "--yaw", "0"])
    else:
        code = call(cmd_pair.main, [*argv, "-q"])
    assert code == 2
    line = assert_one_error_line(capsys, bad.name)
    if case == "directory":
        assert "is a directory" in line  # not an errno dump


@pytest.mark.parametrize("case", BAD_MAPS)
def test_merge_bad_map_gives_one_line(maps, capsys, case):
    assert call(cmd_merge.main, [str(maps["good"]), str(maps[case]), "--json", "-q"]) == 2
    assert_one_error_line(capsys, maps[case].name)


@pytest.mark.parametrize("command,argv,option", [
    ("pair", ["--hset", "-1"], "--hset"), ("pair", ["--dmax", "-1"], "--dmax"),
    ("pair", ["--threshold", "2"], "--threshold"), ("pair", ["--hset", "abc"], "--hset"),
    ("pair", ["--bogus"], "--bogus"), ("eval", ["--wocc", "nan"], "--wocc"),
    ("eval", ["--dmax", "-1"], "--dmax"), ("merge", ["--threshold", "2"], "--threshold"),
    ("merge", ["--steps", "x"], "--steps"), ("merge", ["--hset", "0"], "--hset"),
])
def test_bad_option_gives_one_line_naming_it(maps, capsys, command, argv, option):
    """argparse's own errors too: one line, not the usage block."""
    pair = [str(maps["good"]), str(maps["good2"])]
    if command == "eval":
        code = call(cmd_eval.main, [*pair, "--x", "0", "--y", "0", "--yaw", "0", *argv])
    else:
        code = call({"pair": cmd_pair.main, "merge": cmd_merge.main}[command], [*pair, *argv])
    assert code == 2
    assert_one_error_line(capsys, option)


def test_merge_fails_before_merging_when_out_is_a_file(maps, capsys):
    assert call(cmd_merge.main, [str(maps["good"]), str(maps["good2"]), "--out",
                                 str(maps["good"]), "-q"]) == 2
    assert_one_error_line(capsys, "--out", "not a directory")


def test_merge_empty_final_map_is_its_own_root_with_a_warning(maps, capsys):
    assert cmd_merge.main([str(maps["good"]), str(maps["empty_map"]), "--json"]) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert doc["maps"]["empty"]["root"] == "empty"
    assert any("warning" in ln and "empty.yaml" in ln for ln in cap.err.splitlines())


def _stages(root: Path, name: str, n: int) -> Path:
    d = root / name
    for k in range(n):
        s = np.full((40, 50), UNKNOWN, np.int8)
        s[: 10 + 10 * k] = _room()[: 10 + 10 * k]
        write_map(OccupancyGrid.from_states(s, 0.1), d / f"stage_{k:02d}.yaml")
    return d


def test_merge_mixed_inputs_and_unequal_stage_counts(tmp_path, maps, capsys):
    """A directory of 3 stages, one of 1 and a single YAML: all fed, the short ones keep
    their last map; ids are the directory names and the YAML stem."""
    a, b = _stages(tmp_path, "ra", 3), _stages(tmp_path, "rb", 1)
    assert cmd_merge.main([str(a), str(b), str(maps["good"]), "--steps", "1", "--json", "-q"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    assert set(json.loads(out)["maps"]) == {"ra", "rb", "good"}


def test_merge_duplicate_robot_ids_are_refused(tmp_path, maps, capsys):
    d = _stages(tmp_path, "good", 1)  # same id as maps["good"]'s stem
    assert call(cmd_merge.main, [str(maps["good"]), str(d), "-q"]) == 2
    assert_one_error_line(capsys, "'good'")


@pytest.mark.parametrize("argv,option", [
    (["--robots", "0"], "--robots"), (["--robots", "100000"], "--robots"),
    (["--duration", "-5"], "--duration"), (["--duration", "inf"], "--duration"),
    (["--stages", "0"], "--stages"), (["--spread", "-1"], "--spread"),
    (["--spread", "nan"], "--spread"), (["--robots", "x"], "--robots"),
])
@pytest.mark.parametrize("main", [sim.main, dataset.main])
def test_fleet_commands_bad_options(tmp_path, maps, capsys, argv, option, main):
    base = {"--robots": "2", "--duration": "5", "--out": str(tmp_path / "fleet")}
    for k, v in zip(argv[::2], argv[1::2], strict=True):
        base[k] = v
    assert call(main, [str(maps["good"]), *[x for kv in base.items() for x in kv]]) == 2
    assert_one_error_line(capsys, option)
    assert not (tmp_path / "fleet").exists()


@pytest.mark.parametrize("case", ["directory", "no_resolution", "empty_map", "missing"])
def test_sim_bad_world(tmp_path, maps, capsys, case):
    assert call(sim.main, [str(maps[case]), "--robots", "1", "--duration", "5", "--out",
                           str(tmp_path / "f")]) == 2
    assert_one_error_line(capsys, maps[case].name)


def test_sim_out_is_a_file_fails_before_simulating(tmp_path, maps, capsys):
    assert call(sim.main, [str(maps["good"]), "--robots", "1", "--duration", "5", "--out",
                           str(maps["good"])]) == 2
    assert_one_error_line(capsys, "--out")


def _assert_standard_ros_map(path: Path) -> None:
    doc = yaml.safe_load(path.read_text())
    assert set(doc) == ROS_KEYS and doc["mode"] == "trinary" and doc["negate"] == 0
    assert (doc["occupied_thresh"], doc["free_thresh"]) == (0.65, 0.196)
    img = (path.parent / doc["image"]).read_bytes()
    assert img.startswith(b"P5")
    header_end = img.index(b"255\n") + 4
    assert set(np.unique(np.frombuffer(img[header_end:], np.uint8)).tolist()) <= {0, 205, 254}
    read_map(path)


def test_write_trinary_normalises_thresholds(tmp_path):
    """A grid with a robot's own thresholds (as decoded off the wire) still gives a
    map_saver file 0 / 254 / 205 with the default thresholds, same states."""
    lo = np.zeros((20, 30), np.float32)
    lo[5:15, 5:25] = -2.0
    lo[10, 5:25] = 3.0
    g = OccupancyGrid(lo, 0.1, Rigid2D(1.0, -2.0, 0.0), occupied_thresh=0.562, free_thresh=0.438)
    p = write_trinary(g, tmp_path / "g.yaml")
    _assert_standard_ros_map(p)
    back = read_map(p)
    assert np.array_equal(back.states(), g.states())
    assert back.origin.as_dict() == g.origin.as_dict()


def test_merge_and_sim_write_standard_ros_maps(tmp_path, capsys):
    assert sim.main(["rooms:2", "--robots", "2", "--duration", "20", "--stages", "2",
                     "--out", str(tmp_path / "fleet")]) == 0
    fleet = tmp_path / "fleet"
    assert cmd_merge.main([str(fleet / "robot00"), str(fleet / "robot01"), "--steps", "1",
                           "--out", str(tmp_path / "global"), "--json", "-q"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and json.loads(out)["roots"]
    written = sorted(fleet.rglob("*.yaml")) + sorted((tmp_path / "global").glob("*.yaml"))
    assert len(written) >= 2 + 2 * 2 + 1 + 1  # finals, stages, the world, a global map
    for p in written:
        _assert_standard_ros_map(p)


@pytest.mark.parametrize("argv,option", [
    (["--robots", "0"], "--robots"), (["--duration", "nan"], "--duration"),
    (["--duration", "inf"], "--duration"), (["--speed", "-1"], "--speed"),
    (["--t-max", "-1"], "--t-max"), (["--port", "-1"], "--port"), (["--spread", "-2"], "--spread"),
    (["--param", "foo=1"], "foo"), (["--param", "threshold=2"], "threshold"),
    (["--world", "generated:x"], "--world"), (["--robots", "x"], "--robots"),
])
def test_demo_refuses_bad_flags_before_starting_anything(tmp_path, capsys, argv, option):
    """Each of these used to start the fleet, let the children die, and exit 0."""
    from remmerg.tools import demo

    code = call(demo.main, ["--headless", "--duration", "5", "--out", str(tmp_path / "o"), *argv])
    assert code == 2
    assert_one_error_line(capsys, option)
    assert not (tmp_path / "o").exists()  # nothing was started or written


@pytest.mark.parametrize("case", ["directory", "empty_map", "missing", "no_resolution"])
def test_demo_refuses_a_bad_world(tmp_path, maps, capsys, case):
    from remmerg.tools import demo

    code = call(demo.main, ["--headless", "--duration", "5", "--world", str(maps[case]),
                            "--out", str(tmp_path / "o")])
    assert code == 2
    assert_one_error_line(capsys, maps[case].name)


def test_demo_out_is_a_file(tmp_path, maps, capsys):
    from remmerg.tools import demo

    assert call(demo.main, ["--headless", "--duration", "5", "--out", str(maps["good"])]) == 2
    assert_one_error_line(capsys, "--out")


def test_demo_run_starts_fresh_in_the_same_out(tmp_path):
    """A second run into the same --out must not resume the first run's merger state,
    nor leave the first run's global maps beside its own."""
    from remmerg.tools import demo

    out = tmp_path / "o"
    work = demo.prepare_workdir(out)
    (work / "state" / "merger.state").write_bytes(b"old run")
    (work / "status" / "robot0.json").write_text("{}")
    out.joinpath("tree.json").write_text(json.dumps({"roots": ["h-old", "robot9"]}))
    for name in ("h-old.yaml", "h-old.pgm", "robot9.yaml", "keep.yaml"):
        out.joinpath(name).write_text("x")
    assert demo.prepare_workdir(out) == work
    assert not any((work / "state").iterdir()) and not any((work / "status").iterdir())
    demo._remove_previous_roots(out)
    assert sorted(p.name for p in out.iterdir()) == [".demo", "keep.yaml", "tree.json"]


def test_demo_watch_reports_children_that_died():
    """run() exits 1 on these (it used to print 'stopped' and exit 0)."""
    import threading

    from remmerg.tools import demo

    class Col:
        tree = None

        def pump(self, timeout: float) -> None:
            pass

        def refresh(self) -> None:
            pass

    class Launch:
        def dead(self) -> list[str]:
            return ["robot1 (exit 1)"]

    cfg = demo.DemoConfig(duration=5.0)
    assert demo._watch(cfg, Col(), Launch(), threading.Event()) == ["robot1 (exit 1)"]  # type: ignore[arg-type]


@pytest.mark.parametrize("argv,option", [
    (["--room", "-1", "3"], "--room"), (["--room", "nan", "3"], "--room"),
    (["--speedup", "nan"], "--speedup"), (["--max-seconds", "-1"], "--max-seconds"),
    (["--encoder-start", "70000"], "--encoder-start"), (["--start", "0", "nan", "0"], "--start"),
    (["--noise", "2"], "--noise"),
])
def test_emulator_bad_flags(capsys, argv, option):
    """--room -1 3 was a traceback; --max-seconds -1 ran and exited 0."""
    from remmerg.tools import roomba_emulator

    assert call(roomba_emulator.main, argv) == 2
    assert_one_error_line(capsys, option)


def test_emulator_world_is_a_directory(maps, capsys):
    from remmerg.tools import roomba_emulator

    assert call(roomba_emulator.main, ["--world", str(maps["directory"])]) == 2
    assert_one_error_line(capsys, "is a directory")


@pytest.mark.parametrize("argv,what", [(["--duration", "-1"], "--duration"),
                                       (["--listen", "bogus", "--duration", "1"], "bogus")])
def test_router_bad_flags(capsys, argv, what):
    """A malformed endpoint was an 'internal error' with a traceback."""
    from remmerg.node import router

    assert call(router.main, argv) == 2
    assert_one_error_line(capsys, what)


class _TTY(__import__("io").StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_on_a_tty_never_on_stdout_and_not_mixed_with_the_log(tmp_path, monkeypatch,
                                                                         capsys):
    a, b = _stages(tmp_path, "ra", 3), _stages(tmp_path, "rb", 2)
    err = _TTY()
    monkeypatch.setattr("sys.stderr", err)
    assert cmd_merge.main([str(a), str(b), "--steps", "2", "--json"]) == 0
    assert "\r" in err.getvalue() and "remmerg merge [" in err.getvalue()  # the bar
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and json.loads(out)["maps"]
    err.seek(0)
    err.truncate()
    assert cmd_merge.main([str(a), str(b), "--steps", "2", "--json", "--log"]) == 0
    assert "\r" not in err.getvalue() and "[  1] map" in err.getvalue()  # log lines, whole
    assert capsys.readouterr().out.count("\n") == 1


def test_merge_refuses_a_fleets_final_directory_as_one_robot(tmp_path, capsys):
    """``merge DIR/final`` used to merge the final maps of 4 robots as 4 stages of ONE
    robot "final" and print a one-map tree, exit 0."""
    assert sim.main(["rooms:2", "--robots", "2", "--duration", "10", "--stages", "1",
                     "--out", str(tmp_path / "fleet")]) == 0
    capsys.readouterr()
    assert call(cmd_merge.main, [str(tmp_path / "fleet" / "final"), "--json", "-q"]) == 2
    assert_one_error_line(capsys, "final", "several robots")

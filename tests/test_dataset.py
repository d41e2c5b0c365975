"""Fleet datasets: make_fleet / write_fleet / load_fleet and the sim / dataset CLIs."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from remmerg.tools import dataset, sim
from remmerg.tools.dataset import load_fleet, make_fleet, write_fleet

from remmerg.errors import MapFormatError
from remmerg.local_merging.evalim import evalim
from remmerg.maps.mapio import write_map
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.world import generate_rooms


@pytest.fixture(scope="module")
def world():
    return generate_rooms(21, rows=1, cols=2)


@pytest.fixture(scope="module")
def fleet(world):
    return make_fleet(world, 3, seed=4, duration=90.0, stages=3)


def test_fleet_shape_and_stages(fleet):
    assert sorted(fleet.maps) == ["robot00", "robot01", "robot02"]
    for name, stages in fleet.stages.items():
        assert len(stages) == 3
        assert np.array_equal(stages[-1].logodds, fleet.maps[name].logodds)
        known = [g.known_count() for g in stages]
        assert known[0] > 0 and known[-1] >= known[0]


def test_truth_places_each_map_on_the_world(fleet, world):
    for name, grid in fleet.maps.items():
        to_map = fleet.truth[name].inverse()  # world frame -> map frame
        good = evalim(grid, world, to_map).score
        assert good >= 0.9
        wrong = Rigid2D(0.5, 0.0, math.radians(10)) @ to_map
        assert evalim(grid, world, wrong).score < good


def test_map_frames_are_never_trivially_aligned(fleet):
    for a, b in itertools.combinations(sorted(fleet.maps), 2):
        t = fleet.relative(a, b)
        assert math.hypot(t.x, t.y) > 0.5 or abs(t.yaw) > math.radians(5)
    assert all(abs(g.origin.yaw) == 0.0 for g in fleet.maps.values())


def test_robots_explore_overlapping_areas(fleet):
    shares = []
    for a, b in itertools.combinations(sorted(fleet.maps), 2):
        ga, gb = fleet.maps[a], fleet.maps[b]
        res = evalim(ga, gb, fleet.relative(a, b), min_overlap=0, min_overlap_fraction=0.0)
        shares.append(res.overlap_cells / min(ga.known_count(), gb.known_count()))
        assert res.score >= 0.85  # the true relative transform makes the maps agree
    assert max(shares) >= 0.3


def test_same_seed_same_fleet(world):
    a = make_fleet(world, 2, seed=8, duration=20.0, stages=2)
    b = make_fleet(world, 2, seed=8, duration=20.0, stages=2)
    assert all(np.array_equal(a.maps[n].logodds, b.maps[n].logodds) for n in a.maps)
    assert a.truth == b.truth


def test_bump_fleet(world):
    f = make_fleet(world, 2, seed=1, duration=30.0, stages=1, sensor="bump", rate=50.0,
                   resolution=0.1)
    assert all(g.resolution == 0.1 and g.known_count() > 0 for g in f.maps.values())


def test_write_then_load_round_trip(fleet, tmp_path):
    write_fleet(fleet, tmp_path, world_ref="somewhere/world.yaml")
    back = load_fleet(tmp_path)
    assert back.truth == fleet.truth
    for name, grid in fleet.maps.items():
        assert np.array_equal(back.maps[name].states(), grid.states())
        assert back.maps[name].origin.close_to(grid.origin, dist=1e-9, angle=1e-9)
        assert len(back.stages[name]) == len(fleet.stages[name])
    doc = json.loads((tmp_path / "truth.json").read_text())
    assert doc["world"] == "somewhere/world.yaml" and set(doc["maps"]) == set(fleet.maps)


def test_load_fleet_rejects_non_fleets(tmp_path):
    with pytest.raises(MapFormatError, match="truth.json"):
        load_fleet(tmp_path)
    (tmp_path / "truth.json").write_text('{"maps": {"r": {"x": 1}}}')
    with pytest.raises(MapFormatError, match="bad pose"):
        load_fleet(tmp_path)
    (tmp_path / "truth.json").write_text("{not json")
    with pytest.raises(MapFormatError, match="not JSON"):
        load_fleet(tmp_path)


def test_sim_cli_writes_the_contract_layout(tmp_path):
    out = tmp_path / "run"
    rc = sim.main(["rooms:3:1x2", "--robots", "2", "--duration", "20", "--stages", "3",
                   "--seed", "5", "--out", str(out)])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["world"] == "world.yaml" and (out / "world.yaml").is_file()
    assert set(truth["maps"]) == {"robot00", "robot01"}
    for name, pose in truth["maps"].items():
        assert set(pose) >= {"x", "y", "yaw"}
        assert (out / "final" / f"{name}.yaml").is_file()
        assert [p.name for p in sorted((out / name).glob("stage_*.yaml"))] == \
            ["stage_00.yaml", "stage_01.yaml", "stage_02.yaml"]
    f = load_fleet(out)
    assert f.world_path is not None and f.load_world().shape == generate_rooms(3, rows=1, cols=2).shape


def test_dataset_cli_on_a_map_file(tmp_path, world):
    wpath = write_map(world, tmp_path / "w.yaml")
    out = tmp_path / "ds"
    assert dataset.main([str(wpath), "--robots", "2", "--seed", "1", "--duration", "15",
                         "--out", str(out), "--sensor", "bump"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["world"] == str(wpath) and truth["sensor"] == "bump"
    assert len(list((out / "robot01").glob("stage_*.yaml"))) == 5


@pytest.mark.parametrize("world_arg, needle", [
    ("missing.yaml", "missing.yaml"), ("bad.yaml", "bad.yaml"), ("rooms:x", "rooms:x"),
])
def test_bad_world_exits_2_with_one_line(tmp_path, capsys, world_arg, needle):
    (tmp_path / "bad.yaml").write_text("image: [unclosed\n")
    arg = world_arg if world_arg.startswith("rooms") else str(tmp_path / world_arg)
    rc = sim.main([arg, "--robots", "2", "--duration", "5", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and needle in err and len(err.splitlines()) == 1


def test_bad_numbers_exit_2(tmp_path, capsys):
    assert sim.main(["rooms:1", "--robots", "0", "--duration", "5", "--out", str(tmp_path)]) == 2
    assert "--robots" in capsys.readouterr().err


def test_installed_command_exit_status(tmp_path):
    out = subprocess.run([sys.executable, "-m", "remmerg.tools.cli", "sim", str(tmp_path / "no.yaml"),
                          "--robots", "1", "--duration", "1", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no.yaml" in out.stderr and "Traceback" not in out.stderr
    assert not Path(tmp_path / "o" / "truth.json").exists()


def test_sim_output_feeds_merge(tmp_path, capsys):
    """CLI contract: the stage directories of `remmerg sim` are `remmerg merge` inputs."""
    from remmerg.tools import cmd_merge

    out = tmp_path / "fleet"
    assert sim.main(["rooms:6:1x2", "--robots", "2", "--duration", "60", "--stages", "2",
                     "--out", str(out)]) == 0
    capsys.readouterr()
    rc = cmd_merge.main([str(out / "robot00"), str(out / "robot01"), "--steps", "2", "--json", "-q"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["maps"]) == {"robot00", "robot01"}


def test_more_stages_than_steps_still_gives_every_stage(world):
    f = make_fleet(world, 1, seed=0, duration=0.3, stages=5, rate=10.0)
    assert len(f.stages["robot00"]) == 5

"""Several robots replayed by one ``remmerg robot --replay-fleet`` process, over real
Zenoh on loopback: the merger sees each as a robot of its own (key, versions,
liveliness) and merges them into one tree."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from remmerg.node.session import ZenohOptions, open_session, query_latest

from remmerg.codec.keys import map_key, tree_key
from remmerg.codec.wire import decode_map, decode_tree
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import read_map, write_map

from .conftest import Fleet, remmerg, wait_for, write_fleet_maps

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def _fleet_dir(tmp: Path) -> Path:
    """Three robots in the dataset layout: stage 0 shows each crop's first 60 % of rows,
    stage 1 all of it."""
    out = tmp / "fleet"
    for p in write_fleet_maps(tmp / "maps", n=3):
        d = out / p.stem
        d.mkdir(parents=True)
        g = read_map(p)
        lo = g.logodds.copy()
        lo[int(0.6 * lo.shape[0]):] = 0.0
        write_map(OccupancyGrid(lo, g.resolution, g.origin), d / "stage_00.yaml")
        for suffix in (".yaml", ".pgm"):
            shutil.copy(p.with_suffix(suffix), d / f"stage_01{suffix}")
    return out


def test_one_process_replays_a_fleet_the_merger_merges(tmp_path: Path) -> None:
    f = Fleet(tmp_path, "rtest", [])
    f.merger()
    replay = f.start("replay", remmerg(
        "robot", "--replay-fleet", str(_fleet_dir(tmp_path)), "--interval", "1", "--rate", "5",
        "--state-dir", str(tmp_path), "--status", str(f.status_path("replay")),
        *f.zargs(f.seed)))
    opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[f.hub, f.seed], fleet=f.fleet)
    try:
        with open_session(opts) as s:
            def merged() -> object:
                got = query_latest(s, tree_key(f.fleet), timeout=2.0)
                t = decode_tree(got[0][1]) if got else None
                return t if t is not None and t.largest == 3 and \
                    min(t.map_versions.values(), default=-1) >= 1 else None

            tree = wait_for(merged, 60, "a tree holding the three replayed robots' last stages")
            maps = [decode_map(p) for _, p in query_latest(s, map_key(f.fleet), timeout=2.0)]
        assert set(tree.map_versions) == {"r0", "r1", "r2"}
        assert sorted(tree.alive) == ["r0", "r1", "r2"]  # a liveliness token per robot
        assert sorted((m.robot, m.version) for m in maps) == [("r0", 1), ("r1", 1), ("r2", 1)]
        st = wait_for(lambda: (x := f.status("replay")) and x["published"] == 6 and x, 10,
                      "the replayer's status")
        assert (st["malformed"], st["duplicates"], st["finished"]) == (0, 0, True)
        assert [r["robot"] for r in st["robots"]] == ["r0", "r1", "r2"]
        assert replay.alive()
    except AssertionError:
        print(f.logs())
        raise
    finally:
        f.stop_all()
    assert replay.p is not None and replay.p.returncode == 0
    assert (tmp_path / "rtest.r2.version").read_text().strip() == "1"  # versions persist per robot

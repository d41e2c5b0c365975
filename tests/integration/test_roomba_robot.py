"""A robot node driving an emulated Roomba over a pty publishes a growing bump map."""

from __future__ import annotations

import pytest

from .conftest import read_json, wait_for
from .roomba_rig import roomba_rig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_robot_node_maps_an_emulated_roomba(tmp_path):
    with roomba_rig(tmp_path, "rb", ["--speedup", "4", "--room", "3", "2.5",
                                     "--max-seconds", "60"]) as rig:
        try:
            wait_for(rig.bumped, 60, "a map with bumped (occupied) cells", every=0)
        except AssertionError:
            print(rig.robot.text())
            raise
        maps = rig.maps
        versions = [m.version for m in maps]
        assert versions == sorted(set(versions))
        assert maps[-1].grid.known_count() > maps[0].grid.known_count() or len(maps) == 1
        assert maps[-1].pose is not None
        assert rig.robot.stop() == 0, rig.robot.text()[-2000:]
        assert read_json(rig.status)["published"] >= len(maps)

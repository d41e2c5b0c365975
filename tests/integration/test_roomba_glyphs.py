"""A robot node localizes an emulated Roomba by ceiling glyphs from a directory of frames.

The emulator lifts the robot's wheels for its first 12 simulated seconds, so the
robot stands still at its start pose; the frames, rendered from that true pose
in the emulator's world frame, are replayed at 5 Hz meanwhile. The node must
publish maps, count glyph fixes in its status file and place its map frame at
the true start pose; once the wheels are down it drives and maps bumps.
"""

from __future__ import annotations

import json
import math

import cv2
import pytest
import yaml
from remmerg.node.robot_config import RobotConfig

from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import GlyphMap, render_ceiling_view

from .conftest import read_json, wait_for
from .roomba_rig import roomba_rig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

CAMERA = {"camera_resolution_px": [320, 240], "camera_focal_px": [250, 250],
          "camera_center_px": [159.5, 119.5], "ceiling_height_m": 2.5}
FRAMES = 15


def _scene(tmp, start: Rigid2D) -> tuple[str, str, str]:
    """Robot config, glyph map and frames directory for a robot standing at ``start``."""
    cfg = RobotConfig.from_dict(CAMERA)
    (tmp / "robot.yaml").write_text(yaml.safe_dump(CAMERA))
    glyphs = GlyphMap.grid((0.0, 0.0), (4, 4), 1.0, size=0.3)
    (tmp / "glyphs.json").write_text(json.dumps(glyphs.to_dict()))
    frames = tmp / "frames"
    frames.mkdir()
    for k in range(FRAMES):
        img = render_ceiling_view(start, glyphs, cfg.camera(), cfg.glyph_ceiling_height_m,
                                  supersample=1, noise_sigma=2.0, rng=k)
        cv2.imwrite(str(frames / f"{k:03d}.png"), img)
    return str(tmp / "robot.yaml"), str(tmp / "glyphs.json"), str(frames)


def _glyphs(path) -> dict | None:
    st = read_json(path)
    return (st or {}).get("source", {}).get("glyphs")


def test_robot_node_localizes_an_emulated_roomba_by_glyph_frames(tmp_path):
    scene: dict[str, Rigid2D] = {}

    def camera_args(hello: dict) -> list[str]:
        scene["start"] = start = Rigid2D(**hello["start"])
        robot_cfg, glyph_file, frames = _scene(tmp_path, start)
        return ["--robot-config", robot_cfg, "--camera", frames, "--glyphs", glyph_file,
                "--camera-fps", "5"]

    with roomba_rig(tmp_path, "rbg", ["--room", "3", "2.5", "--wheel-drop-at", "0",
                                      "--wheel-drop-s", "12", "--max-seconds", "90"],
                    camera_args) as rig:
        start, status = scene["start"], rig.status

        def replay_done() -> bool:
            g = _glyphs(status)
            return bool(g and g["camera_finished"])

        try:
            wait_for(replay_done, 40, "the node to replay all glyph frames")
            glyphs = _glyphs(status)
            wait_for(rig.bumped, 60, "a map with bumped (occupied) cells", every=0)
        except AssertionError:
            print(rig.robot.text()[-3000:])
            raise
        maps = rig.maps
        # every replayed frame saw glyphs and gave a fix consistent with odometry
        assert glyphs["fixes"] >= 5 and glyphs["refused"] == 0 and glyphs["localized"], glyphs
        assert glyphs["fixes"] + glyphs["no_glyph"] == glyphs["frames"] and glyphs["no_glyph"] == 0
        m = glyphs["map_to_world"]
        assert math.hypot(m["x"] - start.x, m["y"] - start.y) < 0.02, (m, start)
        assert abs(math.remainder(m["yaw"] - start.yaw, 2 * math.pi)) < math.radians(1.0)
        versions = [mp.version for mp in maps]
        assert versions == sorted(set(versions)) and maps[-1].pose is not None
        assert rig.robot.stop() == 0, rig.robot.text()[-2000:]
        final = read_json(status)
        assert final["published"] >= len(maps) and final["map_to_world"] == m
        assert "first glyph fix" in rig.robot.text()

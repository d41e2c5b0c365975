"""Frame sources (remmerg.node.camera), glyph map files and the robot config's camera."""

from __future__ import annotations

import json
import math
import re
import threading
import time

import cv2
import numpy as np
import pytest
from remmerg.node import robot
from remmerg.node.camera import CameraSpecError, DeviceCamera, load_glyph_map, open_camera
from remmerg.node.robot_config import RobotConfig, RobotConfigError

from remmerg.errors import MapFormatError
from remmerg.robot_side.glyphs import Camera, GlyphMap


class Clock:
    """A hand-driven monotonic clock."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _write_frames(d, values, shape=(24, 32)):
    d.mkdir()
    for k, v in enumerate(values):
        cv2.imwrite(str(d / f"f{k:03d}.png"), np.full(shape, v, np.uint8))
    return d


def test_an_image_directory_replays_in_name_order_at_its_frame_rate(tmp_path):
    d = _write_frames(tmp_path / "frames", [10, 20, 30, 40, 50])
    (d / "notes.txt").write_text("not a frame")
    (d / "f002.png").write_bytes(b"broken")          # unreadable: counted, skipped
    clock = Clock()
    src = open_camera(str(d), fps=10.0, clock=clock)
    assert [p.name for p in src.files] == [f"f{k:03d}.png" for k in range(5)]
    first = src.latest()
    assert first is not None and first.shape == (24, 32) and first[0, 0] == 10
    assert src.stamp == clock.t                      # replayed frames are stamped when due
    assert src.latest() is None                      # frame 1 not due yet
    clock.t += 0.1
    assert src.latest()[0, 0] == 20
    clock.t += 0.1                                   # frame 2 is broken: dropped
    assert src.latest() is None and src.unreadable == 1 and not src.finished
    clock.t += 0.1
    assert src.latest()[0, 0] == 40 and src.stamp == pytest.approx(100.3)
    clock.t += 0.25                                  # frames 4 (and 5, absent) fell due
    assert src.latest()[0, 0] == 50 and not src.finished
    clock.t += 0.1
    assert src.latest() is None and src.finished and src.frames_read == 4
    src.close()


def test_a_late_reader_gets_the_newest_due_frame_and_skips_the_rest(tmp_path):
    d = _write_frames(tmp_path / "frames", list(range(0, 100, 10)))
    clock = Clock()
    with open_camera(str(d), fps=5.0, clock=clock) as src:
        assert src.latest()[0, 0] == 0
        clock.t += 1.05                              # 5 frames fell due meanwhile
        assert src.latest()[0, 0] == 50
        assert src.latest() is None


def test_a_video_file_replays_at_its_own_rate(tmp_path):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 4.0, (32, 24), False)
    assert w.isOpened()
    for k in range(6):
        w.write(np.full((24, 32), 40 * k, np.uint8))
    w.release()
    clock = Clock()
    src = open_camera(str(path), clock=clock)
    assert src.fps == pytest.approx(4.0)
    got = []
    for _ in range(12):
        f = src.latest()
        if f is not None:
            got.append(int(round(float(f.mean()) / 40)))
        clock.t += 0.5                               # every second frame falls due unasked
    assert got == [0, 2, 4] and src.finished
    src.close()


@pytest.mark.parametrize("make, match", [
    (lambda p: "", "empty spec"),
    (lambda p: str(p / "nothing_here"), "no such device index, video file or image directory"),
    (lambda p: str((p / "empty").mkdir() or p / "empty"), "holds no image files"),
    (lambda p: str((p / "x.txt").write_text("hi") and p / "x.txt"), "not a video OpenCV can read"),
    (lambda p: "97", "cannot open camera device 97"),
])
def test_bad_camera_specs_fail_in_one_line(tmp_path, make, match):
    with pytest.raises(CameraSpecError, match=match) as err:
        open_camera(make(tmp_path))
    assert "\n" not in str(err.value)


def test_a_bad_replay_rate_is_refused(tmp_path):
    d = _write_frames(tmp_path / "frames", [1])
    with pytest.raises(CameraSpecError, match="frame rate must be positive"):
        open_camera(str(d), fps=0.0)


class FakeCapture:
    """A cv2.VideoCapture stand-in: frames on demand, then failures."""

    def __init__(self, frames: int) -> None:
        self.left, self.k, self.released = frames, 0, False
        self.more = threading.Event()

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return True

    def read(self):
        self.more.wait(0.01)
        if self.left == 0:
            return False, None
        self.left -= 1
        self.k += 1
        return True, np.full((4, 4), self.k, np.uint8)

    def release(self) -> None:
        self.released = True


def test_a_device_keeps_only_the_newest_frame_and_stops_when_it_dies(monkeypatch):
    monkeypatch.setattr(DeviceCamera, "MAX_FAILURES", 3)
    fake = FakeCapture(frames=5)
    src = DeviceCamera(0, capture=fake)
    src._thread.join(timeout=5.0)                    # 5 frames, then 3 failures: dead
    assert src.finished
    f = src.latest()
    assert f is not None and f[0, 0] == 5            # frames 1-4 were overwritten
    assert src.stamp is not None and src.stamp <= time.monotonic()
    assert src.latest() is None
    src.close()
    assert fake.released


# -- glyph map files ---------------------------------------------------------------

def test_glyph_map_files_load_from_yaml_and_json(tmp_path):
    gm = GlyphMap.grid((0.0, 0.0), (2, 3), 1.0, size=0.25)
    (tmp_path / "g.json").write_text(json.dumps(gm.to_dict()))
    (tmp_path / "g.yaml").write_text("dictionary: DICT_4X4_50\nglyphs:\n"
                                     "  - {id: 3, x: 1.0, y: 2.0, yaw: 0.5}\n")
    assert load_glyph_map(tmp_path / "g.json") == gm
    one = load_glyph_map(tmp_path / "g.yaml")
    assert len(one) == 1 and one[3].size == 0.2 and one[3].yaw == 0.5


@pytest.mark.parametrize("text, match", [
    (None, "cannot read glyph map"),
    ("glyphs: [", "not valid YAML/JSON"),
    ("- 1\n- 2\n", "a mapping with a 'glyphs' list"),
    ("glyphs:\n  - {id: 1, x: 0}\n", "malformed glyph map"),
    ("glyphs: []\n", "holds no glyphs"),
    ("dictionary: DICT_NOPE\nglyphs:\n  - {id: 1, x: 0, y: 0}\n", "unknown ArUco dictionary"),
])
def test_bad_glyph_map_files_name_the_file_and_the_problem(tmp_path, text, match):
    p = tmp_path / "glyphs.yaml"
    if text is not None:
        p.write_text(text)
    with pytest.raises(MapFormatError, match=match) as err:
        load_glyph_map(p)
    assert str(err.value).startswith(str(p)) and "\n" not in str(err.value)


# -- the robot config's camera -------------------------------------------------------

def test_the_robot_config_camera_defaults_are_the_glyph_modules(tmp_path):
    cfg = RobotConfig()
    assert cfg.camera() == Camera()
    assert cfg.glyph_ceiling_height_m == pytest.approx(2.4)
    custom = RobotConfig.from_dict({"camera_resolution_px": [320, 240], "camera_focal_px": [250, 251],
                                    "camera_center_px": [160, 120], "camera_distortion": [0, 0, 0, 0],
                                    "camera_mount": [0.05, 0.0, 90], "camera_tilt_deg": [0.5, -0.25],
                                    "ceiling_height_m": 3.0})
    c = custom.camera()
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (320, 240, 250.0, 251.0, 160.0, 120.0)
    assert c.mount.x == 0.05 and c.mount.yaw == pytest.approx(math.pi / 2)
    assert c.tilt == pytest.approx((math.radians(0.5), math.radians(-0.25)))
    (tmp_path / "r.json").write_text(json.dumps(custom.to_dict()))
    assert RobotConfig.from_file(tmp_path / "r.json") == custom


@pytest.mark.parametrize("values, match", [
    ({"ceiling_height_m": 0.05}, "ceiling_height_m .* must exceed camera_height_m"),
    ({"camera_resolution_px": [640.5, 480]}, "two positive integers"),
    ({"camera_resolution_px": [640]}, "needs 2 numbers"),
    ({"camera_focal_px": [500, -1]}, "camera_focal_px must be positive"),
    ({"camera_distortion": [0.1, 0.2, 0.3]}, "needs 4 or 5 or 8 or 12 or 14 numbers"),
    ({"camera_mount": ["a", 0, 0]}, "camera_mount must be a list of numbers"),
    ({"camera_tilt_deg": [50, 0]}, "within \\+-45 deg"),
])
def test_bad_camera_fields_are_refused(values, match):
    with pytest.raises(RobotConfigError, match=match):
        RobotConfig.from_dict(values)


# -- the robot node's flags ------------------------------------------------------------

@pytest.mark.parametrize("extra, match", [
    (["--camera", "0"], "--camera and --glyphs go together"),
    (["--camera", "NOPE", "--glyphs", "G"], "camera NOPE: no such device index"),
    (["--camera", "FRAMES", "--glyphs", "missing.yaml"], "missing.yaml: cannot read glyph map"),
    (["--camera", "FRAMES", "--glyphs", "G", "--camera-fps", "-1"], "--camera-fps must be a positive"),
    (["--camera", "FRAMES", "--glyphs", "G", "--ceiling-height", "0.05"], "must exceed the camera height"),
])
def test_the_robot_node_refuses_bad_camera_flags_in_one_line(tmp_path, capsys, monkeypatch, extra, match):
    monkeypatch.chdir(tmp_path)
    _write_frames(tmp_path / "FRAMES", [0])
    (tmp_path / "G").write_text(json.dumps(GlyphMap.grid((0.0, 0.0), (1, 1), 1.0).to_dict()))
    # no serial port is ever opened: the camera and the glyph map are checked first
    assert robot.main(["--source", "roomba", "--serial", "/dev/null/none", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("remmerg robot: error:")
    assert re.search(match, err[0]), err[0]


def test_camera_flags_need_the_roomba_source(capsys):
    assert robot.main(["--source", "sim", "--camera", "0", "--glyphs", "g.yaml"]) == 2
    assert "use them with --source roomba" in capsys.readouterr().err


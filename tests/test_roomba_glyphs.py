"""Glyph localization in the Roomba source: frames rendered along a known path, drifting odometry.

The frames are rendered by ``remmerg.robot_side.glyphs.render_ceiling_view`` from the true
poses and written to a directory, which the real frame source replays on a
hand-driven clock; the Roomba is a fake whose odometry drifts (scale and yaw
bias), so the fused pose can be compared with both the truth and odometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest
from remmerg.node.camera import CameraSpecError, GlyphLocalizer, ImageDirectory
from remmerg.node.robot_config import RobotConfig
from remmerg.node.roomba_oi import SensorFrame
from remmerg.node.sources import RoombaSource

from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import GlyphMap, render_ceiling_view

FPS = 10.0
STEPS = 40
BLIND = range(15, 25)   # frames that see no glyph (a dark corner): odometry must bridge them
CONFIG = RobotConfig.from_dict({"camera_resolution_px": [320, 240], "camera_focal_px": [250, 250],
                                "camera_center_px": [159.5, 119.5], "ceiling_height_m": 2.5,
                                "camera_height_m": 0.1})
GLYPHS = GlyphMap.grid((0.0, 0.0), (6, 6), 1.0, size=0.3)


def true_path() -> list[Rigid2D]:
    """An arc: 0.1 m per step, turning 0.05 rad per step (4 m, 115 deg in all)."""
    poses, p = [], Rigid2D(1.0, 1.5, 0.0)
    for _ in range(STEPS):
        poses.append(p)
        p = p @ Rigid2D(0.1, 0.0, 0.05)
    return poses


def drifting_odometry(truth: list[Rigid2D], scale: float = 1.04, yaw_bias: float = 0.006
                      ) -> list[Rigid2D]:
    """Odometry from the start pose: true steps, 4 % too long and 0.34 deg/step off."""
    out = [Rigid2D.identity()]
    for a, b in zip(truth, truth[1:], strict=False):
        d = a.inverse() @ b
        out.append(out[-1] @ Rigid2D(scale * d.x, scale * d.y, d.yaw + yaw_bias))
    return out


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ceiling")
    cam = CONFIG.camera()
    for k, pose in enumerate(true_path()):
        shown = GlyphMap({}, GLYPHS.dictionary) if k in BLIND else GLYPHS
        img = render_ceiling_view(pose, shown, cam, CONFIG.glyph_ceiling_height_m, supersample=1,
                                  noise_sigma=2.0, rng=k)
        cv2.imwrite(str(d / f"frame_{k:04d}.png"), img)
    return d


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def localizer(frames_dir, clock) -> GlyphLocalizer:
    return GlyphLocalizer(ImageDirectory(frames_dir, fps=FPS, clock=clock), GLYPHS, CONFIG.camera(),
                          CONFIG.glyph_ceiling_height_m)


def in_map_frame(truth: list[Rigid2D]) -> list[Rigid2D]:
    """The true poses in the odometry (map) frame, which starts at the first true pose."""
    return [truth[0].inverse() @ p for p in truth]


def test_the_fused_pose_follows_the_truth_while_odometry_drifts(frames_dir):
    truth = true_path()
    odom, want = drifting_odometry(truth), in_map_frame(truth)
    clock = Clock()
    loc = localizer(frames_dir, clock)
    fused_err, odom_err = [], []
    for k in range(STEPS):
        clock.t = k / FPS + 1e-6                   # frame k is the newest one at step k
        fused = loc.update(odom[k])
        fused_err.append(fused.distance(want[k]))
        odom_err.append(odom[k].distance(want[k]))
    seen = [k for k in range(STEPS) if k not in BLIND]
    assert loc.fuser.fixes == len(seen) and loc.fuser.refused == 0 and loc.no_glyph == len(BLIND)
    assert max(fused_err[k][0] for k in seen) < 0.01
    assert max(math.degrees(fused_err[k][1]) for k in seen) < 0.2
    assert odom_err[-1][0] > 0.3                   # the drift is real: tens of centimetres
    # in the blind stretch odometry bridges the gap, drifting from the last fix only
    for k in BLIND:
        assert fused_err[k][0] < odom_err[k][0]
    assert loc.map_to_world is not None and loc.map_to_world.close_to(
        truth[0], dist=0.01, angle=math.radians(0.2))
    st = loc.stats()
    assert st["fixes"] == len(seen) and st["localized"] and st["last_fix"]["rms_m"] < 0.01


def test_without_frames_the_pose_is_odometry(frames_dir, tmp_path):
    truth = true_path()
    odom = drifting_odometry(truth)
    clock = Clock()
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        cv2.imwrite(str(blank / f"{k}.png"), np.full((240, 320), 200, np.uint8))
    loc = GlyphLocalizer(ImageDirectory(blank, fps=FPS, clock=clock), GLYPHS, CONFIG.camera(),
                         CONFIG.glyph_ceiling_height_m)
    for k in range(STEPS):                         # 3 glyph-less frames, then the replay ends
        clock.t = k / FPS
        assert loc.update(odom[k]) == odom[k]
    assert loc.map_to_world is None and loc.fuser.fixes == 0 and loc.frames.finished


def test_a_misread_far_fix_is_refused(frames_dir, tmp_path):
    truth = true_path()
    odom, want = drifting_odometry(truth), in_map_frame(truth)
    odd = tmp_path / "odd"
    odd.mkdir()
    for k in range(6):
        src = frames_dir / f"frame_{k:04d}.png"
        img = cv2.imread(str(src), cv2.IMREAD_GRAYSCALE) if k != 4 else render_ceiling_view(
            truth[k] @ Rigid2D(1.5, 0.0, 0.0), GLYPHS, CONFIG.camera(), CONFIG.glyph_ceiling_height_m,
            supersample=1)                         # a frame that says 1.5 m ahead
        cv2.imwrite(str(odd / f"{k}.png"), img)
    clock = Clock()
    loc = GlyphLocalizer(ImageDirectory(odd, fps=FPS, clock=clock), GLYPHS, CONFIG.camera(),
                         CONFIG.glyph_ceiling_height_m)
    for k in range(6):
        clock.t = k / FPS + 1e-6
        pose = loc.update(odom[k])
    assert loc.fuser.refused == 1 and loc.fuser.fixes == 5
    assert pose.distance(want[5])[0] < 0.01


@dataclass
class FakeRoomba:
    """The driver's surface RoombaSource uses; odometry is set by the test."""

    config: RobotConfig = field(default_factory=lambda: CONFIG)
    pose: Rigid2D = field(default_factory=Rigid2D.identity)
    commands: list[tuple[float, float]] = field(default_factory=list)
    closed: bool = False

    def start(self) -> None:
        pass

    def poll(self, timeout: float = 0.05) -> list[SensorFrame]:
        return [SensorFrame(0, 0, 0, 0, 2)]

    def drive_direct(self, left: float, right: float) -> None:
        self.commands.append((left, right))

    def resume_stream(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True


def test_the_roomba_source_maps_with_the_fused_pose(frames_dir):
    truth = true_path()
    odom, want = drifting_odometry(truth), in_map_frame(truth)
    clock = Clock()
    fake = FakeRoomba()
    src = RoombaSource("fake", roomba=fake, localizer=localizer(frames_dir, clock), drive=False)
    for k in range(STEPS):
        clock.t = k / FPS + 1e-6
        fake.pose = odom[k]
        assert src.advance(0.1)
    assert src.pose.distance(want[-1])[0] < 0.01
    assert src.map_to_world is not None and src.map_to_world.close_to(truth[0], dist=0.01, angle=0.01)
    glyphs = src.status()["glyphs"]
    assert glyphs["fixes"] == STEPS - len(BLIND) and glyphs["refused"] == 0
    grid = src.grid
    at_truth = grid.lattice.world_to_cell([[want[-1].x, want[-1].y]])[0]
    at_odom = grid.lattice.world_to_cell([[odom[-1].x, odom[-1].y]])[0]
    # the footprint was marked (towards free) where the robot truly is, not where odometry says
    assert grid.logodds[at_truth[0], at_truth[1]] < 0
    assert grid.lattice.contains(at_odom) and grid.logodds[at_odom[0], at_odom[1]] == 0
    assert np.hypot(*(at_truth - at_odom)) * grid.resolution > 0.3
    src.close()
    assert fake.closed


def test_without_a_localizer_the_roomba_source_is_odometry_only():
    fake = FakeRoomba()
    src = RoombaSource("fake", roomba=fake, drive=False)
    for k, p in enumerate(drifting_odometry(true_path())[:5]):
        fake.pose = p
        src.advance(0.1)
        assert src.pose == p and src.map_to_world is None, k
    assert src.status() == {}


def test_frames_of_another_size_than_configured_stop_with_one_line(tmp_path):
    d = tmp_path / "small"
    d.mkdir()
    cv2.imwrite(str(d / "0.png"), np.full((120, 160), 200, np.uint8))
    loc = GlyphLocalizer(ImageDirectory(d, clock=Clock()), GLYPHS, CONFIG.camera(),
                         CONFIG.glyph_ceiling_height_m)
    with pytest.raises(CameraSpecError, match="frames are 160x120 but the robot config's "
                                              "camera_resolution_px is 320x240"):
        loc.update(Rigid2D.identity())


class Unstamped(ImageDirectory):
    """The same replay, but frames come without capture times (no lag compensation)."""

    def latest(self):
        frame = super().latest()
        self.stamp = None
        return frame


@pytest.mark.parametrize("stamped", [True, False])
def test_a_late_frame_is_applied_where_the_robot_was_when_it_was_taken(frames_dir, stamped):
    truth = true_path()
    odom, want = drifting_odometry(truth), in_map_frame(truth)
    half_true = [p @ Rigid2D(0.05, 0.0, 0.025) for p in want]            # half a step later
    half_odom = [p @ Rigid2D(1.04 * 0.05, 0.0, 0.025 + 0.003) for p in odom]
    clock = Clock()
    frames = (ImageDirectory if stamped else Unstamped)(frames_dir, fps=FPS, clock=clock)
    loc = GlyphLocalizer(frames, GLYPHS, CONFIG.camera(), CONFIG.glyph_ceiling_height_m)
    errors = []
    loc.update(odom[0])                            # frame 0, read as it is taken
    for k in range(10):                            # glyphs in view all along
        clock.t = (k + 0.5) / FPS                  # frame k is read half a step (50 ms, 5 cm) late
        errors.append(loc.update(half_odom[k]).distance(half_true[k])[0])
    assert loc.fuser.fixes == 10
    if stamped:
        assert max(errors[1:]) < 0.01
    else:
        assert min(errors[1:]) > 0.03              # the 5 cm travelled since the frame was taken


KIDNAP_AT = 20


def carried(truth: list[Rigid2D]) -> list[Rigid2D]:
    """The path with the robot picked up before step 20 and put down 0.94 m and 17 deg away."""
    c = truth[KIDNAP_AT]
    move = Rigid2D(c.x, c.y, 0.0) @ Rigid2D(0.8, -0.5, 0.3) @ Rigid2D(-c.x, -c.y, 0.0)
    return [p if k < KIDNAP_AT else move @ p for k, p in enumerate(truth)]


@pytest.fixture(scope="module")
def kidnap_dir(frames_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("kidnap")
    for k, pose in enumerate(carried(true_path())):
        img = cv2.imread(str(frames_dir / f"frame_{k:04d}.png"), cv2.IMREAD_GRAYSCALE) \
            if k < KIDNAP_AT else render_ceiling_view(pose, GLYPHS, CONFIG.camera(),
                                                      CONFIG.glyph_ceiling_height_m, supersample=1)
        cv2.imwrite(str(d / f"frame_{k:04d}.png"), img)
    return d


def test_fixes_that_agree_with_each_other_not_with_odometry_are_believed_after_five(kidnap_dir):
    truth = carried(true_path())
    odom = drifting_odometry(true_path())          # odometry never felt the robot being carried
    want = in_map_frame(truth)
    clock = Clock()
    loc = localizer(kidnap_dir, clock)
    errors = []
    for k in range(STEPS):
        clock.t = k / FPS + 1e-6
        errors.append(loc.update(odom[k]).distance(want[k])[0])
        if KIDNAP_AT <= k < KIDNAP_AT + GlyphLocalizer.RELOCALIZE_AFTER - 1:
            assert errors[-1] > 0.5                # refused: the pose follows odometry
    assert loc.fuser.refused == GlyphLocalizer.RELOCALIZE_AFTER and loc.relocalized == 1
    assert max(errors[KIDNAP_AT + GlyphLocalizer.RELOCALIZE_AFTER - 1:]) < 0.01
    assert loc.map_to_world.close_to(truth[0], dist=0.01, angle=0.01)   # the map frame stays put


class LiftedRoomba(FakeRoomba):
    """Reports its wheels dropped at the kidnap step."""

    lifted = False

    def poll(self, timeout: float = 0.05) -> list[SensorFrame]:
        return [SensorFrame(0x0C if self.lifted else 0, 0, 0, 0, 1 if self.lifted else 2)]


def test_a_wheel_drop_makes_the_roomba_source_believe_the_next_fix(kidnap_dir):
    truth = carried(true_path())
    odom, want = drifting_odometry(true_path()), in_map_frame(truth)
    clock = Clock()
    fake = LiftedRoomba()
    src = RoombaSource("fake", roomba=fake, localizer=localizer(kidnap_dir, clock), drive=False)
    for k in range(STEPS):
        clock.t = k / FPS + 1e-6
        fake.pose, fake.lifted = odom[k], k == KIDNAP_AT
        src.advance(0.1)
        if k >= KIDNAP_AT:
            assert src.pose.distance(want[k])[0] < 0.01, k
    assert src.status()["glyphs"]["refused"] == 0

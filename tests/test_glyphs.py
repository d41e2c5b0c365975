"""Glyph localization: rendered ceiling views through the real ArUco detector."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import (
    Camera,
    Glyph,
    GlyphDetection,
    GlyphMap,
    GlyphOdometryFuser,
    _rigid_fit,
    detect_glyphs,
    estimate_pose,
    fit_glyph_pose,
    render_ceiling_view,
)

H = 2.4   # ceiling above the camera (m)
GLYPHS = GlyphMap.grid((0.0, 0.0), (4, 4), 1.0)


CAMERA = Camera()


def locate(pose: Rigid2D, glyph_map: GlyphMap = GLYPHS, camera: Camera = CAMERA, **kw):
    img = render_ceiling_view(pose, glyph_map, camera, H, **kw)
    return fit_glyph_pose(detect_glyphs(img), glyph_map, camera, H)


def test_random_poses_are_recovered_within_a_centimetre_and_half_a_degree():
    rng = np.random.default_rng(3)
    for k in range(4):
        truth = Rigid2D(rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5), rng.uniform(-math.pi, math.pi))
        fix = locate(truth, noise_sigma=3.0, rng=k)
        assert fix is not None and len(fix.ids) >= 2
        dist, ang = fix.pose.distance(truth)
        assert dist < 0.01 and math.degrees(ang) < 0.5, (truth, fix)


def test_one_glyph_straight_above_gives_the_pose_and_the_corner_order():
    gm = GlyphMap({7: Glyph(7, 1.0, 2.0, 0.4, 0.25)})
    truth = Rigid2D(1.1, 1.95, -0.3)
    img = render_ceiling_view(truth, gm, Camera(), H)
    (det,) = detect_glyphs(img)
    assert det.id == 7
    pose = estimate_pose([det], gm, Camera(), H)
    assert pose is not None
    dist, ang = pose.distance(truth)
    assert dist < 0.01 and math.degrees(ang) < 0.5
    # Reversing the corner order (a mirrored reading) must not fit as well.
    flipped = GlyphDetection(7, det.corners[::-1].copy())
    assert fit_glyph_pose([flipped], gm, Camera(), H).rms > 10 * fit_glyph_pose([det], gm, Camera(), H).rms


def test_a_camera_off_centre_and_rotated_on_the_robot():
    cam = Camera(mount=Rigid2D(0.06, -0.02, math.pi / 2), dist=(0.05, -0.01, 0.0, 0.0, 0.0))
    truth = Rigid2D(1.4, 1.7, 2.5)
    fix = locate(truth, camera=cam, supersample=1)
    dist, ang = fix.pose.distance(truth)
    assert dist < 0.01 and math.degrees(ang) < 0.5


def test_no_known_glyph_in_view_gives_none():
    assert locate(Rigid2D(20.0, 20.0, 0.0)) is None
    other = GlyphMap({40: Glyph(40, 0.0, 0.0)})
    seen = detect_glyphs(render_ceiling_view(Rigid2D(1.0, 1.0, 0.0), GLYPHS, Camera(), H))
    assert seen and fit_glyph_pose(seen, other, Camera(), H) is None   # seen, but not in the map
    assert estimate_pose([], GLYPHS, Camera(), H) is None


def test_a_moved_glyph_is_dropped_as_an_outlier():
    truth = Rigid2D(1.5, 1.5, 0.2)
    img = render_ceiling_view(truth, GLYPHS, Camera(), H)
    dets = detect_glyphs(img)
    assert len(dets) >= 3
    moved = dict(GLYPHS.glyphs)
    g = moved[dets[0].id]
    moved[g.id] = Glyph(g.id, g.x + 0.4, g.y, g.yaw, g.size)
    fix = fit_glyph_pose(dets, GlyphMap(moved), Camera(), H)
    assert g.id not in fix.ids and len(fix.ids) == len(dets) - 1
    dist, ang = fix.pose.distance(truth)
    assert dist < 0.01 and math.degrees(ang) < 0.5


@settings(max_examples=40, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-3.1, 3.1), st.integers(0, 2**31))
def test_rigid_fit_recovers_any_transform(x, y, yaw, seed):
    pts = np.random.default_rng(seed).uniform(-2, 2, (6, 2))
    t = Rigid2D(x, y, yaw)
    dist, ang = _rigid_fit(pts, t.apply(pts)).distance(t)
    assert dist < 1e-9 and ang < 1e-9


def test_fuser_fills_gaps_with_odometry_and_refuses_jumps():
    f = GlyphOdometryFuser()
    assert not f.localized
    f.update(Rigid2D(0.1, 0.0, 0.0), Rigid2D(5.0, 5.0, 1.0))   # first fix: taken whatever it is
    assert f.localized and f.pose == Rigid2D(5.0, 5.0, 1.0) and f.source == "glyph"
    for _ in range(10):
        f.update(Rigid2D(0.1, 0.0, 0.0))
    expected = Rigid2D(5.0, 5.0, 1.0).compose(Rigid2D(1.0, 0.0, 0.0))
    assert f.pose.distance(expected)[0] < 1e-9 and f.source == "odometry"
    f.update(Rigid2D.identity(), Rigid2D(9.0, 9.0, 0.0))        # 5 m off: a misreading
    assert f.refused == 1 and f.pose.distance(expected)[0] < 1e-9
    near = Rigid2D(expected.x + 0.05, expected.y, expected.yaw)
    f.update(Rigid2D.identity(), near)
    assert f.pose == near and f.fixes == 2 and f.since_fix_m == 0.0


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="uint8"):
        detect_glyphs(np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        GlyphMap({}, "DICT_NOPE")
    with pytest.raises(ValueError, match="ceiling_height"):
        render_ceiling_view(Rigid2D(), GLYPHS, Camera(), 0.0)
    with pytest.raises(ValueError, match="malformed glyph map"):
        GlyphMap.from_dict({"glyphs": [{"id": 1}]})
    assert GlyphMap.from_dict(GLYPHS.to_dict()) == GLYPHS


def test_importing_glyphs_loads_no_io_libraries():
    code = ("import sys, remmerg.robot_side.glyphs\n"
            "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'serial'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_a_calibrated_camera_tilt_is_corrected_and_an_unknown_one_shifts_the_pose():
    tilted = Camera(tilt=(0.02, -0.015))
    truth = Rigid2D(1.3, 1.6, 0.7)
    fix = locate(truth, camera=tilted, supersample=1)
    dist, ang = fix.pose.distance(truth)
    assert dist < 0.01 and math.degrees(ang) < 0.5
    # The same tilt left uncorrected moves the pose by about h * tan(tilt).
    img = render_ceiling_view(truth, GLYPHS, tilted, H, supersample=1)
    naive = fit_glyph_pose(detect_glyphs(img), GLYPHS, CAMERA, H)
    shift = naive.pose.distance(truth)[0]
    assert shift == pytest.approx(H * math.tan(math.hypot(0.02, 0.015)), rel=0.2)

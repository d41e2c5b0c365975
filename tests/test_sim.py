"""The simulator: world queries, motion, odometry, exploration, and map quality."""

from __future__ import annotations

import math

import numpy as np
import pytest

from remmerg.errors import MapFormatError
from remmerg.local_merging.evalim import evalim
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.sim import DiffDrive, OdometryNoise, RangeSensor, RobotGeometry, SimRobot
from remmerg.robot_side.world import World, generate_rooms, start_poses


def room(size: float = 4.0, res: float = 0.05, origin: Rigid2D | None = None) -> OccupancyGrid:
    """A square room with 2-cell walls; its inside spans [0.1, size - 0.1] in the grid frame."""
    n = round(size / res)
    s = np.full((n, n), FREE, np.int8)
    s[:2], s[-2:], s[:, :2], s[:, -2:] = OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED
    return OccupancyGrid.from_states(s, res, origin)


def test_world_clearance_collision_and_nearest_wall():
    w = World.from_grid(room())
    assert w.clearance(2.0, 2.0) == pytest.approx(1.9, abs=0.05)
    assert w.clearance(0.3, 2.0) == pytest.approx(0.2, abs=0.05)
    assert w.clearance(-1.0, 2.0) == 0.0  # outside the grid is wall
    assert w.collides(0.2, 2.0, 0.17) and not w.collides(0.5, 2.0, 0.17)
    x, y = w.nearest_wall(0.4, 2.0)
    assert x < 0.1 and abs(y - 2.0) < 0.1


def test_unknown_cells_are_walls():
    s = np.full((40, 40), UNKNOWN, np.int8)
    s[10:30, 10:30] = FREE
    w = World.from_grid(OccupancyGrid.from_states(s, 0.1))
    assert w.clearance(2.0, 2.0) == pytest.approx(1.0, abs=0.06)
    assert w.raycast(2.0, 2.0, [0.0], 5.0)[0] == pytest.approx(1.0, abs=0.05)
    with pytest.raises(MapFormatError, match="no free"):
        World.from_grid(OccupancyGrid.from_states(np.full((5, 5), UNKNOWN, np.int8), 0.1))


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_raycast_ranges_in_a_rotated_world(yaw):
    origin = Rigid2D(3.0, -1.0, yaw)
    w = World.from_grid(room(origin=origin))
    centre = origin.apply(np.array([2.0, 2.0]))
    angles = np.array([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi]) + yaw
    r = w.raycast(centre[0], centre[1], angles, 3.0)
    assert r == pytest.approx([1.9] * 4, abs=0.04)
    assert np.isinf(w.raycast(centre[0], centre[1], angles, 1.5)).all()


def test_diff_drive_kinematics():
    g = RobotGeometry()
    body = DiffDrive(Rigid2D(0.0, 0.0, 0.0), g)
    for _ in range(100):
        body.step(0.3, 0.3, 0.02)
    assert (body.x, body.y, body.yaw) == pytest.approx((0.6, 0.0, 0.0))
    v = 0.5 * g.wheel_base * 1.0  # 1 rad/s in place
    for _ in range(50):
        body.step(-v, v, 0.02)
    assert body.yaw == pytest.approx(1.0) and body.x == pytest.approx(0.6)


def test_blocked_move_reports_the_bump_bearing_and_stalls():
    w = World.from_grid(room())
    body = DiffDrive(Rigid2D(3.5, 2.0, 0.0))  # facing the +x wall, 0.4 m away
    bearing = None
    for _ in range(200):
        bearing = body.step(0.3, 0.3, 0.02, w)
        if bearing is not None:
            break
    assert bearing == pytest.approx(0.0, abs=0.2)
    assert body.last_travel == (0.0, 0.0)
    assert body.x + 0.17 == pytest.approx(3.9, abs=0.05)
    body2 = DiffDrive(Rigid2D(3.5, 2.0, 0.0))  # backing into a wall: no bumper there
    body2.yaw = math.pi
    for _ in range(200):
        assert body2.step(-0.3, -0.3, 0.02, w) is None


def test_same_seed_same_run_other_seed_other_run():
    w = World.from_grid(generate_rooms(3, rows=1, cols=2))
    start = start_poses(w, 1, np.random.default_rng(0))[0]

    def run(seed: int) -> tuple[np.ndarray, Rigid2D]:
        r = SimRobot(w, start, seed=seed, sensor="range", rate=20.0)
        r.run(60.0)
        return r.map.logodds, r.pose

    a, pa = run(5)
    b, pb = run(5)
    c, pc = run(6)
    assert np.array_equal(a, b) and pa == pb
    assert a.shape != c.shape or not np.array_equal(a, c)


def _max_pose_error(noise: OdometryNoise, duration: float = 120.0) -> tuple[float, float]:
    w = World.from_grid(generate_rooms(1, rows=1, cols=1))
    start = start_poses(w, 1, np.random.default_rng(2))[0]
    frame = Rigid2D(4.0, -2.0, 1.0)
    r = SimRobot(w, start, seed=9, noise=noise, rate=25.0, map_frame=frame)
    worst = (0.0, 0.0)
    for _ in range(int(duration * 25)):
        r.step()
        d, a = r.pose.distance(r.map_to_world.inverse() @ r.true_pose)
        worst = (max(worst[0], d), max(worst[1], a))
    return worst


def test_perfect_odometry_tracks_the_truth_in_the_map_frame():
    d, a = _max_pose_error(OdometryNoise.perfect())
    assert d < 1e-9 and a < 1e-9


def test_odometry_drift_is_bounded_by_glyph_fixes():
    noise = OdometryNoise(scale_sigma=0.01, base_sigma=0.01, wheel_sigma=0.01, glyph_interval=None)
    free_d, free_a = _max_pose_error(noise)
    fixed_d, fixed_a = _max_pose_error(OdometryNoise(
        scale_sigma=0.01, base_sigma=0.01, wheel_sigma=0.01, glyph_interval=2.0,
        glyph_sigma=(0.01, math.radians(0.5))))
    # Between fixes (2 s, <= 0.6 m of travel) drift stays small; without fixes it grows.
    assert fixed_d < 0.1 and fixed_a < math.radians(12)
    assert free_d > 2 * fixed_d and free_a > 2 * fixed_a


def test_start_poses_lie_in_free_space_within_spread():
    w = World.from_grid(generate_rooms(4))
    rng = np.random.default_rng(1)
    poses = start_poses(w, 6, rng, spread=3.0)
    pts = np.array([[p.x, p.y] for p in poses])
    assert all(w.clearance(p.x, p.y) >= 0.17 for p in poses)
    assert np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1)).max() <= 6.0 + 1e-9


def test_generated_rooms_are_connected_and_seeded():
    a, b = generate_rooms(11), generate_rooms(11)
    assert np.array_equal(a.states(), b.states())
    assert not np.array_equal(a.states(), generate_rooms(12).states()) or a.shape != generate_rooms(12).shape
    import cv2

    free = World.from_grid(a).free_mask(0.2).astype(np.uint8)
    n, _ = cv2.connectedComponents(free, connectivity=8)
    assert n == 2  # background + one region: every room reachable


def test_robot_explores_its_room():
    w = World.from_grid(generate_rooms(2, rows=1, cols=1))
    start = start_poses(w, 1, np.random.default_rng(3))[0]
    r = SimRobot(w, start, seed=4, sensor="bump")
    r.run(120.0)
    assert r.bumps > 10
    assert r.map.known_count() * r.map.resolution**2 > 3.0  # m^2 of seen floor


def test_ten_minutes_of_bump_mapping_match_the_room():
    """Thesis set-up: bumper + footprint, 0.1 m cells, 50 Hz, glyph fixes (every 10 s)."""
    # 10 s rather than the 5 s default: the thesis's glyphs were not always in view.
    world = generate_rooms(7, rows=1, cols=1, resolution=0.1, boxes=3)
    w = World.from_grid(world)
    start = start_poses(w, 1, np.random.default_rng(0))[0]
    r = SimRobot(w, start, seed=0, sensor="bump", resolution=0.1, rate=50.0,
                 noise=OdometryNoise(glyph_interval=10.0), map_frame=Rigid2D(1.0, 2.0, 0.5))
    r.run(600.0)
    m = r.map
    score = evalim(m, world, r.map_to_world.inverse(), d_max=2).score
    assert score >= 0.9
    # Same frame means the truth's frame: a transform off by a metre scores lower.
    off = Rigid2D(1.0, 0.0, 0.0) @ r.map_to_world.inverse()
    assert evalim(m, world, off, d_max=2).score < score


def test_range_robot_and_variable_dt():
    w = World.from_grid(generate_rooms(5, rows=1, cols=2))
    start = start_poses(w, 1, np.random.default_rng(0))[0]
    r = SimRobot(w, start, seed=1, sensor="range", range_sensor=RangeSensor(max_range=2.0))
    for dt in [0.02, 0.05, 0.1] * 100:
        r.step(dt)
    assert r.time == pytest.approx(17.0)
    s = r.map.states()
    assert (s == OCCUPIED).sum() > 50 and (s == FREE).sum() > 500
    with pytest.raises(ValueError, match="sensor"):
        SimRobot(w, start, sensor="sonar")


def test_explorer_backs_up_then_turns_away_from_the_bump():
    from remmerg.robot_side.explorer import Explorer, ExplorerParams

    p = ExplorerParams(wall_probability=0.0)
    ex = Explorer(RobotGeometry(), p, np.random.default_rng(0))
    assert ex.command(0.0, 0.02, None) == (p.speed, p.speed)
    cmds = [ex.command(0.02, 0.02, 0.6)] + [ex.command(0.04 + 0.02 * k, 0.02, None) for k in range(200)]
    assert cmds[0][0] < 0 and cmds[0][1] < 0  # backing up
    turning = [c for c in cmds if c[0] * c[1] < 0]
    assert turning and all(vl > 0 > vr for vl, vr in turning)  # left contact: turn right
    assert cmds[-1] == (p.speed, p.speed)  # then straight on


def test_explorer_wall_mode_arcs_toward_the_wall():
    from remmerg.robot_side.explorer import Explorer, ExplorerParams

    ex = Explorer(RobotGeometry(), ExplorerParams(wall_probability=1.0), np.random.default_rng(1))
    ex.command(0.0, 0.02, -0.6)  # contact on the right: the wall is on the right
    assert ex.mode == "wall" and ex.side == -1.0
    while ex._plan:
        ex.command(0.1, 0.02, None)
    vl, vr = ex.command(0.2, 0.02, None)
    assert vl > vr > 0  # curving right, into the wall


def test_raycast_agrees_with_a_fine_reference_march():
    world = generate_rooms(8, rows=2, cols=2)
    w = World.from_grid(world)
    rng = np.random.default_rng(5)
    angles = np.linspace(-math.pi, math.pi, 64, endpoint=False)
    steps = np.arange(0.0, 3.0, 0.1 * w.resolution)
    errors = []
    for pose in start_poses(w, 10, rng, separation=0.0):
        got = w.raycast(pose.x, pose.y, angles, 3.0)
        pts = np.stack([pose.x + np.cos(angles)[:, None] * steps,
                        pose.y + np.sin(angles)[:, None] * steps], axis=-1)
        hit = w.is_wall(pts)
        ref = np.where(hit.any(axis=1), steps[np.argmax(hit, axis=1)], np.inf)
        near = ref < 2.9
        errors.append(np.abs(got[near] - ref[near]))
    err = np.concatenate(errors)
    # Half-cell steps may clip the corner of a wall cell at grazing incidence.
    assert np.mean(err <= 0.5 * w.resolution + 1e-9) >= 0.98

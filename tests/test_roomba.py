"""The Roomba OI driver: pure parts, then the real driver against the emulator on a pty."""

from __future__ import annotations

import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from remmerg.node.robot_config import RobotConfig, RobotConfigError
from remmerg.node.roomba import ModeSupervisor, Odometry, Roomba, RoombaDisconnected, RoombaTimeout
from remmerg.node.roomba_oi import (
    STREAM_PACKETS,
    OIMode,
    SensorFrame,
    StreamParser,
    counts_delta,
    drive_direct_command,
    encode_frame,
    stream_command,
)
from remmerg.tools import roomba_emulator as emu

from remmerg.maps.transform import Rigid2D, wrap_angle


def frame_values(rng: np.random.Generator) -> dict[int, int]:
    return {7: int(rng.integers(0, 16)), 45: int(rng.integers(0, 64)),
            43: int(rng.integers(-32768, 32768)), 44: int(rng.integers(-32768, 32768)),
            35: int(rng.integers(0, 4))}


# -- wire format ----------------------------------------------------------------------

def test_frame_layout_and_checksum_follow_the_spec():
    f = encode_frame({7: 3, 45: 0b100001, 43: -2, 44: 513, 35: OIMode.SAFE})
    assert f[0] == 19 and f[1] == len(f) - 3 == 12
    assert list(f[2:-1]) == [7, 3, 45, 33, 43, 0xFF, 0xFE, 44, 2, 1, 35, 2]
    assert sum(f) & 0xFF == 0
    (frame,) = StreamParser().feed(f)
    assert (frame.bump_right, frame.bump_left, frame.wheel_drop) == (True, True, False)
    assert frame.light(0) and frame.light(5) and not frame.light(2)
    assert (frame.left_counts, frame.right_counts, frame.oi_mode) == (-2, 513, 2)


def test_commands_put_the_right_wheel_first_and_clamp():
    assert drive_direct_command(100, -200) == bytes([145, 0xFF, 0x38, 0x00, 0x64])
    assert drive_direct_command(900, -900) == bytes([145, 0xFE, 0x0C, 0x01, 0xF4])
    assert stream_command() == bytes([148, 5, *STREAM_PACKETS])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.3), st.floats(0.0, 0.3))
@example(4131, 0.25, 0.25)  # a truncated frame plus the next bytes that pass as a frame
def test_parser_finds_exactly_the_valid_frames_among_noise_and_truncations(seed, p_noise, p_cut):
    rng = np.random.default_rng(seed)
    stream, valid = bytearray(), []
    for _ in range(40):
        if rng.random() < p_noise:
            stream += rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        f = encode_frame(frame_values(rng))
        if rng.random() < p_cut:
            stream += f[:int(rng.integers(1, len(f)))]
        else:
            stream += f
            valid.append(f)
    parser, got = StreamParser(), []
    i = 0
    while i < len(stream):   # arbitrary read boundaries, as from a serial port
        n = int(rng.integers(1, 40))
        got += [fr.raw for fr in parser.feed(bytes(stream[i:i + n]))]
        i += n
    # A last frame whose checksum byte is 19 waits for the next bytes (overlap rule).
    got += [fr.raw for fr in parser.feed(bytes(20))]
    # Every valid frame is found, in order. A truncated frame followed by the next
    # one's first bytes can, rarely, itself pass the header, id and checksum tests
    # (the Open Interface's framing cannot tell it from a real frame): such a frame
    # may come in between, but only as bytes that are really in the stream.
    rest = iter(got)
    assert all(any(f == g for g in rest) for f in valid)
    extra = list(got)
    for f in valid:
        extra.remove(f)
    assert all(bytes(e) in bytes(stream) and sum(e) & 0xFF == 0 for e in extra)
    assert len(extra) <= 2 and parser.stats.frames == len(got)


def test_parser_rejects_a_bad_checksum_and_wrong_ids_but_keeps_the_next_frame():
    # (44: 20 would make the checksum byte 19, a header: the parser then holds the
    # frame back until the next bytes show no overlapping frame starts there.)
    good = encode_frame({7: 0, 45: 0, 43: 10, 44: 21, 35: 2})
    bad_sum = good[:-1] + bytes([(good[-1] + 1) & 0xFF])
    other = StreamParser((7, 35)).feed(encode_frame({7: 0, 35: 2}, (7, 35)))
    assert len(other) == 1
    p = StreamParser()
    assert [f.raw for f in p.feed(bad_sum + encode_frame({7: 0, 35: 2}, (7, 35)) + good)] == [good]
    assert p.stats.bad_checksum == 1


# -- odometry and mode supervision ---------------------------------------------------

def test_counts_delta_handles_roll_over_both_ways():
    assert counts_delta(-32768, 32767) == 1
    assert counts_delta(32767, -32768) == -1
    assert counts_delta(5, -5) == 10
    assert counts_delta(65535 & 0xFFFF, 0) == -1   # unsigned reading of -1


def test_odometry_straight_turn_and_roll_over():
    cfg = RobotConfig()
    one_m = 1000.0 * cfg.counts_per_mm
    for start in (0, 32000, -32768):
        odo = Odometry(cfg)
        odo.update(start, start)
        steps = 100
        for k in range(1, steps + 1):
            c = start + round(k * one_m / steps)
            odo.update(((c + 32768) % 65536) - 32768, ((c + 32768) % 65536) - 32768)
        assert odo.pose.x == pytest.approx(1.0, abs=1e-3) and abs(odo.pose.y) < 1e-9
    # In place: wheels in opposite directions by a quarter of the wheel-base circle.
    odo = Odometry(cfg)
    odo.update(0, 0)
    quarter = 0.25 * math.pi * cfg.wheel_base_m * 1000.0 * cfg.counts_per_mm
    for k in range(1, 51):
        c = round(k * quarter / 50)
        odo.update(-c, c)
    assert math.degrees(odo.pose.yaw) == pytest.approx(90.0, abs=0.1)
    assert math.hypot(odo.pose.x, odo.pose.y) < 1e-9


def test_supervisor_restores_safe_only_once_the_wheels_are_down():
    sup = ModeSupervisor(wanted=OIMode.SAFE, retry_s=0.2)
    frame = lambda mode, drop=False: SensorFrame(0x0C if drop else 0, 0, 0, 0, mode)  # noqa: E731
    assert not sup.observe(frame(OIMode.SAFE), 0.0)
    assert not sup.observe(frame(OIMode.PASSIVE, drop=True), 0.1)
    assert sup.passive_events == 1
    assert not sup.observe(frame(OIMode.PASSIVE, drop=True), 0.5)
    assert sup.observe(frame(OIMode.PASSIVE), 0.6)       # wheels down: send Safe
    assert not sup.observe(frame(OIMode.PASSIVE), 0.7)   # rate-limited
    assert sup.observe(frame(OIMode.PASSIVE), 0.9)
    assert not sup.observe(frame(OIMode.SAFE), 1.0)
    assert (sup.passive_events, sup.restores) == (1, 2)


def test_driver_on_a_loopback_port_skips_its_own_echoed_commands():
    robot = Roomba.open("loop://", stale_timeout=5.0)
    robot.start()   # the loopback echoes the commands: noise for the parser
    sent = []
    for k in range(20):
        f = encode_frame({7: 0, 45: 0, 43: 19 * k, 44: 19 * k, 35: OIMode.SAFE})
        robot.port.write(f)
        robot.drive_direct(19, 19 * 256 + 19)   # command bytes full of header values
        sent.append(f)
    got = []
    end = time.monotonic() + 2.0
    while len(got) < len(sent) and time.monotonic() < end:
        got += robot.poll(0.05)
    assert [g.raw for g in got] == sent
    assert robot.pose.x == pytest.approx(19 * 19 * RobotConfig().mm_per_count / 1000.0)
    robot.close()


# -- robot config ----------------------------------------------------------------------

def test_robot_config_defaults_and_files(tmp_path):
    cfg = RobotConfig()
    assert cfg.counts_per_mm == pytest.approx(508.8 / (math.pi * 72.0))
    assert cfg.bump_switches(0.0) == (True, True)
    assert cfg.bump_switches(math.radians(60)) == (True, False)
    assert cfg.bump_switches(math.radians(-60)) == (False, True)
    (tmp_path / "r.yaml").write_text("wheel_base_m: 0.25\nbumper_left_deg: [-10, 80]\n")
    (tmp_path / "r.json").write_text(json.dumps(cfg.to_dict()))
    assert RobotConfig.from_file(tmp_path / "r.yaml").wheel_base_m == 0.25
    assert RobotConfig.from_file(tmp_path / "r.json") == cfg
    (tmp_path / "bad.yaml").write_text("wheel_bse_m: 0.25\n")
    with pytest.raises(RobotConfigError, match=r"bad.yaml: unknown robot parameter\(s\) wheel_bse_m"):
        RobotConfig.from_file(tmp_path / "bad.yaml")
    with pytest.raises(RobotConfigError, match="wheel_base_m must be positive"):
        RobotConfig(wheel_base_m=0)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(RobotConfigError, match="broken.json: not valid JSON"):
        RobotConfig.from_file(tmp_path / "broken.json")


# -- the emulator's model, without a pty ----------------------------------------------

def test_emulator_model_obeys_modes_and_walls():
    world = emu.World.from_grid(emu.make_room(2.0, 2.0))
    m = emu.RoombaModel(world, Rigid2D(1.0, 1.0, 0.0), RobotConfig())
    cmds = emu.CommandParser().feed(bytes([128]) + drive_direct_command(200, 200))
    for op, data in cmds:
        m.command(op, data)
    assert m.mode == OIMode.PASSIVE and m.v_left == 0.0   # Passive ignores driving
    for op, data in emu.CommandParser().feed(bytes([131]) + drive_direct_command(200, 200)):
        m.command(op, data)
    for _ in range(400):
        m.step(0.015)
    v = m.values()
    assert v[7] & 0x03 == 0x03 and v[45] & 0b001100 == 0b001100   # both bumps, centre lights
    assert m.body.x == pytest.approx(2.0 - 0.17, abs=0.06)          # stopped at the wall
    m.drop_wheels(0.3)
    assert m.mode == OIMode.PASSIVE and m.values()[7] & 0x0C == 0x0C


# -- the real driver against the emulator over a pty -----------------------------------

class Emulator:
    """An emulator subprocess; stopped by its own pid."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.log = tmp_path / "emulator.jsonl"
        cmd = [sys.executable, "-m", "remmerg.tools.roomba_emulator", "--max-seconds", "30",
               "--log", str(self.log), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 10.0)
        assert ready, "emulator did not print its port"
        self.info = json.loads(self.proc.stdout.readline())
        self.port = self.info["port"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.proc.stdout.close()

    def records(self) -> list[dict]:
        return [json.loads(line) for line in self.log.read_text().splitlines()]


@pytest.fixture
def emulator(tmp_path):
    started: list[Emulator] = []

    def start(*args: str) -> Emulator:
        started.append(Emulator(tmp_path, *args))
        return started[-1]

    yield start
    for e in started:
        e.stop()


def run_until(robot: Roomba, cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        robot.poll(0.05)
        if cond():
            return True
    return False


def drain(robot: Roomba) -> list[SensorFrame]:
    """Pause the stream and read until the line is quiet; return the frames read."""
    robot.pause_stream()
    out: list[SensorFrame] = []
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < 0.2:
        frames = robot.poll(0.05)
        if frames:
            out += frames
            quiet_since = time.monotonic()
    return out


def test_square_odometry_matches_the_true_motion(emulator):
    e = emulator("--room", "4", "3", "--start", "1.5", "1.0", "0", "--speedup", "6",
                 "--encoder-start", "32000")
    robot = Roomba.open(e.port, stale_timeout=2.0)
    robot.start()
    assert run_until(robot, lambda: robot.last_frame is not None, 3.0)
    for _ in range(4):
        p0 = robot.pose
        robot.drive(0.25, 0.0)
        assert run_until(robot, lambda p0=p0: robot.pose.distance(p0)[0] >= 0.5, 5.0)
        robot.drive(0.0, 1.5)
        assert run_until(robot, lambda p0=p0: abs(wrap_angle(robot.pose.yaw - p0.yaw)) >= math.pi / 2, 5.0)
    robot.stop()
    drain(robot)
    odo = robot.pose
    robot.close()
    e.stop()
    frames = [r for r in e.records() if r.get("kind") == "valid"]
    assert frames[-1]["hex"] == robot.last_frame.raw.hex()
    t0 = Rigid2D(frames[0]["x"], frames[0]["y"], frames[0]["yaw"])
    t1 = Rigid2D(frames[-1]["x"], frames[-1]["y"], frames[-1]["yaw"])
    truth = t0.inverse().compose(t1)
    dist, ang = odo.distance(truth)
    assert robot.odometry.distance_m > 1.9
    print(f"square: odometry error {1000 * dist:.2f} mm, {math.degrees(ang):.3f} deg")
    assert dist < 0.01 and math.degrees(ang) < 0.5, (odo, truth)


def test_line_noise_and_truncated_frames_lose_nothing_and_invent_nothing(emulator):
    e = emulator("--noise", "0.05", "--truncate", "0.05", "--corrupt", "0.05", "--seed", "7")
    robot = Roomba.open(e.port)
    robot.start()
    robot.drive(0.1, 0.2)   # moving, so every frame differs
    parsed = []
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        parsed += [f.raw.hex() for f in robot.poll(0.05)]
    parsed += [f.raw.hex() for f in drain(robot)]
    robot.close()
    e.stop()
    recs = e.records()
    sent_valid = [r["hex"] for r in recs if r.get("kind") == "valid"]
    summary = recs[-1]["counts"]
    print(f"noise: emulator {summary}, parser {robot.parser.stats.as_dict()}")
    assert summary["truncated"] > 0 and summary["noise_bytes"] > 0 and summary["corrupt"] > 0
    assert summary["overflow"] == 0
    assert robot.parser.stats.frames == len(sent_valid) > 60
    moving = sent_valid[3:]   # the first frames may precede the drive command
    assert len(set(moving)) == len(moving)
    assert robot.parser.stats.bad_checksum + robot.parser.stats.bad_ids > 0
    assert parsed == sent_valid


@pytest.mark.parametrize("trigger", ["scheduled", "SIGUSR1"])
def test_passive_after_a_wheel_drop_is_detected_and_safe_restored(emulator, trigger):
    args = ("--wheel-drop-at", "0.6") if trigger == "scheduled" else ()
    e = emulator(*args, "--wheel-drop-s", "0.3")
    robot = Roomba.open(e.port)
    robot.start()
    robot.drive(0.1, 0.0)
    if trigger == "SIGUSR1":
        assert run_until(robot, lambda: robot.pose.x > 0.02, 3.0)
        os.kill(e.proc.pid, signal.SIGUSR1)
    assert run_until(robot, lambda: robot.supervisor.passive_events == 1, 5.0)
    assert run_until(robot, lambda: robot.last_frame.oi_mode == OIMode.SAFE, 3.0)
    assert robot.supervisor.restores >= 1
    x0 = robot.pose.x
    robot.drive(0.1, 0.0)   # after a fall to Passive the motors are off: drive again
    assert run_until(robot, lambda: robot.pose.x > x0 + 0.02, 3.0)
    robot.close()
    e.stop()
    recs = e.records()
    modes = [(r["mode"], r["op"]) for r in recs if r.get("kind") == "mode"]
    assert modes[:2] == [(OIMode.PASSIVE, 128), (OIMode.SAFE, 131)]
    assert [r["mode"] for r in recs if r.get("kind") == "wheel_drop"] == [OIMode.PASSIVE]
    assert modes.count((OIMode.SAFE, 131)) >= 2   # Safe again, sent by the supervisor


def test_unplugged_port_raises_a_clear_error_in_bounded_time(emulator):
    e = emulator()
    robot = Roomba.open(e.port)
    robot.start()
    assert run_until(robot, lambda: robot.last_frame is not None, 3.0)
    os.kill(e.proc.pid, signal.SIGTERM)
    t0 = time.monotonic()
    with pytest.raises(RoombaDisconnected, match="port gone"):
        run_until(robot, lambda: False, 5.0)
    assert time.monotonic() - t0 < 2.0
    robot.close()


def test_a_silent_robot_raises_timeout_not_a_hang(emulator):
    e = emulator()
    robot = Roomba.open(e.port, stale_timeout=0.3)
    robot.start()
    assert run_until(robot, lambda: robot.last_frame is not None, 3.0)
    robot.pause_stream()   # a paused stream is not an error, however long
    drain(robot)
    paused_at, n = time.monotonic(), robot.parser.stats.frames
    while time.monotonic() - paused_at < 0.6:
        assert robot.poll(0.05) == []
    robot.resume_stream()
    assert run_until(robot, lambda: robot.parser.stats.frames > n, 2.0)
    os.kill(e.proc.pid, signal.SIGSTOP)   # the robot hangs: the port stays open, silent
    try:
        t0 = time.monotonic()
        with pytest.raises(RoombaTimeout, match="no valid sensor frame"):
            run_until(robot, lambda: False, 5.0)
        assert time.monotonic() - t0 < 2.0
    finally:
        os.kill(e.proc.pid, signal.SIGCONT)
    robot.close()


def test_open_missing_port_and_bad_cli_input(capsys):
    with pytest.raises(RoombaDisconnected, match="cannot open serial port"):
        Roomba.open("/dev/does-not-exist-remmerg")
    assert emu.main(["--noise", "2"]) == 2
    assert "--noise must be a probability" in capsys.readouterr().err


def test_walls_of_the_world_close_the_bumpers_over_the_pty(emulator):
    e = emulator("--room", "2", "2", "--start", "1.2", "1.0", "0", "--speedup", "6")
    robot = Roomba.open(e.port)
    robot.start()
    robot.drive(0.2, 0.0)
    assert run_until(robot, lambda: robot.last_frame is not None and robot.last_frame.bump_left
                     and robot.last_frame.bump_right, 5.0)
    assert robot.last_frame.light(2) and robot.last_frame.light(3)   # centre light bumpers
    x_at_contact = robot.pose.x
    for _ in robot.frames(0.3):   # pushing on: the wheels stall, the encoders stand still
        pass
    assert robot.pose.x == pytest.approx(x_at_contact, abs=0.005)
    assert robot.pose.x == pytest.approx(2.0 - 1.2 - 0.17, abs=0.06)   # wall at x = 2 m
    robot.close()


def test_a_cut_frame_followed_by_a_real_one_never_makes_a_false_frame():
    # A frame cut just before its checksum, followed by a real frame whose header
    # byte (19) happens to complete the checksum: the 8-bit checksum passes, and
    # only the overlap rule tells the false candidate from the real frame after it.
    real = encode_frame({7: 0, 45: 0, 43: 1000, 44: -1000, 35: 2})
    for v in range(256):
        head = encode_frame({7: 1, 45: 2, 43: v, 44: 7, 35: 2})[:-1]
        if (sum(head) + real[0]) & 0xFF == 0:
            break
    else:
        raise AssertionError("no value completes the checksum")
    p = StreamParser()
    got = [f.raw for f in p.feed(head + real + real)]
    assert got == [real, real]
    assert p.stats.overlapped == 1


def test_values_outside_their_packet_range_are_refused():
    frame = bytearray(encode_frame({7: 0, 45: 0, 43: 0, 44: 0, 35: 2}))
    frame[-2] = 19  # OI mode 19 does not exist
    frame[-1] = (-(sum(frame[:-1]))) & 0xFF  # keep the checksum right
    p = StreamParser()
    assert p.feed(bytes(frame)) == []
    assert p.stats.bad_values == 1


def test_a_frame_ending_in_a_header_byte_is_released_by_the_next_bytes():
    held = encode_frame({7: 0, 45: 0, 43: 10, 44: 20, 35: 2})
    assert held[-1] == 19
    p = StreamParser()
    assert p.feed(held) == []  # an overlapping frame could start at its last byte
    nxt = encode_frame({7: 0, 45: 0, 43: 11, 44: 20, 35: 2})
    assert [f.raw for f in p.feed(nxt)] == [held, nxt]

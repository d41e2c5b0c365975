"""``remmerg emulator``: a fake Roomba on a pseudo-terminal that speaks the Open Interface.

It opens a pty pair (``os.openpty``, both ends raw), prints the slave's path as
one JSON line ``{"port": "/dev/pts/N", "pid": PID}`` on stdout, and then behaves
like a Roomba on that port: it parses OI commands (Start, Safe, Full, Drive,
Drive Direct, Sensors, Query List, Stream, Pause/Resume, Stop), moves a disc
robot by differential-drive physics in a world (a ROS map file, or a generated
rectangular room) with :mod:`remmerg.robot_side.world`'s collision model, and streams the
requested packets every 15 ms (bumps where the world has walls, light bumpers,
encoder counts that roll over, OI mode). A simulated wheel drop (``SIGUSR1``, or
``--wheel-drop-at``) sends a robot in Safe mode to Passive, as a real one does.

For tests it can damage its output: ``--noise P`` inserts 1-8 random bytes
before a frame with probability P, ``--truncate P`` sends only a prefix of a
frame, ``--corrupt P`` flips one byte of it; ``--log FILE`` writes one JSON line
per frame sent (kind valid / truncated / corrupt / overflow, hex bytes, true
pose) so a test can check that exactly the valid frames were parsed.
``--speedup K`` runs simulated time K times faster than the 15 ms frame clock.
Exit: SIGTERM / SIGINT, or ``--max-seconds``; closing the pty is what a driver
sees as an unplugged cable.
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import json
import math
import os
import select
import signal
import struct
import sys
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from remmerg.node.robot_config import RobotConfig
from remmerg.node.roomba_oi import PACKET_SIZES, OIMode, Opcode, encode_frame
from remmerg.tools.common import ArgumentParser, UsageError, cli_entry

from remmerg.maps.grid import FREE, OCCUPIED, OccupancyGrid
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.sim import DiffDrive, RobotGeometry
from remmerg.robot_side.world import World

__all__ = ["EmulatorConfig", "RoombaModel", "CommandParser", "run", "main", "make_room"]

TICK_S = 0.015
#: Data bytes after each opcode; None = variable (first data byte is a count).
COMMAND_BYTES: dict[int, int | None] = {
    7: 0, 128: 0, 129: 1, 131: 0, 132: 0, 133: 0, 134: 0, 135: 0, 136: 0, 143: 0,
    137: 4, 142: 1, 145: 4, 148: None, 149: None, 150: 1, 173: 0,
}


@dataclass
class EmulatorConfig:
    """Everything ``run`` needs (``main`` builds it from the command line)."""

    world: str | None = None
    room: tuple[float, float] = (4.0, 3.0)
    start: tuple[float, float, float] | None = None
    robot: RobotConfig = field(default_factory=RobotConfig)
    noise: float = 0.0
    truncate: float = 0.0
    corrupt: float = 0.0
    seed: int = 0
    speedup: float = 1.0
    encoder_start: int = 0
    wheel_drop_at: tuple[float, ...] = ()
    wheel_drop_s: float = 0.3
    max_seconds: float | None = None
    log: str | None = None


def make_room(width: float, height: float, resolution: float = 0.05) -> OccupancyGrid:
    """A rectangular room of free cells inside a one-cell wall, origin at its corner."""
    cols, rows = int(round(width / resolution)) + 2, int(round(height / resolution)) + 2
    states = np.full((rows, cols), FREE, np.int8)
    states[0, :] = states[-1, :] = states[:, 0] = states[:, -1] = OCCUPIED
    return OccupancyGrid.from_states(states, resolution, Rigid2D(-resolution, -resolution, 0.0))


class CommandParser:
    """Splits the host's byte stream into (opcode, data) commands."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.unknown = 0

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out: list[tuple[int, bytes]] = []
        while self._buf:
            op = self._buf[0]
            if op not in COMMAND_BYTES:
                self.unknown += 1
                del self._buf[0]
                continue
            n = COMMAND_BYTES[op]
            if n is None:
                if len(self._buf) < 2:
                    break
                n = 1 + self._buf[1]
            if len(self._buf) < 1 + n:
                break
            out.append((op, bytes(self._buf[1:1 + n])))
            del self._buf[:1 + n]
        return out


class RoombaModel:
    """The robot: OI mode, wheel speeds, body, encoders and sensors in a world."""

    def __init__(self, world: World, start: Rigid2D, config: RobotConfig, encoder_start: int = 0):
        self.world = world
        self.config = config
        self.body = DiffDrive(start, RobotGeometry(radius=config.footprint_radius_m,
                                                   wheel_base=config.wheel_base_m))
        self.mode = OIMode.OFF
        self.v_left = self.v_right = 0.0   # m/s commanded
        self.enc = [float(encoder_start), float(encoder_start)]
        self.bumps = (False, False)
        self.wheel_drop_until = -math.inf
        self.t = 0.0
        self.stream_ids: tuple[int, ...] = ()
        self.streaming = False

    # -- commands -------------------------------------------------------------
    def command(self, op: int, data: bytes) -> bytes:
        """Apply one command; return the bytes to answer (Sensors / Query List)."""
        if op == Opcode.START:
            self.mode = OIMode.PASSIVE if self.mode == OIMode.OFF else self.mode
        elif op in (Opcode.SAFE, Opcode.FULL) and self.mode != OIMode.OFF:
            self.mode = OIMode.SAFE if op == Opcode.SAFE else OIMode.FULL
            if self.mode == OIMode.SAFE and self.wheel_dropped:
                self._to_passive()
        elif op == Opcode.STOP:
            self.mode, self.streaming = OIMode.OFF, False
            self.v_left = self.v_right = 0.0
        elif op in (133, 134, 135, 136, 143) and self.mode != OIMode.OFF:
            self._to_passive()   # Power / cleaning / dock commands leave OI control
        elif op in (Opcode.DRIVE_DIRECT, Opcode.DRIVE) and self.mode in (OIMode.SAFE, OIMode.FULL):
            a, b = struct.unpack(">hh", data)
            if op == Opcode.DRIVE_DIRECT:   # right wheel first on the wire
                self.v_right, self.v_left = _clamp(a), _clamp(b)
            else:
                self.v_left, self.v_right = self._drive(a, b)
        elif op == Opcode.STREAM and self.mode != OIMode.OFF:
            ids = tuple(data[1:])
            self.stream_ids = tuple(p for p in ids if p in PACKET_SIZES)
            self.streaming = bool(self.stream_ids)
        elif op == Opcode.PAUSE_RESUME_STREAM:
            self.streaming = bool(data[0]) and bool(self.stream_ids)
        elif op == Opcode.SENSORS and self.mode != OIMode.OFF:
            return self._packets((data[0],))
        elif op == Opcode.QUERY_LIST and self.mode != OIMode.OFF:
            return self._packets(tuple(data[1:]))
        return b""

    def _drive(self, velocity: int, radius: int) -> tuple[float, float]:
        v = _clamp(velocity)
        if radius in (-32768, 32767):
            return v, v
        half = 0.5 * self.config.wheel_base_m
        if radius in (1, -1):   # turn in place: 1 counter-clockwise, -1 clockwise
            return -v * radius, v * radius
        r = max(-2.0, min(2.0, radius / 1000.0))
        return v * (r - half) / r, v * (r + half) / r

    def _packets(self, ids: tuple[int, ...]) -> bytes:
        v = self.values()
        out = bytearray()
        for pid in ids:
            if pid in PACKET_SIZES:
                n = PACKET_SIZES[pid]
                out += (v[pid] & 0xFFFF).to_bytes(2, "big") if n == 2 else bytes([v[pid] & 0xFF])
        return bytes(out)

    # -- physics ----------------------------------------------------------------
    @property
    def wheel_dropped(self) -> bool:
        return self.t < self.wheel_drop_until

    def drop_wheels(self, duration: float) -> None:
        """Lift the robot for ``duration`` simulated seconds."""
        self.wheel_drop_until = self.t + duration
        if self.mode == OIMode.SAFE:
            self._to_passive()

    def _to_passive(self) -> None:
        self.mode = OIMode.PASSIVE
        self.v_left = self.v_right = 0.0

    def step(self, dt: float) -> None:
        """Advance simulated time by ``dt`` s in sub-steps of at most 5 mm of travel."""
        moving = self.mode in (OIMode.SAFE, OIMode.FULL) and not self.wheel_dropped
        vl, vr = (self.v_left, self.v_right) if moving else (0.0, 0.0)
        n = max(1, math.ceil(max(abs(vl), abs(vr)) * dt / 0.005))
        h = dt / n
        left = right = False
        cpm = self.config.counts_per_mm * 1000.0
        for _ in range(n):
            contact = self.body.step(vl, vr, h, self.world)
            dl, dr = self.body.last_travel
            self.enc[0] += dl * cpm
            self.enc[1] += dr * cpm
            if contact is not None:
                sl, sr = self.config.bump_switches(contact)
                left, right = left or sl, right or sr
        self.bumps = (left, right)
        self.t += dt
        if self.mode == OIMode.SAFE and self.wheel_dropped:
            self._to_passive()

    def light_bumper(self) -> int:
        b = self.body
        angles = b.yaw + np.radians(np.asarray(self.config.light_bumper_deg))
        reach = self.config.footprint_radius_m + self.config.light_bumper_range_m
        ranges = self.world.raycast(b.x, b.y, angles, reach)
        return sum(1 << i for i, r in enumerate(ranges) if math.isfinite(r))

    def values(self) -> dict[int, int]:
        """Current value of every packet the emulator knows."""
        left, right = self.bumps
        drop = 0x0C if self.wheel_dropped else 0
        return {7: int(right) | int(left) << 1 | drop, 45: self.light_bumper(),
                43: _s16(self.enc[0]), 44: _s16(self.enc[1]), 35: self.mode}


def _clamp(v: int) -> float:
    return max(-500, min(500, v)) / 1000.0


def _s16(counts: float) -> int:
    v = math.floor(counts) & 0xFFFF
    return v - 0x10000 if v >= 0x8000 else v


# -- the pty loop ------------------------------------------------------------------

class Emulator:
    """The robot on a pty: reads commands, steps physics, streams frames, logs."""

    def __init__(self, config: EmulatorConfig, model: RoombaModel, log: IO[str] | None) -> None:
        self.cfg = config
        self.model = model
        self.log = log
        self.rng = np.random.default_rng(config.seed)
        self.parser = CommandParser()
        self.master, self.slave = os.openpty()
        # Raw mode on our end so no byte is translated or echoed, whatever the
        # driver does with its own termios settings.
        tty.setraw(self.slave)
        tty.setraw(self.master)
        fl = fcntl.fcntl(self.master, fcntl.F_GETFL)
        fcntl.fcntl(self.master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self.port = os.ttyname(self.slave)
        self.counts: dict[str, int] = {"valid": 0, "truncated": 0, "corrupt": 0, "overflow": 0,
                                       "noise_bytes": 0, "frames": 0}
        self.running = True

    def _log(self, **rec: Any) -> None:
        if self.log is not None:
            self.log.write(json.dumps(rec) + "\n")

    def _send(self, data: bytes) -> int:
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0   # the host does not read: the bytes are lost, as on a real UART

    def _frame(self) -> None:
        m = self.model
        frame = encode_frame(m.values(), m.stream_ids)
        seq = self.counts["frames"]
        self.counts["frames"] += 1
        if self.rng.random() < self.cfg.noise:
            junk = self.rng.integers(0, 256, int(self.rng.integers(1, 9)), dtype=np.uint8).tobytes()
            self.counts["noise_bytes"] += self._send(junk)
            self._log(seq=seq, kind="noise", hex=junk.hex())
        kind = "valid"
        if self.rng.random() < self.cfg.truncate:
            frame, kind = frame[:int(self.rng.integers(1, len(frame)))], "truncated"
        elif self.rng.random() < self.cfg.corrupt:
            k = int(self.rng.integers(0, len(frame)))
            frame = frame[:k] + bytes([frame[k] ^ int(self.rng.integers(1, 256))]) + frame[k + 1:]
            kind = "corrupt"
        if self._send(frame) < len(frame) and kind == "valid":
            kind = "overflow"
        self.counts[kind] += 1
        b = m.body
        self._log(seq=seq, kind=kind, hex=frame.hex(), t=round(m.t, 4), x=b.x, y=b.y, yaw=b.yaw,
                  mode=m.mode)

    def _read_commands(self, timeout: float) -> None:
        r, _, _ = select.select([self.master], [], [], max(0.0, timeout))
        if not r:
            return
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:   # EIO: nobody holds the slave open (cannot happen: we do)
            if exc.errno != errno.EIO:
                raise
            return
        for op, args in self.parser.feed(data):
            before = self.model.mode
            reply = self.model.command(op, args)
            if reply:
                self._send(reply)
            if self.model.mode != before:
                self._log(kind="mode", t=round(self.model.t, 4), mode=self.model.mode, op=op)

    def serve(self, clock: Callable[[], float] = time.monotonic) -> None:
        """Run until stopped: one physics step and one frame every 15 ms."""
        drops = sorted(self.cfg.wheel_drop_at)
        t0 = next_tick = clock()
        while self.running:
            now = clock()
            if self.cfg.max_seconds is not None and now - t0 > self.cfg.max_seconds:
                break
            if now < next_tick:
                self._read_commands(next_tick - now)
                continue
            while drops and self.model.t >= drops[0]:
                drops.pop(0)
                self.drop_wheels()
            self.model.step(TICK_S * self.cfg.speedup)
            if self.model.streaming:
                self._frame()
            next_tick += TICK_S
            if now - next_tick > 0.1:   # we were descheduled: do not burst to catch up
                next_tick = now

    def drop_wheels(self) -> None:
        self.model.drop_wheels(self.cfg.wheel_drop_s)
        self._log(kind="wheel_drop", t=round(self.model.t, 4), mode=self.model.mode)

    def close(self) -> None:
        b = self.model.body
        self._log(kind="summary", counts=self.counts, unknown_opcodes=self.parser.unknown,
                  x=b.x, y=b.y, yaw=b.yaw, mode=self.model.mode)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def _start_pose(world: World, config: EmulatorConfig) -> Rigid2D:
    if config.start is not None:
        pose = Rigid2D(*config.start)
        if world.collides(pose.x, pose.y, config.robot.footprint_radius_m):
            raise UsageError(f"start pose ({pose.x}, {pose.y}) puts the robot in a wall")
        return pose
    clear = cv2.distanceTransform((~world.wall).astype(np.uint8), cv2.DIST_L2, 5)
    r, c = np.unravel_index(int(np.argmax(clear)), clear.shape)
    p = world.lattice.cell_to_world(r, c)
    return Rigid2D(float(p[0]), float(p[1]), 0.0)


def run(config: EmulatorConfig, *, out: IO[str] | None = None) -> int:
    """Serve a fake Roomba until SIGTERM/SIGINT or ``max_seconds``; print the port first."""
    if config.world:
        from remmerg.maps.mapio import read_map

        grid = read_map(config.world)
    else:
        grid = make_room(*config.room)
    world = World.from_grid(grid)
    model = RoombaModel(world, _start_pose(world, config), config.robot, config.encoder_start)
    log = open(config.log, "w", encoding="utf-8") if config.log else None  # noqa: SIM115
    emu = Emulator(config, model, log)

    def stop(signum: int, frame: object) -> None:
        emu.running = False

    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda s, f: emu.drop_wheels())
    try:
        out = out or sys.stdout
        p = model.body.pose
        out.write(json.dumps({"port": emu.port, "pid": os.getpid(),
                              "start": {"x": p.x, "y": p.y, "yaw": p.yaw}}) + "\n")
        out.flush()
        emu.serve()
    finally:
        emu.close()
        if log is not None:
            log.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="remmerg emulator",
                       description=(__doc__ or "").split("\n\n")[0].split(": ", 1)[-1],
                       epilog="It prints one JSON line {\"port\", \"pid\", \"start\"} on stdout, "
                              "then serves until SIGINT/SIGTERM (or --max-seconds);\ngive the port to "
                              "'remmerg robot --source roomba --serial PORT'.")
    p.add_argument("--world", help="ROS map YAML of the world (default: a generated room)")
    p.add_argument("--room", nargs=2, type=float, metavar=("W", "H"), default=(4.0, 3.0),
                   help="size (m) of the generated rectangular room (default 4 3)")
    p.add_argument("--start", nargs=3, type=float, metavar=("X", "Y", "YAW"),
                   help="true start pose in the world frame (default: the most open spot)")
    p.add_argument("--robot-config", help="robot geometry, JSON or YAML (default: Roomba 560)")
    p.add_argument("--noise", type=float, default=0.0, metavar="P",
                   help="probability of random bytes before a frame (default 0)")
    p.add_argument("--truncate", type=float, default=0.0, metavar="P",
                   help="probability that a frame is cut short (default 0)")
    p.add_argument("--corrupt", type=float, default=0.0, metavar="P",
                   help="probability that one byte of a frame is flipped (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the line noise (default 0)")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="simulated seconds per second of frame clock (default 1)")
    p.add_argument("--encoder-start", type=int, default=0, help="initial encoder counts")
    p.add_argument("--wheel-drop-at", type=float, action="append", default=[], metavar="T",
                   help="simulated time (s) of a wheel drop (repeatable; SIGUSR1 also drops)")
    p.add_argument("--wheel-drop-s", type=float, default=0.3, metavar="S",
                   help="wheel drop duration in seconds (default 0.3)")
    p.add_argument("--max-seconds", type=float, metavar="S", help="exit after this many wall-clock seconds")
    p.add_argument("--log", metavar="FILE", help="write one JSON line per frame / event to this file")
    return p


def _finite(value: float) -> bool:
    return math.isfinite(value)


def _check_args(a: argparse.Namespace) -> None:
    """One line and exit 2 for every flag the emulator cannot honour."""
    for name in ("noise", "truncate", "corrupt"):
        if not 0.0 <= getattr(a, name) <= 1.0:
            raise UsageError(f"--{name} must be a probability in [0, 1], got {getattr(a, name)}")
    if not (_finite(a.speedup) and a.speedup > 0):
        raise UsageError(f"--speedup must be a positive number, got {a.speedup}")
    if not (_finite(a.wheel_drop_s) and a.wheel_drop_s >= 0):
        raise UsageError(f"--wheel-drop-s must be >= 0, got {a.wheel_drop_s}")
    if not all(_finite(v) and 0.5 <= v <= 200.0 for v in a.room):
        raise UsageError(f"--room W H must lie in [0.5, 200] metres, got {a.room[0]} {a.room[1]}")
    if a.start is not None and not all(_finite(v) for v in a.start):
        raise UsageError(f"--start X Y YAW must be finite numbers, got {' '.join(map(str, a.start))}")
    if a.max_seconds is not None and not (_finite(a.max_seconds) and a.max_seconds > 0):
        raise UsageError(f"--max-seconds must be a positive number, got {a.max_seconds}")
    if not 0 <= a.encoder_start <= 65535:
        raise UsageError(f"--encoder-start must lie in [0, 65535], got {a.encoder_start}")
    if not all(_finite(t) and t >= 0 for t in a.wheel_drop_at):
        raise UsageError("--wheel-drop-at T must be a simulated time >= 0")


@cli_entry("remmerg emulator")
def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    _check_args(a)
    robot = RobotConfig.from_file(a.robot_config) if a.robot_config else RobotConfig()
    cfg = EmulatorConfig(world=a.world, room=tuple(a.room), start=tuple(a.start) if a.start else None,
                         robot=robot, noise=a.noise, truncate=a.truncate, corrupt=a.corrupt,
                         seed=a.seed, speedup=a.speedup, encoder_start=a.encoder_start,
                         wheel_drop_at=tuple(a.wheel_drop_at), wheel_drop_s=a.wheel_drop_s,
                         max_seconds=a.max_seconds, log=a.log)
    if cfg.world and not Path(cfg.world).exists():
        raise UsageError(f"{cfg.world}: no such world map")
    if cfg.world and Path(cfg.world).is_dir():
        raise UsageError(f"{cfg.world}: is a directory, not a world map YAML")
    return run(cfg)


if __name__ == "__main__":
    sys.exit(main())

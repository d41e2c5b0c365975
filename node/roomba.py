"""A Roomba driver over the iRobot Open Interface (OI), on pyserial.

The protocol itself (opcodes, command bytes, stream frames and their parser) is
in :mod:`remmerg.node.roomba_oi`. Here: :class:`Odometry` (dead reckoning from the
streamed encoder counts and the robot's geometry), :class:`ModeSupervisor` (back
to Safe/Full after a fall to Passive) -- both pure, they need no port -- and
:class:`Roomba`, which ties them to a serial port (115200 8N1) and never blocks
longer than its timeouts: a vanished port raises :class:`RoombaDisconnected`, a
silent one :class:`RoombaTimeout`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import serial

from remmerg.errors import RemmergError
from remmerg.maps.transform import Rigid2D

from .robot_config import RobotConfig
from .roomba_oi import (
    BAUD,
    STREAM_PACKETS,
    OIMode,
    Opcode,
    SensorFrame,
    StreamParser,
    counts_delta,
    drive_direct_command,
    stream_command,
)

__all__ = [
    "RoombaError", "RoombaDisconnected", "RoombaTimeout",
    "Odometry", "ModeSupervisor", "Roomba",
]


class RoombaError(RemmergError):
    """Root of the driver's errors."""


class RoombaDisconnected(RoombaError, ConnectionError):
    """The serial port went away (cable unplugged, emulator closed)."""


class RoombaTimeout(RoombaError, TimeoutError):
    """The robot sent no valid sensor frame for longer than the allowed time."""


# -- odometry and mode supervision ---------------------------------------------------

class Odometry:
    """Dead reckoning from cumulative 16-bit encoder counts.

    The first reading only sets the reference; later ones integrate the
    roll-over-safe deltas with the midpoint rule, exact for constant wheel
    speeds between readings to second order in the heading change.
    """

    def __init__(self, config: RobotConfig | None = None, pose: Rigid2D | None = None) -> None:
        self.config = config or RobotConfig()
        self.pose = pose or Rigid2D.identity()
        self.distance_m = 0.0
        self._last: tuple[int, int] | None = None

    def reset(self, pose: Rigid2D | None = None) -> None:
        """Set the pose (default: origin) and keep the encoder reference."""
        self.pose = pose or Rigid2D.identity()
        self.distance_m = 0.0

    def update(self, left_counts: int, right_counts: int) -> Rigid2D:
        """Integrate a reading; return the motion since the previous one (robot frame)."""
        if self._last is None:
            self._last = (left_counts, right_counts)
            return Rigid2D.identity()
        dl_c = counts_delta(left_counts, self._last[0])
        dr_c = counts_delta(right_counts, self._last[1])
        self._last = (left_counts, right_counts)
        k = self.config.mm_per_count / 1000.0
        dl, dr = dl_c * k, dr_c * k
        d = 0.5 * (dl + dr)
        dth = (dr - dl) / self.config.wheel_base_m
        delta = Rigid2D(d * math.cos(0.5 * dth), d * math.sin(0.5 * dth), dth)
        self.pose = self.pose.compose(delta)
        self.distance_m += abs(d)
        return delta


@dataclass
class ModeSupervisor:
    """Brings the robot back to the wanted mode after it fell to Passive.

    In Safe mode the robot drops to Passive on a cliff, a wheel drop or the
    charger; packet 35 shows it. Safe is re-sent once the wheels are down again,
    at most every ``retry_s`` seconds (re-sending it during a wheel drop would
    only bounce back to Passive).
    """

    wanted: int = OIMode.SAFE
    retry_s: float = 0.2
    passive_events: int = 0
    restores: int = 0
    last_mode: int | None = None
    _last_try: float = field(default=-math.inf, repr=False)

    def observe(self, frame: SensorFrame, now: float) -> bool:
        """Feed a frame; True when the caller should send the wanted mode's opcode now."""
        mode = frame.oi_mode
        if mode == OIMode.PASSIVE and self.last_mode in (OIMode.SAFE, OIMode.FULL):
            self.passive_events += 1
        self.last_mode = mode
        if mode == self.wanted or self.wanted == OIMode.PASSIVE:
            return False
        if frame.wheel_drop or now - self._last_try < self.retry_s:
            return False
        self._last_try = now
        self.restores += 1
        return True


# -- the driver ----------------------------------------------------------------------

@dataclass
class Roomba:
    """A Roomba on a serial port, streaming sensors and integrating odometry.

    Parameters
    ----------
    port
        An open ``serial.Serial``-like object (read/write/in_waiting/close).
    config
        Robot geometry.
    mode
        ``"safe"`` or ``"full"``: the mode to enter and to keep.
    stale_timeout
        Raise :class:`RoombaTimeout` when no valid frame came for this long (s).
    clock
        Monotonic clock (s); injectable for tests.
    command_gap_s
        Pause after each start-up command (s).
    """

    port: Any
    config: RobotConfig = field(default_factory=RobotConfig)
    mode: str = "safe"
    stale_timeout: float = 1.0
    clock: Callable[[], float] = time.monotonic
    name: str = "roomba"
    command_gap_s: float = 0.03

    def __post_init__(self) -> None:
        if self.mode not in ("safe", "full"):
            raise ValueError(f"mode must be 'safe' or 'full', got {self.mode!r}")
        self.parser = StreamParser(STREAM_PACKETS)
        self.odometry = Odometry(self.config)
        wanted = OIMode.SAFE if self.mode == "safe" else OIMode.FULL
        self.supervisor = ModeSupervisor(wanted=wanted)
        self.last_frame: SensorFrame | None = None
        self._last_valid = self.clock()
        self._closed = False
        self._paused = False
        # Reads block at most this long, so poll() keeps its deadline; set once,
        # because changing a pyserial timeout reconfigures the port.
        if getattr(self.port, "timeout", None) is None or self.port.timeout > 0.02:
            self.port.timeout = 0.02

    @classmethod
    def open(cls, url: str, *, timeout: float = 0.02, **kwargs: Any) -> Roomba:
        """Open ``url`` (a device path, or any pyserial URL) at 115200 8N1."""
        try:
            port = serial.serial_for_url(url, baudrate=BAUD, bytesize=serial.EIGHTBITS,
                                         parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                         timeout=timeout, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RoombaDisconnected(f"{url}: cannot open serial port: {exc}") from exc
        return cls(port, name=url, **kwargs)

    # -- commands ----------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except serial.SerialTimeoutException as exc:
            raise RoombaTimeout(f"{self.name}: write timed out, the robot does not read") from exc
        except (serial.SerialException, OSError) as exc:
            raise RoombaDisconnected(f"{self.name}: write failed, port gone: {exc}") from exc

    def start(self) -> None:
        """Start the OI, enter Safe/Full and start streaming the driver's packets."""
        opcode = Opcode.SAFE if self.mode == "safe" else Opcode.FULL
        # A real OI may drop a command that arrives while it is still changing
        # mode, so leave it a moment after Start and after Safe/Full.
        for cmd in (bytes([Opcode.START]), bytes([opcode]), stream_command(STREAM_PACKETS)):
            self._write(cmd)
            time.sleep(self.command_gap_s)
        self._last_valid = self.clock()

    def drive_direct(self, left_mm_s: float, right_mm_s: float) -> None:
        """Set the wheel speeds (mm/s, clamped to the config's limit)."""
        self._write(drive_direct_command(left_mm_s, right_mm_s, self.config.max_wheel_speed_mm_s))

    def drive(self, v_m_s: float, omega_rad_s: float) -> None:
        """Drive at a linear (m/s) and angular (rad/s, + = left) velocity."""
        half = 0.5 * omega_rad_s * self.config.wheel_base_m
        self.drive_direct(1000.0 * (v_m_s - half), 1000.0 * (v_m_s + half))

    def stop(self) -> None:
        """Stop both wheels."""
        self.drive_direct(0, 0)

    def pause_stream(self) -> None:
        """Pause the sensor stream (no RoombaTimeout while paused)."""
        self._write(bytes([Opcode.PAUSE_RESUME_STREAM, 0]))
        self._paused = True

    def resume_stream(self) -> None:
        self._write(bytes([Opcode.PAUSE_RESUME_STREAM, 1]))
        self._paused = False
        self._last_valid = self.clock()

    # -- sensors ------------------------------------------------------------------
    def _read_some(self) -> bytes:
        try:
            waiting = self.port.in_waiting
            return bytes(self.port.read(waiting if waiting else 1))
        except (serial.SerialException, OSError) as exc:
            raise RoombaDisconnected(f"{self.name}: read failed, port gone "
                                     f"(unplugged or emulator closed): {exc}") from exc

    def poll(self, timeout: float = 0.05) -> list[SensorFrame]:
        """Read for at most ``timeout`` s; return the new valid frames (maybe none).

        Each frame updates the odometry and the mode supervisor, which re-sends
        Safe/Full after the robot fell to Passive. Raises
        :class:`RoombaDisconnected` when the port is gone and
        :class:`RoombaTimeout` when no valid frame came for ``stale_timeout`` s
        while the stream is not paused.
        """
        deadline = self.clock() + timeout
        frames: list[SensorFrame] = []
        while True:
            frames += self.parser.feed(self._read_some())
            if frames or self.clock() >= deadline:
                break
        now = self.clock()
        for f in frames:
            self.odometry.update(f.left_counts, f.right_counts)
            if self.supervisor.observe(f, now):
                self._write(bytes([Opcode.SAFE if self.mode == "safe" else Opcode.FULL]))
            self.last_frame = f
        if frames:
            self._last_valid = now
        elif not self._paused and now - self._last_valid > self.stale_timeout:
            raise RoombaTimeout(f"{self.name}: no valid sensor frame for "
                                f"{now - self._last_valid:.2f} s (robot off, or wrong port/baud?)")
        return frames

    def frames(self, duration: float) -> Iterable[SensorFrame]:
        """Yield frames for ``duration`` seconds."""
        end = self.clock() + duration
        while (left := end - self.clock()) > 0:
            yield from self.poll(min(left, 0.05))

    @property
    def pose(self) -> Rigid2D:
        """Odometry pose in the frame where the driver started (or was reset)."""
        return self.odometry.pose

    def close(self) -> None:
        """Stop the wheels and the stream (best effort) and close the port."""
        if self._closed:
            return
        self._closed = True
        try:
            self._write(drive_direct_command(0, 0) + bytes([Opcode.PAUSE_RESUME_STREAM, 0]))
        except RoombaDisconnected:
            pass
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass

    def __enter__(self) -> Roomba:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

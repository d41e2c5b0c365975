"""Robot geometry: wheels, encoders, footprint and bump sensors (Roomba 560 defaults).

The numbers come from the iRobot Open Interface specification (Create 2 / Roomba
600 edition, the same drive train as the 500 series): 508.8 encoder counts per
wheel revolution, 72.0 mm wheel diameter, 235 mm wheel base; a Roomba 560 is a
disc of about 340 mm diameter. The bumper covers the front half of the disc and
has two switches (left, right); a hit straight ahead closes both.

A config is a frozen dataclass; ``RobotConfig.from_file(path)`` reads JSON or
YAML with the same field names, and unknown or malformed fields raise
:class:`RobotConfigError` naming the file and the field.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import yaml

from remmerg.errors import RemmergError
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import Camera

__all__ = ["RobotConfig", "RobotConfigError", "LIGHT_BUMPER_NAMES"]

#: Light-bumper sensors in the bit order of OI packet 45 (bit 0 first).
LIGHT_BUMPER_NAMES = ("left", "front_left", "center_left", "center_right", "front_right", "right")


class RobotConfigError(RemmergError, ValueError):
    """A robot configuration (file or values) is malformed."""


def _default_light_angles() -> tuple[float, ...]:
    # Bearings (degrees, + = left) of the six light-bumper emitters of a Roomba
    # 600 / Create 2, in packet-45 bit order.
    return (65.0, 38.0, 12.0, -12.0, -38.0, -65.0)


@dataclass(frozen=True)
class RobotConfig:
    """Geometry of a differential-drive Roomba.

    Attributes
    ----------
    wheel_base_m
        Distance between the wheel contact points (m).
    wheel_diameter_m
        Drive wheel diameter (m).
    counts_per_rev
        Encoder counts per wheel revolution.
    footprint_radius_m
        Radius of the robot's round footprint (m); the mapping marks it free.
    bumper_left_deg, bumper_right_deg
        Arcs (from, to) in degrees of bearing (0 = straight ahead, + = left)
        where a contact closes the left / right bump switch; they overlap in the
        middle, where both switches close.
    light_bumper_deg
        Bearings of the six light-bumper sensors, in packet-45 bit order.
    light_bumper_range_m
        How far beyond the footprint a light bumper sees an obstacle (m).
    max_wheel_speed_mm_s
        Drive Direct limit (the OI accepts -500 .. 500 mm/s).
    camera_height_m
        Height of the upward camera's optical centre above the floor (m).
    ceiling_height_m
        Height of the ceiling (the glyphs) above the floor (m); glyph fits use
        ``ceiling_height_m - camera_height_m``.
    camera_resolution_px
        (width, height) of the camera's frames, as calibrated.
    camera_focal_px, camera_center_px
        (fx, fy) and (cx, cy) of the camera matrix, in pixels (OpenCV).
    camera_distortion
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6[, ...]]]).
    camera_mount
        The camera's pose on the robot: x (m, forward), y (m, left), yaw (deg).
    camera_tilt_deg
        Calibrated tilt of the optical axis from vertical: roll, then pitch (deg).
    """

    wheel_base_m: float = 0.235
    wheel_diameter_m: float = 0.072
    counts_per_rev: float = 508.8
    footprint_radius_m: float = 0.17
    bumper_left_deg: tuple[float, float] = (-15.0, 90.0)
    bumper_right_deg: tuple[float, float] = (-90.0, 15.0)
    light_bumper_deg: tuple[float, ...] = field(default_factory=_default_light_angles)
    light_bumper_range_m: float = 0.05
    max_wheel_speed_mm_s: float = 500.0
    camera_height_m: float = 0.10
    # The camera defaults are remmerg.robot_side.glyphs.Camera's (a 640x480 webcam with a
    # mildly wide lens); calibrate yours (cv2.calibrateCamera) and set them.
    ceiling_height_m: float = 2.5
    camera_resolution_px: tuple[int, int] = (640, 480)
    camera_focal_px: tuple[float, float] = (500.0, 500.0)
    camera_center_px: tuple[float, float] = (319.5, 239.5)
    camera_distortion: tuple[float, ...] = (-0.12, 0.03, 0.0005, -0.0003, 0.0)
    camera_mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_tilt_deg: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("wheel_base_m", "wheel_diameter_m", "counts_per_rev", "footprint_radius_m",
                     "light_bumper_range_m", "max_wheel_speed_mm_s", "camera_height_m",
                     "ceiling_height_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise RobotConfigError(f"{name} must be a non-negative number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("wheel_base_m", "wheel_diameter_m", "counts_per_rev", "footprint_radius_m"):
            if getattr(self, name) <= 0:
                raise RobotConfigError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("bumper_left_deg", "bumper_right_deg"):
            object.__setattr__(self, name, _arc(name, getattr(self, name)))
        angles = _numbers("light_bumper_deg", self.light_bumper_deg)
        if len(angles) != len(LIGHT_BUMPER_NAMES):
            raise RobotConfigError(f"light_bumper_deg needs {len(LIGHT_BUMPER_NAMES)} bearings, "
                                   f"got {len(angles)}")
        object.__setattr__(self, "light_bumper_deg", angles)
        self._check_camera()

    def _check_camera(self) -> None:
        if not self.ceiling_height_m > self.camera_height_m:
            raise RobotConfigError(f"ceiling_height_m ({self.ceiling_height_m}) must exceed "
                                   f"camera_height_m ({self.camera_height_m})")
        res = _sized("camera_resolution_px", self.camera_resolution_px, (2,))
        if not all(v >= 1 and v == int(v) for v in res):
            raise RobotConfigError(f"camera_resolution_px must be two positive integers, "
                                   f"got {self.camera_resolution_px!r}")
        object.__setattr__(self, "camera_resolution_px", (int(res[0]), int(res[1])))
        focal = _sized("camera_focal_px", self.camera_focal_px, (2,))
        if not all(v > 0 for v in focal):
            raise RobotConfigError(f"camera_focal_px must be positive, got {self.camera_focal_px!r}")
        object.__setattr__(self, "camera_focal_px", focal)
        object.__setattr__(self, "camera_center_px",
                           _sized("camera_center_px", self.camera_center_px, (2,)))
        object.__setattr__(self, "camera_distortion",
                           _sized("camera_distortion", self.camera_distortion, (4, 5, 8, 12, 14)))
        object.__setattr__(self, "camera_mount", _sized("camera_mount", self.camera_mount, (3,)))
        tilt = _sized("camera_tilt_deg", self.camera_tilt_deg, (2,))
        if not all(abs(v) < 45.0 for v in tilt):
            raise RobotConfigError(f"camera_tilt_deg must be within +-45 deg of vertical, "
                                   f"got {self.camera_tilt_deg!r}")
        object.__setattr__(self, "camera_tilt_deg", tilt)

    # -- derived quantities ---------------------------------------------------
    @property
    def mm_per_count(self) -> float:
        """Wheel travel per encoder count (mm)."""
        return math.pi * self.wheel_diameter_m * 1000.0 / self.counts_per_rev

    @property
    def counts_per_mm(self) -> float:
        """Encoder counts per mm of wheel travel (about 2.25 for a Roomba)."""
        return 1.0 / self.mm_per_count

    def bump_switches(self, bearing_rad: float) -> tuple[bool, bool]:
        """Which switches (left, right) a contact at ``bearing_rad`` closes."""
        deg = math.degrees(math.atan2(math.sin(bearing_rad), math.cos(bearing_rad)))
        lo_l, hi_l = self.bumper_left_deg
        lo_r, hi_r = self.bumper_right_deg
        return (lo_l <= deg <= hi_l, lo_r <= deg <= hi_r)

    def contact_bearing(self, left: bool, right: bool) -> float | None:
        """Bearing (rad) of the contact point implied by the bump switches.

        Both switches: straight ahead; one: the middle of the part of its arc
        that the other switch does not cover. None when neither is closed.
        """
        if left and right:
            return 0.0
        if left:
            return math.radians(0.5 * (self.bumper_right_deg[1] + self.bumper_left_deg[1]))
        if right:
            return math.radians(0.5 * (self.bumper_left_deg[0] + self.bumper_right_deg[0]))
        return None

    def camera(self) -> Camera:
        """The upward camera model (:class:`remmerg.robot_side.glyphs.Camera`) of this config."""
        (w, h), (fx, fy), (cx, cy) = self.camera_resolution_px, self.camera_focal_px, \
            self.camera_center_px
        mx, my, myaw = self.camera_mount
        return Camera(int(w), int(h), fx, fy, cx, cy, tuple(self.camera_distortion),
                      Rigid2D(mx, my, math.radians(myaw)),
                      (math.radians(self.camera_tilt_deg[0]), math.radians(self.camera_tilt_deg[1])))

    @property
    def glyph_ceiling_height_m(self) -> float:
        """Height of the ceiling above the camera's optical centre (m), what glyph fits use."""
        return self.ceiling_height_m - self.camera_height_m

    # -- (de)serialisation ----------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/YAML-able values (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> RobotConfig:
        """Build from a mapping with a subset of the field names; others are defaults."""
        if not isinstance(values, Mapping):
            raise RobotConfigError(f"expected a mapping of robot parameters, got {type(values).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise RobotConfigError(f"unknown robot parameter(s) {', '.join(map(str, unknown))}; "
                                   f"known: {', '.join(sorted(known))}")
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        try:
            return replace(cls(), **kw)
        except TypeError as exc:  # e.g. a string where a tuple belongs
            raise RobotConfigError(str(exc)) from exc

    @classmethod
    def from_file(cls, path: str | Path) -> RobotConfig:
        """Read a JSON (``.json``) or YAML (anything else) robot config file."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise RobotConfigError(f"{p}: cannot read robot config: {exc.strerror}") from exc
        try:
            data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
        except (ValueError, yaml.YAMLError) as exc:
            raise RobotConfigError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'}: "
                                   f"{' '.join(str(exc).split())}") from exc
        try:
            return cls.from_dict(data if data is not None else {})
        except RobotConfigError as exc:
            raise RobotConfigError(f"{p}: {exc}") from exc


def _numbers(name: str, value: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise RobotConfigError(f"{name} must be a list of numbers, got {value!r}") from exc
    if not all(math.isfinite(v) for v in out):
        raise RobotConfigError(f"{name} must be finite numbers, got {value!r}")
    return out


def _sized(name: str, value: Any, sizes: tuple[int, ...]) -> tuple[float, ...]:
    out = _numbers(name, value)
    if len(out) not in sizes:
        want = " or ".join(map(str, sizes))
        raise RobotConfigError(f"{name} needs {want} numbers, got {len(out)}")
    return out


def _arc(name: str, value: Any) -> tuple[float, float]:
    arc = _numbers(name, value)
    if len(arc) != 2 or not (-180.0 <= arc[0] < arc[1] <= 180.0):
        raise RobotConfigError(f"{name} must be [from, to] degrees with -180 <= from < to <= 180, "
                               f"got {value!r}")
    return (arc[0], arc[1])

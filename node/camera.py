"""The robot's upward camera: frame sources, and glyph localization from its frames.

A frame source is opened from a spec string (:func:`open_camera`):

* ``"0"``, ``"1"``, ...: a camera device, read by a background thread that
  keeps only the newest frame (a slow consumer never sees stale frames);
* a video file: replayed at its own frame rate (or ``fps``) in wall-clock time;
* a directory of images: its image files in name order, replayed at ``fps``.

``latest()`` never waits for a frame: it returns the newest frame not returned
before, or None. Replayed frames are due at ``k / fps`` seconds after the first
``latest()`` call; a frame that fell due while nobody asked is skipped, as a
live camera would drop it.

:class:`GlyphLocalizer` turns frames plus the robot's odometry into the pose
the robot maps with: glyphs are detected and fitted (:mod:`remmerg.robot_side.glyphs`),
fused with odometry, and expressed in the robot's map frame (the odometry
frame), so the map never jumps; the first fix places that frame in the glyph
(world) frame (``map_to_world``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from remmerg.errors import MapFormatError, RemmergError
from remmerg.maps.transform import Rigid2D
from remmerg.robot_side.glyphs import (
    Camera,
    GlyphFix,
    GlyphMap,
    GlyphOdometryFuser,
    detect_glyphs,
    fit_glyph_pose,
)

__all__ = ["CameraSpecError", "FrameSource", "ImageDirectory", "VideoFile", "DeviceCamera",
           "open_camera", "load_glyph_map", "GlyphLocalizer", "make_localizer", "IMAGE_SUFFIXES"]

log = logging.getLogger("remmerg.camera")

#: File name suffixes an image directory's frames may have (what cv2.imread reads).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".tif", ".tiff",
                  ".webp")
Frame = NDArray[np.uint8]


class CameraSpecError(RemmergError, ValueError):
    """A camera spec or its frames cannot be used: one line, exit status 2."""


def _capture(target: int | str) -> Any:
    """``cv2.VideoCapture(target)`` without OpenCV's own warnings on stderr: a
    failure is reported by the caller, in one line."""
    logging_ = cv2.utils.logging
    level = logging_.getLogLevel()
    logging_.setLogLevel(logging_.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(target)
    finally:
        logging_.setLogLevel(level)


class FrameSource(ABC):
    """Frames from a camera, a video file or an image directory."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.frames_read = 0
        self.unreadable = 0
        #: monotonic time (s) at which the frame ``latest()`` returned last was taken
        self.stamp: float | None = None

    @abstractmethod
    def latest(self) -> Frame | None:
        """The newest frame not returned before, or None; never waits for one."""

    @property
    def finished(self) -> bool:
        """True when no frame will come any more (a replay that ended, a dead device)."""
        return False

    def close(self) -> None:  # noqa: B027 - sources holding nothing need no cleanup
        """Release the device or file."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Paced(FrameSource):
    """Recorded frames replayed in wall-clock time: frame k is due at k / fps s."""

    def __init__(self, name: str, fps: float, clock: Callable[[], float]) -> None:
        super().__init__(name)
        if not (math.isfinite(fps) and fps > 0):
            raise CameraSpecError(f"camera {name}: frame rate must be positive, got {fps}")
        self.fps, self.clock = float(fps), clock
        self._t0: float | None = None
        self._next = 0      # index of the next frame not yet returned or skipped
        self._ended = False
        #: number of frames, when known: past the end, the last one is still delivered
        self.count: int | None = None

    def latest(self) -> Frame | None:
        if self._ended:
            return None
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        due = int((now - self._t0) * self.fps + 1e-9)
        if self.count is not None:
            if self._next >= self.count:
                self._end()
                return None
            due = min(due, self.count - 1)
        if due < self._next:
            return None
        more, frame = self._read(due)
        if not more:
            self._end()
            return None
        self._next = due + 1
        if frame is None:   # an unreadable frame is a dropped one, as a camera drops them
            return None
        self.frames_read += 1
        self.stamp = self._t0 + due / self.fps
        return frame

    def _end(self) -> None:
        self._ended = True
        log.debug("camera %s: replay ended after %d frames", self.name, self.frames_read)

    @abstractmethod
    def _read(self, index: int) -> tuple[bool, Frame | None]:
        """(True, frame ``index``), (True, None) when it cannot be read, (False, None)
        past the end; ``index`` is larger than every index asked before."""

    @property
    def finished(self) -> bool:
        return self._ended


class ImageDirectory(_Paced):
    """The image files of a directory in name order, replayed at ``fps``."""

    def __init__(self, path: Path, *, fps: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(str(path), fps, clock)
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise CameraSpecError(f"camera {path}: directory holds no image files "
                                  f"({', '.join(IMAGE_SUFFIXES)})")
        self.count = len(self.files)

    def _read(self, index: int) -> tuple[bool, Frame | None]:
        if index >= len(self.files):
            return False, None
        img = cv2.imread(str(self.files[index]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            self.unreadable += 1  # a broken file is counted and skipped, not fatal
            log.warning("camera %s: cannot read image %s, skipped", self.name, self.files[index].name)
            return True, None
        return True, np.asarray(img, np.uint8)


class VideoFile(_Paced):
    """A video file replayed at its own frame rate (or ``fps`` when given)."""

    def __init__(self, path: Path, *, fps: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        cap = _capture(str(path))
        if not cap.isOpened():
            cap.release()
            raise CameraSpecError(f"camera {path}: not a video OpenCV can read")
        own = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        super().__init__(str(path), fps or (own if math.isfinite(own) and own > 0 else 10.0), clock)
        self.cap = cap
        self._pos = 0   # index of the frame the next grab() returns

    def _read(self, index: int) -> tuple[bool, Frame | None]:
        while self._pos < index:    # frames that fell due unasked: decode-free skip
            if not self.cap.grab():
                return False, None
            self._pos += 1
        ok, frame = self.cap.read()
        self._pos += 1
        return (True, np.asarray(frame, np.uint8)) if ok and frame is not None else (False, None)

    def close(self) -> None:
        self.cap.release()


class DeviceCamera(FrameSource):
    """A camera device; a thread keeps reading so ``latest()`` is always the newest frame."""

    #: consecutive failed reads (about 50 ms apart) after which the device counts as gone
    MAX_FAILURES = 40

    def __init__(self, index: int, *, capture: Any = None) -> None:
        super().__init__(f"device {index}")
        self.cap = capture if capture is not None else _capture(index)
        if not self.cap.isOpened():
            self.cap.release()
            raise CameraSpecError(f"camera {index}: cannot open camera device {index}")
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._seq = self._taken = 0
        self._stamp: float | None = None
        self._stop = threading.Event()
        self._dead = False
        self._thread = threading.Thread(target=self._run, name=f"camera-{index}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            ok, frame = self.cap.read()
            if not ok or frame is None:
                failures += 1
                if failures >= self.MAX_FAILURES:
                    log.error("camera %s: no frame for %d reads, giving up", self.name, failures)
                    self._dead = True
                    return
                self._stop.wait(0.05)
                continue
            failures = 0
            with self._lock:
                # stamped when the driver handed it over: its own latency is not known
                self._frame, self._seq = np.asarray(frame, np.uint8), self._seq + 1
                self._stamp = time.monotonic()

    def latest(self) -> Frame | None:
        with self._lock:
            if self._seq == self._taken or self._frame is None:
                return None
            self._taken = self._seq
            frame, self.stamp = self._frame, self._stamp
        self.frames_read += 1
        return frame

    @property
    def finished(self) -> bool:
        return self._dead

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.cap.release()


def open_camera(spec: str, *, fps: float | None = None,
                clock: Callable[[], float] = time.monotonic) -> FrameSource:
    """Open a device index (``"0"``), a video file or a directory of images.

    ``fps`` sets the replay rate of a directory (default 10) or a video (default:
    the file's own). Raises :class:`CameraSpecError` (one line) for a bad spec.
    """
    spec = str(spec).strip()
    if not spec:
        raise CameraSpecError("camera: empty spec (a device index, a video file or an image directory)")
    if spec.isdigit():
        return DeviceCamera(int(spec))
    path = Path(spec)
    if path.is_dir():
        return ImageDirectory(path, fps=10.0 if fps is None else fps, clock=clock)
    if path.is_file():
        return VideoFile(path, fps=fps, clock=clock)
    raise CameraSpecError(f"camera {spec}: no such device index, video file or image directory")


def load_glyph_map(path: str | Path) -> GlyphMap:
    """Read a glyph map file (YAML or JSON, as :meth:`GlyphMap.from_dict` takes it)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))   # JSON is YAML too
    except OSError as exc:
        raise MapFormatError(f"cannot read glyph map: {exc.strerror}", p) from exc
    except yaml.YAMLError as exc:
        raise MapFormatError(f"not valid YAML/JSON: {' '.join(str(exc).split())}", p) from exc
    if not isinstance(data, dict):
        raise MapFormatError("a glyph map is a mapping with a 'glyphs' list", p)
    try:
        glyphs = GlyphMap.from_dict(data)
    except ValueError as exc:
        raise MapFormatError(str(exc), p) from exc
    if not len(glyphs):
        raise MapFormatError("glyph map holds no glyphs", p)
    return glyphs


class GlyphLocalizer:
    """The robot's pose from glyph fixes fused with odometry, in the robot's map frame.

    The map frame is the odometry frame; the first fix places it in the glyph
    frame (``map_to_world``). A fix the fuser refuses (too far from odometry)
    is believed anyway once ``RELOCALIZE_AFTER`` refused fixes in a row agree
    with each other (the robot was carried, or odometry slipped), and
    :meth:`relocalize` makes the next fix believed at once (a wheel drop).

    Parameters
    ----------
    frames
        The upward camera.
    glyph_map, camera, ceiling_height
        What :func:`remmerg.robot_side.glyphs.fit_glyph_pose` needs; ``ceiling_height`` is
        above the camera's optical centre (m).
    fuser
        The glyph/odometry fuser (default: :class:`GlyphOdometryFuser` defaults).
    clock
        The clock of the frames' stamps (default: the frame source's, else
        ``time.monotonic``). A fix is taken where the robot was when its frame
        was taken, and carried to now by the odometry since then.
    """

    #: refused fixes in a row, each agreeing with the one before, that are then believed
    RELOCALIZE_AFTER = 5
    #: how close (m) a refused fix comes to the previous one, carried by odometry, to agree
    AGREE_M = 0.1

    def __init__(self, frames: FrameSource, glyph_map: GlyphMap, camera: Camera,
                 ceiling_height: float, *, fuser: GlyphOdometryFuser | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        if not ceiling_height > 0:
            raise CameraSpecError(f"ceiling height above the camera must be positive, got {ceiling_height}")
        self.frames, self.glyph_map, self.camera = frames, glyph_map, camera
        self.ceiling_height = float(ceiling_height)
        self.fuser = fuser or GlyphOdometryFuser()
        #: the map frame's pose in the glyph frame, set by the first fix
        self.map_to_world: Rigid2D | None = None
        self.last_fix: GlyphFix | None = None
        self.frames_seen = self.no_glyph = 0
        own: Callable[[], float] = getattr(frames, "clock", time.monotonic)
        self.clock = clock or own
        self._odom = Rigid2D.identity()
        self._history: deque[tuple[float, Rigid2D]] = deque(maxlen=256)   # (time, odometry)
        self.relocalized = 0
        self._run = 0                                              # refused fixes that agree
        self._last_refused: tuple[Rigid2D, Rigid2D] | None = None  # (fix, odometry then)
        self._ended_logged = False

    def update(self, odometry: Rigid2D) -> Rigid2D:
        """Feed the odometry pose and the newest frame; the pose to map with."""
        delta = self._odom.inverse() @ odometry
        self._odom = odometry
        self._history.append((self.clock(), odometry))
        fix = self._fix()
        if fix is not None and self.frames.stamp is not None:
            fix = fix @ (self._odometry_at(self.frames.stamp).inverse() @ odometry)
        refused = self.fuser.refused
        world = self.fuser.update(delta, fix)
        if fix is not None and self.fuser.refused > refused:
            world = self._on_refused(fix, odometry, world)
        elif fix is not None:
            self._run, self._last_refused = 0, None
        return self._in_map_frame(world, odometry)

    def relocalize(self) -> None:
        """Take the next fix as it is, however far it is: the robot was lifted or carried.

        The map frame keeps its place in the glyph frame, so the robot's pose in
        the map jumps to where the glyphs say it is.
        """
        self.fuser.localized = False

    def _on_refused(self, fix: Rigid2D, odometry: Rigid2D, world: Rigid2D) -> Rigid2D:
        """Count a refused fix; believe a run of refused fixes that agree with each other."""
        n = self.fuser.refused
        if n <= 5 or n % 100 == 0:
            log.warning("glyph fix #%d refused: %.2f m from the odometry prediction", n,
                        self.fuser.pose.distance(fix)[0])
        last = self._last_refused
        agrees = last is not None and \
            (last[0] @ (last[1].inverse() @ odometry)).distance(fix)[0] <= self.AGREE_M
        self._run = self._run + 1 if agrees else 1
        self._last_refused = (fix, odometry)
        if self._run < self.RELOCALIZE_AFTER:
            return world
        log.warning("%d glyph fixes in a row agree with each other, not with odometry: taking "
                    "them (was the robot moved by hand?)", self._run)
        self.relocalized += 1
        self._run, self._last_refused = 0, None
        self.relocalize()
        return self.fuser.update(Rigid2D.identity(), fix)

    def _in_map_frame(self, world: Rigid2D, odometry: Rigid2D) -> Rigid2D:
        if self.map_to_world is None:
            if not self.fuser.localized:
                return odometry
            self.map_to_world = world @ odometry.inverse()
            m = self.map_to_world
            log.info("first glyph fix: glyphs %s, map frame at (%.3f, %.3f, %.1f deg) in the glyph frame",
                     list(self.last_fix.ids) if self.last_fix else [], m.x, m.y, math.degrees(m.yaw))
        return self.map_to_world.inverse() @ world

    def _odometry_at(self, t: float) -> Rigid2D:
        """The odometry pose at time ``t``, interpolated in the recent history."""
        hist = self._history
        if t >= hist[-1][0]:
            return hist[-1][1]
        if t <= hist[0][0]:
            return hist[0][1]
        k = next(i for i in range(len(hist) - 1, 0, -1) if hist[i - 1][0] <= t)
        (t0, a), (t1, b) = hist[k - 1], hist[k]
        f = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        d = a.inverse() @ b   # small: one tick of motion, so linear interpolation is enough
        return a @ Rigid2D(f * d.x, f * d.y, f * d.yaw)

    def _fix(self) -> Rigid2D | None:
        frame = self.frames.latest()
        if frame is None:
            if self.frames.finished and not self._ended_logged:
                self._ended_logged = True
                log.warning("camera %s has no more frames: odometry only from now on", self.frames.name)
            return None
        if frame.shape[:2] != (self.camera.height, self.camera.width):
            raise CameraSpecError(
                f"camera {self.frames.name}: frames are {frame.shape[1]}x{frame.shape[0]} but the "
                f"robot config's camera_resolution_px is {self.camera.width}x{self.camera.height}")
        self.frames_seen += 1
        fix = fit_glyph_pose(detect_glyphs(frame, dictionary=self.glyph_map.dictionary),
                             self.glyph_map, self.camera, self.ceiling_height)
        if fix is None:
            self.no_glyph += 1
            return None
        self.last_fix = fix
        return fix.pose

    def stats(self) -> dict[str, Any]:
        """Counters for the node's status file."""
        f, last, m = self.fuser, self.last_fix, self.map_to_world
        return {"camera": self.frames.name, "frames": self.frames_seen, "fixes": f.fixes,
                "refused": f.refused, "relocalized": self.relocalized, "no_glyph": self.no_glyph, "unreadable": self.frames.unreadable,
                "localized": m is not None, "pose_source": f.source,
                "camera_finished": self.frames.finished,
                "last_fix": None if last is None else {"ids": list(last.ids), "rms_m": last.rms},
                "map_to_world": None if m is None else m.as_dict()}

    def close(self) -> None:
        """Close the camera."""
        self.frames.close()


def make_localizer(spec: str, glyphs: str | Path, config: Any = None, *, fps: float | None = None,
                   ceiling_height_m: float | None = None) -> GlyphLocalizer:
    """A localizer from the command line's pieces: camera spec, glyph map file, robot config.

    ``ceiling_height_m`` (above the floor) overrides the config's; the glyph map
    is read before the camera is opened, so a bad map costs no device time.
    """
    from .robot_config import RobotConfig, RobotConfigError

    cfg = config if config is not None else RobotConfig()
    if ceiling_height_m is not None:
        if not (math.isfinite(ceiling_height_m) and ceiling_height_m > cfg.camera_height_m):
            raise RobotConfigError(f"ceiling height {ceiling_height_m} m must exceed the camera "
                                   f"height {cfg.camera_height_m} m above the floor")
        height = ceiling_height_m - cfg.camera_height_m
    else:
        height = cfg.glyph_ceiling_height_m
    glyph_map = load_glyph_map(glyphs)
    return GlyphLocalizer(open_camera(spec, fps=fps), glyph_map, cfg.camera(), height)

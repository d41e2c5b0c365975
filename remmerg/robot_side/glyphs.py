"""Glyph localization (thesis 4.1.1): ArUco markers on the ceiling, an upward camera.

Frames and conventions
----------------------
* World: the map frame, metres; a robot pose ``Rigid2D`` maps robot-frame points
  to world points (``p_world = R(yaw) p_robot + t``).
* Robot: x forward, y left. The camera's pose in the robot frame is
  ``Camera.mount`` (identity: centred, image u axis along the robot's x).
* Camera: looks straight up; its x axis is the mount's x, its y axis the
  mount's y, its z axis points up at the ceiling (a right-handed frame with z
  along the optical axis, so the markers it sees are not mirrored). A ceiling
  point at camera-frame (X, Y, h) projects to the normalised coordinates
  (X / h, Y / h), then through the distortion and ``K`` to a pixel. Pixel
  centres are at integer coordinates (OpenCV).
* Glyph: a square ArUco marker of side ``size`` (the black square) centred at
  (x, y) on the ceiling, rotated by ``yaw``: the marker image's columns run
  along R(yaw) (1, 0) and its rows along R(yaw) (0, 1), seen from below.
  Its corners, in ArUco order (top-left, top-right, bottom-right, bottom-left
  of the marker image), are at local (-s/2, -s/2), (s/2, -s/2), (s/2, s/2),
  (-s/2, s/2).

Pose estimation is planar (3 DOF): the detected corners are undistorted,
scaled by the ceiling height (above the camera) into metric robot-frame
points, and a 2-D rigid least-squares fit (Kabsch without scale) maps them onto
the glyph map's corners. 6-DOF ``solvePnP`` is avoided on purpose: looking
straight up at a plane, tilt and translation are nearly ambiguous.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..maps.transform import Rigid2D, wrap_angle

__all__ = [
    "DEFAULT_DICTIONARY",
    "Glyph",
    "GlyphMap",
    "Camera",
    "GlyphDetection",
    "GlyphFix",
    "render_ceiling_view",
    "detect_glyphs",
    "fit_glyph_pose",
    "estimate_pose",
    "GlyphOdometryFuser",
]

DEFAULT_DICTIONARY = "DICT_4X4_50"


# -- the glyph map ---------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Glyph:
    """One marker on the ceiling: id, centre (m), yaw (rad) and side length (m)."""

    id: int
    x: float
    y: float
    yaw: float = 0.0
    size: float = 0.2

    def pose(self) -> Rigid2D:
        return Rigid2D(self.x, self.y, self.yaw)

    def corners(self) -> NDArray[np.float64]:
        """World (x, y) of the four corners in ArUco order, shape (4, 2)."""
        h = 0.5 * self.size
        local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        return self.pose().apply(local)


@dataclass(frozen=True)
class GlyphMap:
    """Marker id -> :class:`Glyph`, plus the ArUco dictionary they come from."""

    glyphs: Mapping[int, Glyph]
    dictionary: str = DEFAULT_DICTIONARY

    def __post_init__(self) -> None:
        for k, g in self.glyphs.items():
            if k != g.id:
                raise ValueError(f"glyph map key {k} holds glyph id {g.id}")
            if not g.size > 0:
                raise ValueError(f"glyph {g.id}: size must be positive, got {g.size}")
        _dictionary(self.dictionary)   # validates the name

    def __len__(self) -> int:
        return len(self.glyphs)

    def __contains__(self, marker_id: object) -> bool:
        return marker_id in self.glyphs

    def __getitem__(self, marker_id: int) -> Glyph:
        return self.glyphs[marker_id]

    @classmethod
    def grid(cls, origin: tuple[float, float], shape: tuple[int, int], spacing: float, *,
             size: float = 0.2, yaw_step: float = math.pi / 7, first_id: int = 0,
             dictionary: str = DEFAULT_DICTIONARY) -> GlyphMap:
        """Glyphs on a rows x cols grid from ``origin``; yaws vary so no two look alike."""
        rows, cols = shape
        out: dict[int, Glyph] = {}
        for k in range(rows * cols):
            r, c = divmod(k, cols)
            gid = first_id + k
            out[gid] = Glyph(gid, origin[0] + c * spacing, origin[1] + r * spacing,
                             wrap_angle(k * yaw_step), size)
        return cls(out, dictionary)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GlyphMap:
        """From ``{"dictionary": name, "glyphs": [{"id", "x", "y", "yaw", "size"}, ...]}``."""
        try:
            glyphs = {int(g["id"]): Glyph(int(g["id"]), float(g["x"]), float(g["y"]),
                                          float(g.get("yaw", 0.0)), float(g.get("size", 0.2)))
                      for g in d["glyphs"]}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed glyph map: {exc!r}") from exc
        return cls(glyphs, str(d.get("dictionary", DEFAULT_DICTIONARY)))

    def to_dict(self) -> dict[str, Any]:
        return {"dictionary": self.dictionary,
                "glyphs": [{"id": g.id, "x": g.x, "y": g.y, "yaw": g.yaw, "size": g.size}
                           for g in self.glyphs.values()]}


# -- the camera ------------------------------------------------------------------------

@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3), mounted upward."""

    width: int = 640
    height: int = 480
    fx: float = 500.0
    fy: float = 500.0
    cx: float = 319.5
    cy: float = 239.5
    dist: tuple[float, ...] = (-0.12, 0.03, 0.0005, -0.0003, 0.0)
    mount: Rigid2D = field(default_factory=Rigid2D.identity)
    #: Known (calibrated) tilt of the optical axis from vertical: rotations (rad)
    #: about the camera's x axis, then its y axis. The fit corrects for it.
    tilt: tuple[float, float] = (0.0, 0.0)

    def matrix(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def level(self, xn: NDArray[Any], yn: NDArray[Any], extra_tilt: tuple[float, float] = (0.0, 0.0)
              ) -> tuple[NDArray[Any], NDArray[Any]]:
        """Normalised camera rays -> rays of a level (vertical-axis) camera, (X/Z, Y/Z)."""
        roll, pitch = self.tilt[0] + extra_tilt[0], self.tilt[1] + extra_tilt[1]
        if roll == 0.0 and pitch == 0.0:
            return xn, yn
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        rot = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]) @ \
            np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        x = rot[0, 0] * xn + rot[0, 1] * yn + rot[0, 2]
        y = rot[1, 0] * xn + rot[1, 1] * yn + rot[1, 2]
        z = rot[2, 0] * xn + rot[2, 1] * yn + rot[2, 2]
        return x / z, y / z

    def dist_coeffs(self) -> NDArray[np.float64]:
        return np.asarray(self.dist, np.float64)

    def undistort(self, pixels: NDArray[np.float64]) -> NDArray[np.float64]:
        """Pixels (N, 2) -> normalised undistorted coordinates (N, 2)."""
        pts = np.ascontiguousarray(pixels, np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        out = cv2.undistortPoints(pts, self.matrix(), self.dist_coeffs(), criteria=crit)
        return np.asarray(out, np.float64).reshape(-1, 2)


@lru_cache(maxsize=4)
def _ray_grid(camera: Camera, supersample: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Normalised coordinates seen by every (supersampled) pixel of ``camera``."""
    ss = supersample
    u = (np.arange(camera.width * ss) + 0.5) / ss - 0.5
    v = (np.arange(camera.height * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(u, v)
    n = camera.undistort(np.stack([uu.ravel(), vv.ravel()], axis=1))
    shape = (camera.height * ss, camera.width * ss)
    return n[:, 0].reshape(shape).astype(np.float32), n[:, 1].reshape(shape).astype(np.float32)


@lru_cache(maxsize=8)
def _dictionary(name: str) -> Any:
    code = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(code, int):
        raise ValueError(f"unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(code)


@lru_cache(maxsize=256)
def _marker_sheet(name: str, marker_id: int, cell_px: int) -> NDArray[np.uint8]:
    """The printed sheet: the marker plus a white margin one cell wide."""
    d = _dictionary(name)
    bits = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, marker_id, bits * cell_px)
    sheet = cv2.copyMakeBorder(img, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255)
    return np.asarray(sheet, np.uint8)


# -- rendering -------------------------------------------------------------------------

def render_ceiling_view(pose: Rigid2D, glyph_map: GlyphMap, camera: Camera, ceiling_height: float,
                        *, supersample: int = 2, background: int = 200, noise_sigma: float = 0.0,
                        rng: np.random.Generator | int | None = None,
                        tilt: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.uint8]:
    """The upward camera's grey image from the true robot ``pose``.

    Every (supersampled) pixel's ray is traced to the ceiling ``ceiling_height``
    metres above the camera and the marker sheets there are sampled; the image
    is then averaged down (anti-aliasing) and optional Gaussian noise added.
    ``tilt`` adds an unknown tilt (roll, pitch; rad) on top of ``camera.tilt``,
    e.g. the robot rocking, to measure how the fit suffers from it.
    """
    if not ceiling_height > 0:
        raise ValueError(f"ceiling_height must be positive, got {ceiling_height}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    xn, yn = camera.level(*_ray_grid(camera, supersample), extra_tilt=tilt)
    xn, yn = xn.astype(np.float32, copy=False), yn.astype(np.float32, copy=False)
    canvas = np.full(xn.shape, float(background), np.float32)
    cam = pose.compose(camera.mount)
    reach = ceiling_height * float(np.hypot(np.abs(xn).max(), np.abs(yn).max()))
    for g in glyph_map.glyphs.values():
        if math.hypot(g.x - cam.x, g.y - cam.y) > reach + g.size:
            continue
        _paint_glyph(canvas, xn, yn, cam, g, glyph_map.dictionary, ceiling_height)
    img = canvas if supersample == 1 else cv2.resize(
        canvas, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    if noise_sigma > 0:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        img = img + gen.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _paint_glyph(canvas: NDArray[np.float32], xn: NDArray[np.float32], yn: NDArray[np.float32],
                 cam: Rigid2D, g: Glyph, dictionary: str, h: float) -> None:
    cell_px = 16
    sheet = _marker_sheet(dictionary, g.id, cell_px).astype(np.float32)
    bits = _dictionary(dictionary).markerSize + 2
    # camera-frame ceiling point (h xn, h yn) -> glyph-local (a, b) -> sheet pixel
    rel = g.pose().inverse().compose(cam)
    roi = _glyph_roi(xn, yn, cam, g, h, margin=(bits + 2) / bits)
    if roi is None:
        return
    xs, ys = xn[roi], yn[roi]
    c, s = math.cos(rel.yaw), math.sin(rel.yaw)
    k = bits * cell_px / g.size                     # sheet pixels per metre
    off = cell_px + 0.5 * bits * cell_px - 0.5      # sheet pixel of the glyph centre
    mx = (k * h * c) * xs - (k * h * s) * ys + np.float32(k * rel.x + off)
    my = (k * h * s) * xs + (k * h * c) * ys + np.float32(k * rel.y + off)
    view = canvas[roi]
    cv2.remap(sheet, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
              dst=view, borderMode=cv2.BORDER_TRANSPARENT)


def _glyph_roi(xn: NDArray[np.float32], yn: NDArray[np.float32], cam: Rigid2D, g: Glyph, h: float,
               margin: float) -> tuple[slice, slice] | None:
    """Rows/cols of the (supersampled) image where the glyph's sheet can appear.

    The sheet's corners are taken to normalised coordinates, and the pixels whose
    rays fall in that box (normalised coordinates are monotonic along image rows
    and columns for any sane lens) bound the glyph.
    """
    half = 0.5 * g.size * margin
    corners = g.pose().apply(np.array([[-half, -half], [half, -half], [half, half], [-half, half]]))
    local = cam.inverse().apply(corners) / h
    lo, hi = local.min(axis=0), local.max(axis=0)
    cols = np.flatnonzero((xn.max(axis=0) >= lo[0]) & (xn.min(axis=0) <= hi[0]))
    rows = np.flatnonzero((yn.max(axis=1) >= lo[1]) & (yn.min(axis=1) <= hi[1]))
    if cols.size == 0 or rows.size == 0:
        return None
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


# -- detection and pose -----------------------------------------------------------------

@dataclass(frozen=True)
class GlyphDetection:
    """A detected marker: its id and the four corner pixels (ArUco order)."""

    id: int
    corners: NDArray[np.float64]


@lru_cache(maxsize=8)
def _detector(name: str) -> Any:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(_dictionary(name), params)


def detect_glyphs(image: NDArray[np.uint8], *, dictionary: str = DEFAULT_DICTIONARY
                  ) -> list[GlyphDetection]:
    """Detect ArUco markers in a grey (or BGR) image, corners refined to sub-pixel."""
    img = np.asarray(image)
    if img.ndim == 3 and img.dtype == np.uint8:
        img = np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"expected a uint8 grey or BGR image, got {img.dtype} {img.shape}")
    corners, ids, _ = _detector(dictionary).detectMarkers(img)
    if ids is None:
        return []
    return [GlyphDetection(int(i), np.asarray(c, np.float64).reshape(4, 2))
            for i, c in zip(ids.ravel(), corners, strict=True)]


@dataclass(frozen=True)
class GlyphFix:
    """A glyph pose fit: the robot pose, the RMS corner residual (m), the glyphs used."""

    pose: Rigid2D
    rms: float
    ids: tuple[int, ...]


def _rigid_fit(src: NDArray[np.float64], dst: NDArray[np.float64]) -> Rigid2D:
    """Least-squares rigid transform T with T(src) ~ dst (2-D Kabsch, no scale)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    h = a.T @ b
    yaw = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(yaw), math.sin(yaw)
    t = md - np.array([[c, -s], [s, c]]) @ ms
    return Rigid2D(float(t[0]), float(t[1]), yaw)


def fit_glyph_pose(detections: Iterable[GlyphDetection], glyph_map: GlyphMap, camera: Camera,
                   ceiling_height: float, *, max_residual: float = 0.03) -> GlyphFix | None:
    """Planar fit of the robot pose to the detected glyphs; None without a known glyph.

    Ids not in the map and ids seen twice are ignored. While the worst glyph's
    RMS residual exceeds ``max_residual`` (m) and more than one glyph is left,
    that glyph is dropped (a moved or misread marker) and the fit repeated.
    """
    dets = list(detections)
    counts: dict[int, int] = {}
    for d in dets:
        counts[d.id] = counts.get(d.id, 0) + 1
    use = [d for d in dets if d.id in glyph_map and counts[d.id] == 1]
    if not use:
        return None
    pix = np.concatenate([d.corners for d in use])
    rays = camera.undistort(pix)
    lx, ly = camera.level(rays[:, 0], rays[:, 1])
    robot_pts = camera.mount.apply(ceiling_height * np.stack([lx, ly], axis=1))
    world_pts = np.concatenate([glyph_map[d.id].corners() for d in use])
    keep = list(range(len(use)))
    while True:
        idx = np.concatenate([np.arange(4 * k, 4 * k + 4) for k in keep])
        pose = _rigid_fit(robot_pts[idx], world_pts[idx])
        err = np.linalg.norm(pose.apply(robot_pts[idx]) - world_pts[idx], axis=1).reshape(-1, 4)
        per = np.sqrt((err ** 2).mean(axis=1))
        worst = int(np.argmax(per))
        if per[worst] <= max_residual or len(keep) == 1:
            break
        keep.pop(worst)
    rms = float(np.sqrt((err ** 2).mean()))
    return GlyphFix(pose, rms, tuple(use[k].id for k in keep))


def estimate_pose(detections: Sequence[GlyphDetection], glyph_map: GlyphMap, camera: Camera,
                  ceiling_height: float) -> Rigid2D | None:
    """The robot's world pose from detected glyphs, or None when no known glyph is seen."""
    fix = fit_glyph_pose(detections, glyph_map, camera, ceiling_height)
    return None if fix is None else fix.pose


# -- fusion with odometry ------------------------------------------------------------

class GlyphOdometryFuser:
    """World pose from glyph fixes, with odometry filling the gaps between them.

    ``update(delta, fix)``: ``delta`` is the odometry motion since the last call
    (robot frame); ``fix`` a glyph pose or None. A fix pulls the pose by ``gain``
    (1 = take it as is). A fix farther than ``max_jump`` + ``drift`` x (distance
    since the last fix) from the prediction is refused as a misdetection, unless
    the fuser is not localized yet.
    """

    def __init__(self, pose: Rigid2D | None = None, *, gain: float = 1.0, max_jump: float = 0.3,
                 drift: float = 0.1) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain must be in (0, 1], got {gain}")
        self.pose = pose or Rigid2D.identity()
        self.localized = pose is not None
        self.gain, self.max_jump, self.drift = gain, max_jump, drift
        self.since_fix_m = 0.0
        self.fixes = self.refused = 0
        self.source = "glyph" if self.localized else "none"

    def update(self, delta: Rigid2D, fix: Rigid2D | None = None) -> Rigid2D:
        """Apply the odometry motion, then the glyph fix if any; return the pose."""
        self.pose = self.pose.compose(delta)
        self.since_fix_m += math.hypot(delta.x, delta.y)
        if fix is None:
            if self.localized:
                self.source = "odometry"
            return self.pose
        jump = math.hypot(fix.x - self.pose.x, fix.y - self.pose.y)
        if self.localized and jump > self.max_jump + self.drift * self.since_fix_m:
            self.refused += 1
            self.source = "odometry"
            return self.pose
        g = 1.0 if not self.localized else self.gain
        p = self.pose
        self.pose = Rigid2D(p.x + g * (fix.x - p.x), p.y + g * (fix.y - p.y),
                            p.yaw + g * wrap_angle(fix.yaw - p.yaw))
        self.localized, self.source = True, "glyph"
        self.since_fix_m = 0.0
        self.fixes += 1
        return self.pose

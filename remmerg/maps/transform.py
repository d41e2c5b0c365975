"""Rigid 2-D transforms (x, y, yaw): the poses and hypotheses of remmerg.

``Rigid2D(x, y, yaw)`` maps points of a frame B into a frame A as
``p_A = R(yaw) p_B + (x, y)`` (metres, radians), the convention of DESIGN.md and
of every transform on the command line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Rigid2D", "wrap_angle"]


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True, slots=True)
class Rigid2D:
    """A rigid transform of the plane, ``p_A = R(yaw) p_B + (x, y)``.

    Instances are immutable; ``yaw`` is kept wrapped to [-pi, pi).
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x", "y", "yaw"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"Rigid2D.{name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "yaw", wrap_angle(self.yaw))

    # -- construction -------------------------------------------------------
    @classmethod
    def identity(cls) -> Rigid2D:
        """The identity transform."""
        return cls(0.0, 0.0, 0.0)

    @classmethod
    def from_matrix(cls, m: ArrayLike) -> Rigid2D:
        """Build from a 3x3 (or 2x3) homogeneous matrix with a rotation block."""
        a = np.asarray(m, dtype=np.float64)
        if a.shape not in ((3, 3), (2, 3)):
            raise ValueError(f"expected a 3x3 or 2x3 matrix, got shape {a.shape}")
        return cls(float(a[0, 2]), float(a[1, 2]), math.atan2(a[1, 0], a[0, 0]))

    # -- algebra ------------------------------------------------------------
    def matrix(self) -> NDArray[np.float64]:
        """The 3x3 homogeneous matrix."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    def compose(self, other: Rigid2D) -> Rigid2D:
        """``self ∘ other``: apply ``other`` first, then ``self``.

        If ``other`` maps C into B and ``self`` maps B into A, the result maps C into A.
        """
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Rigid2D(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            self.yaw + other.yaw,
        )

    __matmul__ = compose

    def inverse(self) -> Rigid2D:
        """The transform mapping A back into B."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Rigid2D(-(c * self.x + s * self.y), s * self.x - c * self.y, -self.yaw)

    def apply(self, points: ArrayLike) -> NDArray[np.float64]:
        """Map an (N, 2) array (or one (2,) point) of B-frame points into A."""
        p = np.asarray(points, dtype=np.float64)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        r = np.array([[c, -s], [s, c]])
        return p @ r.T + np.array([self.x, self.y])

    # -- comparison ---------------------------------------------------------
    def distance(self, other: Rigid2D) -> tuple[float, float]:
        """(translation distance in metres, absolute yaw difference in radians)."""
        return (
            math.hypot(self.x - other.x, self.y - other.y),
            abs(wrap_angle(self.yaw - other.yaw)),
        )

    def close_to(self, other: Rigid2D, *, dist: float, angle: float) -> bool:
        """True when within ``dist`` metres and ``angle`` radians of ``other``."""
        d, a = self.distance(other)
        return d <= dist and a <= angle

    def quantised(self, *, cell: float, angle: float = math.radians(1.0)) -> tuple[int, int, int]:
        """Integer key of this transform on a grid of ``cell`` metres and ``angle`` radians.

        Used to give hypotheses deterministic ids: two transforms that differ by less
        than about one cell and one degree usually share a key (use
        :meth:`close_to` for an exact tolerance test).
        """
        if cell <= 0 or angle <= 0:
            raise ValueError("quantisation steps must be positive")
        n_yaw = max(1, round(2.0 * math.pi / angle))
        return (
            round(self.x / cell),
            round(self.y / cell),
            round(self.yaw / (2.0 * math.pi / n_yaw)) % n_yaw,
        )

    def as_dict(self) -> dict[str, float]:
        """``{"x":.., "y":.., "yaw":..}`` as on the command line and the wire."""
        return {"x": self.x, "y": self.y, "yaw": self.yaw}

    def __repr__(self) -> str:
        return f"Rigid2D(x={self.x:.4f}, y={self.y:.4f}, yaw={math.degrees(self.yaw):.3f}deg)"

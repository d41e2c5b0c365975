"""The spectral half of the Hough merger (Carpin 2008): Hough spectra, line
structure, rotation candidates from spectrum correlation, and offsets from
projection correlation. Arrays in, arrays out."""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["Projection", "hough_spectrum", "line_structure", "rotation_candidates", "projection_offsets"]

FloatArray = NDArray[np.float64]

#: The absent third matrix of ``cv2.gemm`` (its weight is 0).
_NO_MAT = np.empty((0, 0), np.float32)


def hough_spectrum(points: FloatArray, resolution: float, theta_bins: int = 360, *,
                   highpass: int = 0, max_points: int = 4000) -> FloatArray:
    """Hough spectrum ``HS(theta) = sum_rho HT(rho, theta)^2`` of a point set.

    Parameters
    ----------
    points
        (N, 2) points in metres.
    resolution
        Width of a rho bin in metres (the cell size).
    theta_bins
        Number of angle bins over ``[0, pi)``; bin ``k`` is ``theta = k pi / theta_bins``.
    highpass
        If >= 3, each column ``HT(., theta)`` first loses its moving average over
        this many rho bins (negative parts clipped): dense clutter, broad in rho,
        then no longer masks the narrow peaks of straight walls. 0 is Carpin's
        plain spectrum.
    max_points
        Larger point sets are thinned to this many (a fixed random subset).

    Returns
    -------
    ndarray
        (theta_bins,) spectrum scaled to a maximum of 1 (all zeros for no points).
        ``theta`` is the direction of a line's normal.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return np.zeros(theta_bins)
    rng = np.random.default_rng(0)
    if len(p) > max_points:
        # HS keeps its shape under uniform thinning (HT scales); cost is O(N theta).
        p = p[rng.choice(len(p), max_points, replace=False)]
    p = (p - p.mean(axis=0)) / resolution
    # Cell centres lie on a lattice: at 0, 45, 90 degrees their projections alias
    # with the rho bins and fake line peaks. A fixed sub-cell jitter removes that.
    p = p + rng.uniform(-0.5, 0.5, p.shape)
    theta = np.arange(theta_bins) * (math.pi / theta_bins)
    radius = int(np.ceil(np.abs(p).sum(axis=1).max())) + 1
    n_rho = 2 * radius + 1
    ht = np.zeros(n_rho * theta_bins, np.int64)
    # (cos, sin, radius + 0.5) times homogeneous points: rho + radius + 0.5 is positive,
    # so the int cast rounds to the nearest bin.
    proj = np.stack([np.cos(theta), np.sin(theta), np.full(theta_bins, radius + 0.5)], axis=1).astype(np.float32)
    # Votes are counted theta-major: one theta's votes land in one short run of bins.
    base = (np.arange(theta_bins, dtype=np.int32) * n_rho)[:, None]
    hom = np.vstack([p.T, np.ones((1, len(p)))]).astype(np.float32)
    # Chunks of points bound the memory of the (theta, N) index array.
    chunk = max(1, 2_000_000 // theta_bins)
    for i in range(0, len(p), chunk):
        # OpenCV's product, not numpy's: BLAS would take every core for this thin one.
        rho = np.asarray(cv2.gemm(proj, hom[:, i:i + chunk], 1.0, _NO_MAT, 0.0), np.float32).astype(np.int32)
        rho += base
        ht += np.bincount(rho.ravel(), minlength=n_rho * theta_bins)
    h = np.ascontiguousarray(ht.reshape(theta_bins, n_rho).T).astype(np.float32)
    if highpass >= 3:
        smooth = cv2.blur(h, (1, highpass), borderType=cv2.BORDER_CONSTANT)
        hs = (np.maximum(h - smooth, 0.0).astype(np.float64) ** 2).sum(axis=0)
    else:
        # Every point pairs with itself in its own bin: remove that constant floor.
        hs = (h.astype(np.float64) ** 2).sum(axis=0) - len(p)
    top = hs.max()
    return hs / top if top > 0 else np.zeros(theta_bins)


def line_structure(spectrum: FloatArray, *, width_deg: float = 20.0) -> float:
    """How much straight-line structure a Hough spectrum shows (0: none).

    Straight walls give narrow peaks; the extent and shape of a point cloud
    (clutter, round rooms, blobs) give only a slow modulation. So the measure is
    the largest excess of the spectrum over its circular moving average across
    ``width_deg`` degrees, relative to its mean.
    """
    hs = np.asarray(spectrum, dtype=np.float64)
    mean = float(hs.mean()) if hs.size else 0.0
    if mean <= 0:
        return 0.0
    n = len(hs)
    w = min(n, max(3, int(round(n * width_deg / 180.0)) | 1))
    padded = np.concatenate([hs[-w:], hs, hs[:w]])
    smooth = np.convolve(padded, np.ones(w) / w, mode="same")[w:w + n]
    return float((hs - smooth).max() / mean)


def _peaks(values: FloatArray, k: int, *, circular: bool, radius: int) -> NDArray[np.int64]:
    """Indices of up to ``k`` local maxima of ``values``, largest first."""
    n = len(values)
    if n == 0:
        return np.zeros(0, np.int64)
    size = 2 * radius + 1
    if circular:
        padded = np.concatenate([values[-radius:], values, values[:radius]]) if n > radius else values
    else:
        padded = np.pad(values, radius, constant_values=-np.inf)
    if len(padded) < size:
        return np.array([int(np.argmax(values))])
    win = np.lib.stride_tricks.sliding_window_view(padded, size).max(axis=1)[: n]
    is_peak = values >= win
    idx = np.flatnonzero(is_peak)
    idx = idx[np.argsort(-values[idx], kind="stable")]
    return idx[:k]


def _parabolic(values: FloatArray, i: int, *, circular: bool) -> float:
    """Sub-bin offset in [-0.5, 0.5] of the peak at ``i`` (parabola through 3 bins)."""
    n = len(values)
    if not circular and (i == 0 or i == n - 1):
        return 0.0
    y0, y1, y2 = values[(i - 1) % n], values[i], values[(i + 1) % n]
    den = y0 - 2 * y1 + y2
    return float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5)) if den < 0 else 0.0


def rotation_candidates(hs_a: FloatArray, hs_b: FloatArray, *, peaks: int = 6,
                        ratio: float = 0.3) -> list[tuple[float, float]]:
    """Rotations of ``b`` onto ``a`` from the circular correlation of their spectra.

    Returns ``(yaw, strength)`` pairs, strongest first, yaw in ``[0, pi)``: each
    also stands for ``yaw + pi``. ``strength`` is the normalised correlation.
    """
    a = hs_a - hs_a.mean()
    b = hs_b - hs_b.mean()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    n = len(a)
    if na == 0 or nb == 0:
        return []
    cc = np.fft.irfft(np.fft.rfft(a) * np.conj(np.fft.rfft(b)), n) / (na * nb)
    out: list[tuple[float, float]] = []
    best = float(cc.max())
    for i in _peaks(cc, peaks, circular=True, radius=max(1, n // 90)):
        if cc[i] < ratio * best or cc[i] <= 0:
            break
        k = i + _parabolic(cc, int(i), circular=True)
        out.append(((k * math.pi / n) % math.pi, float(cc[i])))
    return out


def _highpass(h: FloatArray, width: int) -> FloatArray:
    if width < 3 or h.size == 0:
        return h
    # The centred window of the full convolution: np.convolve(mode="same") returns
    # max(len(h), width) values, which breaks on projections shorter than the window.
    full = np.convolve(h, np.ones(width) / width, mode="full")
    start = (width - 1) // 2
    smooth = full[start:start + h.size]
    return np.maximum(h - smooth, 0.0)


class Projection:
    """Map a's projection on one axis, correlated with many projections of b.

    a's histogram (high-passed) and its DFT at each size used are computed once;
    :meth:`offsets` is :func:`projection_offsets` against it.
    """

    def __init__(self, sa: FloatArray, resolution: float, *, highpass: int = 0) -> None:
        self.resolution = resolution
        self.highpass = highpass
        self.a0 = float(sa.min()) if len(sa) else 0.0
        self.ha = (_highpass(np.bincount(((sa - self.a0) / resolution).astype(np.int64)).astype(np.float64),
                             highpass) if len(sa) else np.zeros(0))
        self._spectra: dict[int, NDArray[np.complex128]] = {}

    def offsets(self, sb: FloatArray, *, peaks: int = 6) -> list[float]:
        """Offsets ``t`` (metres) so that projections ``sb + t`` best match a's, best first."""
        if len(self.ha) == 0 or len(sb) == 0:
            return []
        b0 = float(sb.min())
        hb = _highpass(np.bincount(((sb - b0) / self.resolution).astype(np.int64)).astype(np.float64),
                       self.highpass)
        la, lb = len(self.ha), len(hb)
        n = cv2.getOptimalDFTSize(la + lb)
        spec_a = self._spectra.get(n)
        if spec_a is None:
            spec_a = self._spectra[n] = np.fft.rfft(self.ha, n)
        cc = np.fft.irfft(spec_a * np.conj(np.fft.rfft(hb, n)), n)
        # Lag k (a index - b index) lives at cc[k mod n]; lay lags out in order.
        lags = np.arange(-(lb - 1), la)
        vals = cc[lags % n]
        out = []
        for i in _peaks(vals, peaks, circular=False, radius=2):
            if vals[i] <= 0:
                break
            k = lags[i] + _parabolic(vals, int(i), circular=False)
            out.append(self.a0 - b0 + k * self.resolution)
        return out


def projection_offsets(sa: FloatArray, sb: FloatArray, resolution: float, *, peaks: int = 6,
                       highpass: int = 0) -> list[float]:
    """Offsets ``t`` (metres) so that projections ``sb + t`` best match ``sa``.

    ``sa``, ``sb`` are 1-D coordinates of points along one axis; their histograms
    (bins of ``resolution``) are cross-correlated and the ``peaks`` best local
    maxima returned, best first.
    """
    return Projection(sa, resolution, highpass=highpass).offsets(sb, peaks=peaks)

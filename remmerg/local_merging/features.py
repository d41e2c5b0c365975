"""Feature-based local merger: keypoints on map renderings, rigid RANSAC, EvaLIM.

The approach of ROS multirobot_map_merge, made to fit ReMMerg: both maps are
resampled to the finer resolution and rendered so that walls, free space and
unknown space differ (occupied dark, free light, unknown mid-grey, slightly
blurred); ORB (or SIFT) keypoints and descriptors are matched with a ratio test;
a RANSAC over two-match hypotheses estimates a **rigid** transform (robot maps
share a metric, so no scale), and is repeated on the remaining matches to give
several hypotheses, not only the best. Each hypothesis is refined by a small
EvaLIM hill-climb and scored by EvaLIM.

The pieces the other non-Hough mergers share live beside it: pair views in
:mod:`.views`, pose refinement (EvaLIM hill-climb, wall ICP, polish) in
:mod:`.refinement`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..maps.grid import FREE, OCCUPIED, OccupancyGrid
from ..maps.transform import Rigid2D
from .correlation import sharpen_kept
from .evalim import EvalResult
from .local_merger import Candidate, LocalMerger, MergeOptions, MergeResult, register_merger
from .refinement import MIN_POINTS, WallIcp, kabsch, polish
from .views import MapView, pair_views, pool_view, world_transform

__all__ = ["FeatureMerger", "render", "rigid_ransac"]

#: Fewest keypoints per map, and fewest RANSAC inliers per hypothesis, worth trying.
MIN_KEYPOINTS = MIN_POINTS
MIN_INLIERS = 5


def render(states: NDArray[np.int8], blur: float = 1.0) -> NDArray[np.uint8]:
    """Grey image of a tri-state map: occupied 0, unknown 128, free 255, Gaussian-blurred."""
    img = np.full(states.shape, 128, np.uint8)
    img[states == FREE] = 255
    img[states == OCCUPIED] = 0
    if blur > 0:
        return np.asarray(cv2.GaussianBlur(img, (0, 0), blur), np.uint8)
    return img


def _residuals(hyp: NDArray[np.float64], pa: NDArray[np.float64],
               pb: NDArray[np.float64]) -> NDArray[np.float64]:
    """Squared residuals (H, N) of H rigid hypotheses (H, 3) = (theta, tx, ty) on N matches."""
    c, s = np.cos(hyp[:, :1]), np.sin(hyp[:, :1])
    bx, by, ax, ay = pb[None, :, 0], pb[None, :, 1], pa[None, :, 0], pa[None, :, 1]
    # x = c bx - s by + tx - ax and y = s bx + c by + ty - ay, in that order of
    # operations (the same floats as the plain expressions), in place.
    tmp = np.multiply(s, by)
    x = np.multiply(c, bx)
    x -= tmp
    x += hyp[:, 1:2]
    x -= ax
    y = np.multiply(s, bx, out=tmp)
    y += np.multiply(c, by)
    y += hyp[:, 2:3]
    y -= ay
    x *= x
    y *= y
    x += y
    return x


def _inlier_counts(hyp: NDArray[np.float64], pa: NDArray[np.float64], pb: NDArray[np.float64],
                   tol2: float, chunk: int = 64) -> NDArray[np.int64]:
    """Matches with a squared residual below ``tol2``, per hypothesis: the counts of
    ``(_residuals(hyp, pa, pb) < tol2).sum(axis=1)``, computed ``chunk`` hypotheses
    at a time (same floats; the temporaries stay in cache)."""
    out = np.empty(len(hyp), np.int64)
    for i in range(0, len(hyp), chunk):
        out[i:i + chunk] = np.count_nonzero(_residuals(hyp[i:i + chunk], pa, pb) < tol2, axis=1)
    return out


def _hypotheses(pa: NDArray[np.float64], pb: NDArray[np.float64], rng: np.random.Generator,
                n: int, tol: float) -> NDArray[np.float64]:
    """Rigid hypotheses (theta, tx, ty) from random pairs of matches whose lengths agree."""
    i = rng.integers(0, len(pa), n)
    j = rng.integers(0, len(pa), n)
    va, vb = pa[j] - pa[i], pb[j] - pb[i]
    la, lb = np.hypot(va[:, 0], va[:, 1]), np.hypot(vb[:, 0], vb[:, 1])
    ok = (i != j) & (la > 4 * tol) & (np.abs(la - lb) < 2 * tol)
    i, va, vb = i[ok], va[ok], vb[ok]
    theta = np.arctan2(va[:, 1], va[:, 0]) - np.arctan2(vb[:, 1], vb[:, 0])
    c, s = np.cos(theta), np.sin(theta)
    tx = pa[i, 0] - (c * pb[i, 0] - s * pb[i, 1])
    ty = pa[i, 1] - (s * pb[i, 0] + c * pb[i, 1])
    return np.stack([theta, tx, ty], axis=1)


def rigid_ransac(pa: NDArray[np.float64], pb: NDArray[np.float64], rng: np.random.Generator,
                 *, tol: float = 3.0, iterations: int = 1500, max_hypotheses: int = 8,
                 min_inliers: int = MIN_INLIERS) -> list[tuple[NDArray[np.float64], int]]:
    """Several rigid transforms (no scale) taking points ``pb`` onto matched ``pa``.

    Sequential RANSAC: the best two-match hypothesis is refitted on its inliers,
    its inliers are removed, and the search repeats on the rest.

    Returns
    -------
    list
        ``(3x3 matrix, inlier count)``, most inliers first.
    """
    out: list[tuple[NDArray[np.float64], int]] = []
    left = np.arange(len(pa))
    while len(out) < max_hypotheses and len(left) >= min_inliers:
        a, b = pa[left], pb[left]
        hyp = _hypotheses(a, b, rng, iterations, tol)
        if len(hyp) == 0:
            break
        counts = _inlier_counts(hyp, a, b, tol * tol)
        k = int(np.argmax(counts))
        inl = _residuals(hyp[k:k + 1], a, b)[0] < tol * tol
        if inl.sum() < min_inliers:
            break
        m = kabsch(a[inl], b[inl])
        res = _residuals(np.array([[math.atan2(m[1, 0], m[0, 0]), m[0, 2], m[1, 2]]]), a, b)[0]
        inl = res < tol * tol
        if inl.sum() < min_inliers:
            break
        out.append((kabsch(a[inl], b[inl]), int(inl.sum())))
        left = left[~inl]
    return out


@dataclass(frozen=True, slots=True)
class _Features:
    points: NDArray[np.float64]
    descriptors: NDArray[np.uint8] | None


def _wall_mask(states: NDArray[np.int8], radius: int) -> NDArray[np.uint8] | None:
    """Where keypoints may lie: within ``radius`` cells of a wall (None: anywhere).

    The free/unknown frontier depends on where a robot drove and its sensor
    range, not on the building; corners found there match nothing real.
    """
    if radius <= 0:
        return None
    occ = (states == OCCUPIED).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return np.asarray(cv2.dilate(occ, k) * 255, np.uint8)


def _detect(img: NDArray[np.uint8], detector: str, n_features: int,
            mask: NDArray[np.uint8] | None = None) -> _Features:
    # OpenCV 5's main package has ORB and SIFT (AKAZE moved to contrib).
    if detector == "orb":
        det = cv2.ORB_create(  # type: ignore[attr-defined]
            nfeatures=n_features, fastThreshold=5, edgeThreshold=15, patchSize=15)
    else:
        det = cv2.SIFT_create(nfeatures=n_features)  # type: ignore[attr-defined]
    kps, des = det.detectAndCompute(img, mask)
    pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    return _Features(pts, des)


def _match(fa: _Features, fb: _Features, ratio: float,
           norm: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Matched point arrays (a, b): ratio test on the two nearest descriptors of each b."""
    assert fa.descriptors is not None and fb.descriptors is not None
    bf = cv2.BFMatcher(norm)
    pairs = bf.knnMatch(fb.descriptors, fa.descriptors, k=2)
    ia, ib = [], []
    for m in pairs:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            ia.append(m[0].trainIdx)
            ib.append(m[0].queryIdx)
    return fa.points[ia], fb.points[ib]


class FeatureMerger(LocalMerger):
    """ORB/SIFT keypoints + ratio-test matching + rigid RANSAC, several hypotheses, EvaLIM.

    Parameters
    ----------
    blur
        Gaussian blur (cells) of the rendering; walls one cell thick need a little.
    detector
        "orb" (binary descriptors, fast) or "sift" (float descriptors, slower).
    n_features
        Most keypoints kept per map.
    ratio
        Lowe's ratio test on descriptor distances.
    tol
        RANSAC inlier tolerance in cells of the finer map.
    max_hypotheses
        RANSAC hypotheses refined and scored per pair.
    feature_resolution
        Metres per cell of the rendering keypoints are found on (finer maps are
        pooled to about this; ICP then works at the maps' own resolution).
    wall_radius
        Keypoints only within this many (rendering) cells of a wall; 0: anywhere.
    """

    name = "features"

    def __init__(self, *, detector: str = "orb", n_features: int = 2000, blur: float = 1.0,
                 ratio: float = 0.85, tol: float = 4.0, max_hypotheses: int = 8,
                 feature_resolution: float = 0.05, wall_radius: int = 0) -> None:
        self.feature_resolution, self.wall_radius = feature_resolution, wall_radius
        self.polish_margin = 0.03
        #: Maps up to this size (cells) get the full-resolution correlation sharpening.
        self.sharpen_cells = 400
        #: A sharpened pose is kept unless its EvaLIM is lower by more than this.
        self.sharpen_margin = 0.03
        if detector not in ("orb", "sift"):
            raise ValueError(f"detector must be 'orb' or 'sift', got {detector!r}")
        self.detector, self.n_features = detector, n_features
        self.blur, self.ratio = blur, ratio
        self.tol, self.max_hypotheses = tol, max_hypotheses

    def _sharpen(self, va: MapView, vb: MapView, cands: list[Candidate],
                 evaluate: Callable[[Rigid2D], EvalResult]) -> list[Candidate]:
        """The best two promising candidates sharpened by full-resolution correlation."""
        out = sorted(cands, key=lambda c: -c.score)
        for i, c in enumerate(out[:2]):
            if c.score >= 0.85:
                out[i] = sharpen_kept(va, vb, c, evaluate, self.sharpen_margin, self.name)
        return out

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions) -> list[Candidate] | MergeResult:
        views = pair_views(a, b)
        if views is None:
            return MergeResult((), "a map has no known cells", self.name)
        va, vb = views
        res = va.lattice.resolution
        # Keypoints at a fixed metric scale: finer maps are pooled to about
        # feature_resolution, so a corner looks alike whatever the map's cell size.
        k = max(1, int(self.feature_resolution / res + 1e-9))
        da, db = pool_view(va, k), pool_view(vb, k)
        fa = _detect(render(da.states, self.blur), self.detector, self.n_features,
                     _wall_mask(da.states, self.wall_radius))
        fb = _detect(render(db.states, self.blur), self.detector, self.n_features,
                     _wall_mask(db.states, self.wall_radius))
        stats = {"keypoints_a": float(len(fa.points)), "keypoints_b": float(len(fb.points))}
        if min(len(fa.points), len(fb.points)) < MIN_KEYPOINTS or fa.descriptors is None \
                or fb.descriptors is None:
            return MergeResult((), f"too few features: {len(fa.points)} and {len(fb.points)} "
                                   f"keypoints (need {MIN_KEYPOINTS} in each map)", self.name, stats)
        norm = cv2.NORM_HAMMING if self.detector == "orb" else cv2.NORM_L2
        pa, pb = _match(fa, fb, self.ratio, norm)
        stats["matches"] = float(len(pa))
        rng = np.random.default_rng(options.seed)
        found = rigid_ransac(pa, pb, rng, tol=self.tol, max_hypotheses=self.max_hypotheses)
        if not found:
            return MergeResult((), f"no rigid transform consistent with {MIN_INLIERS} of "
                                   f"{len(pa)} feature matches", self.name, stats)
        stats["inliers"] = float(found[0][1])
        ev, icp = options.evaluator(a, b), WallIcp(va, vb)
        cands: list[Candidate] = []
        for pixel, _ in found:
            t = icp.refine(world_transform(da, db, pixel))
            # Hypotheses that ICP brought together are scored once (EvaLIM dominates
            # the cost on large maps).
            if any(t.close_to(c.transform, dist=res, angle=math.radians(1.0)) for c in cands):
                continue
            cands.append(Candidate.scored(t, ev.evaluate(t), self.name))
        if max(*va.states.shape, *vb.states.shape) <= self.sharpen_cells:
            cands = self._sharpen(va, vb, cands, ev.evaluate)
            stats["sharpened"] = 1.0  # auto need not sharpen this result again
        cands = polish(cands, ev.evaluate, res, options.threshold, margin=self.polish_margin)
        return MergeResult(tuple(cands), "", self.name, stats)


register_merger("features", FeatureMerger)

"""Feature-based local merger: keypoints on map renderings, rigid RANSAC, EvaLIM.

The approach of ROS multirobot_map_merge, made to fit ReMMerg: both maps are
resampled to the finer resolution and rendered so that walls, free space and
unknown space differ (occupied dark, free light, unknown mid-grey, slightly
blurred); ORB (or SIFT) keypoints and descriptors are matched with a ratio test;
a RANSAC over two-match hypotheses estimates a **rigid** transform (robot maps
share a metric, so no scale), and is repeated on the remaining matches to give
several hypotheses, not only the best. Each hypothesis is refined by a small
EvaLIM hill-climb and scored by EvaLIM.

The module also holds the pieces the other non-Hough mergers share:
:func:`map_view` (a map cropped to its known cells at a given resolution, with
its lattice) and :func:`refine` (EvaLIM hill-climbing of one transform).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, mask_bbox, warp_array
from ..maps.transform import Rigid2D
from .evalim import EvalResult
from .local_merger import Candidate, LocalMerger, MergeOptions, MergeResult, register_merger

__all__ = ["FeatureMerger", "MapView", "WallIcp", "map_view", "polish", "pool_view", "refine",
           "render", "rigid_ransac"]

#: Fewest keypoints per map, and fewest RANSAC inliers per hypothesis, worth trying.
MIN_KEYPOINTS = 8
MIN_INLIERS = 5


@dataclass(frozen=True, slots=True)
class MapView:
    """A map's tri-state cells cropped to its known area (plus a margin) at one resolution."""

    states: NDArray[np.int8]
    lattice: Lattice

    def pixel_to_world(self) -> NDArray[np.float64]:
        """3x3 matrix from pixel coordinates (x = col, y = row) to the map's world frame."""
        return self.lattice.pixel_to_world_matrix()


def map_view(grid: OccupancyGrid, resolution: float, pad: int = 8) -> MapView | None:
    """``grid`` at ``resolution`` (nearest cell), cropped to its known cells plus ``pad``.

    Returns None when the map has no known cell.
    """
    states, lat = grid.states(), grid.lattice
    if grid.resolution > resolution * (1 + 1e-9):
        k = grid.resolution / resolution
        finer = Lattice((math.ceil(lat.rows * k), math.ceil(lat.cols * k)), resolution, grid.origin)
        states = warp_array(states, lat, finer, Rigid2D.identity(), fill=UNKNOWN)
        lat = finer
    bb = mask_bbox(states != UNKNOWN)
    if bb is None:
        return None
    r0, c0, h, w = bb
    sub = lat.sub(r0 - pad, c0 - pad, h + 2 * pad, w + 2 * pad)
    return MapView(warp_array(states, lat, sub, Rigid2D.identity(), fill=UNKNOWN), sub)


def pair_views(a: OccupancyGrid, b: OccupancyGrid) -> tuple[MapView, MapView] | None:
    """Both maps at the finer of their resolutions (:func:`map_view`); None when
    either has no known cell."""
    res = min(a.resolution, b.resolution)
    va, vb = map_view(a, res), map_view(b, res)
    return None if va is None or vb is None else (va, vb)


def pool_view(view: MapView, f: int) -> MapView:
    """``view`` f times coarser: a cell is occupied if any of its f x f cells is, else
    free if any is free, else unknown (thin walls survive)."""
    if f <= 1:
        return view
    h, w = view.states.shape
    hp, wp = -(-h // f) * f, -(-w // f) * f
    padded = np.full((hp, wp), UNKNOWN, np.int8)
    padded[:h, :w] = view.states
    blocks = padded.reshape(hp // f, f, wp // f, f)
    out = np.full((hp // f, wp // f), UNKNOWN, np.int8)
    out[(blocks == FREE).any(axis=(1, 3))] = FREE
    out[(blocks == OCCUPIED).any(axis=(1, 3))] = OCCUPIED
    lat = Lattice(out.shape, view.lattice.resolution * f, view.lattice.origin)
    return MapView(out, lat)


def world_transform(view_a: MapView, view_b: MapView, pixel: NDArray[np.float64]) -> Rigid2D:
    """The world transform (b -> a) of a rigid pixel transform (b pixels -> a pixels, 3x3)."""
    m = view_a.pixel_to_world() @ pixel @ np.linalg.inv(view_b.pixel_to_world())
    return Rigid2D.from_matrix(m)


def render(states: NDArray[np.int8], blur: float = 1.0) -> NDArray[np.uint8]:
    """Grey image of a tri-state map: occupied 0, unknown 128, free 255, Gaussian-blurred."""
    img = np.full(states.shape, 128, np.uint8)
    img[states == FREE] = 255
    img[states == OCCUPIED] = 0
    if blur > 0:
        return np.asarray(cv2.GaussianBlur(img, (0, 0), blur), np.uint8)
    return img


def refine(evaluate: Callable[[Rigid2D], EvalResult], start: Rigid2D, cell: float,
           *, steps: tuple[tuple[float, float], ...] = ((2.0, 1.0), (1.0, 0.5), (0.5, 0.25)),
           max_moves: int = 6) -> tuple[Rigid2D, EvalResult]:
    """Hill-climb ``start`` on the EvaLIM score.

    Parameters
    ----------
    evaluate
        EvaLIM of one transform (e.g. ``PairEvaluator.evaluate``).
    start
        Initial transform.
    cell
        Metres per cell of the evaluation.
    steps
        (cells, degrees) step pairs, coarse to fine; at each, up to ``max_moves``
        moves to the best of the six neighbours (x, y, yaw, each +/- one step).

    Returns
    -------
    tuple
        The best transform found and its evaluation.
    """
    best, res = start, evaluate(start)
    for d_cells, d_deg in steps:
        d, a = d_cells * cell, math.radians(d_deg)
        for _ in range(max_moves):
            moves = [Rigid2D(best.x + dx, best.y + dy, best.yaw + dyaw)
                     for dx, dy, dyaw in ((d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0),
                                          (0, 0, a), (0, 0, -a))]
            scored = [(evaluate(m), m) for m in moves]
            top, t = max(scored, key=lambda s: s[0].score)
            if top.score <= res.score:
                break
            best, res = t, top
    return best, res


class WallIcp:
    """Point-to-point ICP of b's wall cells onto a's nearest wall cells (one pair).

    Feature and correlation estimates are good to a few cells; EvaLIM is flat
    within about d_max cells, so it cannot sharpen them. ICP on all wall cells
    fixes yaw and translation to a fraction of a cell.
    """

    def __init__(self, va: MapView, vb: MapView, max_points: int = 8000) -> None:
        occ_a = va.states == OCCUPIED
        dist, labels = cv2.distanceTransformWithLabels(
            np.where(occ_a, 0, 1).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        rows, cols = np.nonzero(occ_a)
        lut = np.zeros((int(labels.max()) + 1, 2), np.float64)
        lut[labels[rows, cols]] = np.stack([cols, rows], axis=1)
        self.dist, self.labels, self.lut = dist, labels, lut
        self.to_a = np.linalg.inv(va.pixel_to_world())
        rb, cb = np.nonzero(vb.states == OCCUPIED)
        if rb.size > max_points:  # an even subsample fits as well, at a fraction of the cost
            keep = np.linspace(0, rb.size - 1, max_points).astype(np.int64)
            rb, cb = rb[keep], cb[keep]
        mb = vb.pixel_to_world()
        self.wb = np.stack([cb.astype(np.float64), rb.astype(np.float64)], axis=1) \
            @ mb[:2, :2].T + mb[:2, 2]
        self.ok = rows.size >= MIN_KEYPOINTS and rb.size >= MIN_KEYPOINTS

    def refine(self, t: Rigid2D, *, iterations: int = 8,
               gates: tuple[float, ...] = (4.0, 3.0, 2.0, 1.5)) -> Rigid2D:
        """``t`` (b -> a, world) moved so b's walls fit a's; unchanged if too few pairs."""
        if not self.ok:
            return t
        h, w = self.dist.shape
        for i in range(iterations):
            gate = gates[min(i, len(gates) - 1)]
            m = self.to_a @ t.matrix()
            p = self.wb @ m[:2, :2].T + m[:2, 2]  # b's walls in a's pixels
            ix = np.rint(p).astype(np.int64)
            inside = (ix[:, 0] >= 0) & (ix[:, 0] < w) & (ix[:, 1] >= 0) & (ix[:, 1] < h)
            p, ix = p[inside], ix[inside]
            near = self.dist[ix[:, 1], ix[:, 0]] <= gate
            if near.sum() < MIN_KEYPOINTS:
                return t
            q = self.lut[self.labels[ix[near, 1], ix[near, 0]]]
            delta = _kabsch(q, p[near])  # a pixels -> a pixels
            t = Rigid2D.from_matrix(np.linalg.inv(self.to_a) @ delta @ self.to_a @ t.matrix())
            if abs(math.atan2(delta[1, 0], delta[0, 0])) < 1e-4 and np.hypot(*delta[:2, 2]) < 0.02:
                break
        return t


def polish(cands: list[Candidate], evaluate: Callable[[Rigid2D], EvalResult], cell: float,
           threshold: float, *, margin: float = 0.03, most: int = 2) -> list[Candidate]:
    """EvaLIM hill-climb (1 cell / 0.5 deg, then half) of the best ``most`` candidates
    scoring just below ``threshold`` (within ``margin``): only there can a polish
    change the merge decision, so the others are left as they are (cost)."""
    out = sorted(cands, key=lambda c: -c.score)
    if out and out[0].score >= threshold:
        return out  # already accepted: a polish could not change the decision
    near = [i for i, c in enumerate(out) if threshold - margin <= c.score < threshold][:most]
    for i in near:
        t, r = refine(evaluate, out[i].transform, cell, steps=((1.0, 0.5), (0.5, 0.25)),
                      max_moves=3)
        if r.score > out[i].score:
            out[i] = Candidate.scored(t, r, out[i].merger)
    return out


def _kabsch(pa: NDArray[np.float64], pb: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares rigid 3x3 transform taking points pb onto pa."""
    ca, cb = pa.mean(axis=0), pb.mean(axis=0)
    qa, qb = pa - ca, pb - cb
    theta = math.atan2(float(np.sum(qb[:, 0] * qa[:, 1] - qb[:, 1] * qa[:, 0])),
                       float(np.sum(qb[:, 0] * qa[:, 0] + qb[:, 1] * qa[:, 1])))
    c, s = math.cos(theta), math.sin(theta)
    t = ca - np.array([[c, -s], [s, c]]) @ cb
    return np.array([[c, -s, t[0]], [s, c, t[1]], [0.0, 0.0, 1.0]])


def _residuals(hyp: NDArray[np.float64], pa: NDArray[np.float64],
               pb: NDArray[np.float64]) -> NDArray[np.float64]:
    """Squared residuals (H, N) of H rigid hypotheses (H, 3) = (theta, tx, ty) on N matches."""
    c, s = np.cos(hyp[:, :1]), np.sin(hyp[:, :1])
    x = c * pb[None, :, 0] - s * pb[None, :, 1] + hyp[:, 1:2] - pa[None, :, 0]
    y = s * pb[None, :, 0] + c * pb[None, :, 1] + hyp[:, 2:3] - pa[None, :, 1]
    return np.asarray(x * x + y * y)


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
        counts = (_residuals(hyp, a, b) < tol * tol).sum(axis=1)
        k = int(np.argmax(counts))
        inl = _residuals(hyp[k:k + 1], a, b)[0] < tol * tol
        if inl.sum() < min_inliers:
            break
        m = _kabsch(a[inl], b[inl])
        res = _residuals(np.array([[math.atan2(m[1, 0], m[0, 0]), m[0, 2], m[1, 2]]]), a, b)[0]
        inl = res < tol * tol
        if inl.sum() < min_inliers:
            break
        out.append((_kabsch(a[inl], b[inl]), int(inl.sum())))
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
        from .correlation import sharpen_kept  # correlation builds on this module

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

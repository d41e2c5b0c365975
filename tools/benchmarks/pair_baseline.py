"""The feature baseline as a process: ``python -m remmerg.tools.benchmarks.pair_baseline A.yaml B.yaml``.

ORB + ratio test + RANSAC ``cv2.estimateAffinePartial2D``, the way ROS
``multirobot_map_merge`` (m-explore) merges two grids; prints one JSON object
``{"x", "y", "yaw"}`` (or null). It imports only numpy, OpenCV and remmerg's map
reader, as a map_merge node would load its own stack. ``tools/bench pair
--process`` times it beside ``remmerg pair``.
"""

from __future__ import annotations

import json
import math
import sys

import cv2
import numpy as np

from remmerg.maps.grid import UNKNOWN, Lattice, OccupancyGrid, warp_array
from remmerg.maps.transform import Rigid2D

__all__ = ["feature_baseline", "main"]


def feature_baseline(a: OccupancyGrid, b: OccupancyGrid, *, n_features: int = 1000,
                     ratio: float = 0.7) -> Rigid2D | None:
    """ORB + ratio test + RANSAC ``estimateAffinePartial2D`` (multirobot_map_merge's way).

    Both maps are put on the finer resolution and fed to ORB as m-explore feeds its
    grids: the raw int8 cells viewed as bytes (free 0, occupied 100, unknown 255).
    Returns the rigid part of the similarity (scale dropped), or None.
    """
    res = min(a.resolution, b.resolution)
    imgs, lats = [], []
    for g in (a, b):
        lat = g.lattice if g.resolution <= res * (1 + 1e-9) else Lattice(
            (math.ceil(g.shape[0] * g.resolution / res), math.ceil(g.shape[1] * g.resolution / res)),
            res, g.origin)
        s = warp_array(g.states(), g.lattice, lat, Rigid2D.identity(), fill=UNKNOWN)
        imgs.append(np.ascontiguousarray(s).view(np.uint8))
        lats.append(lat)
    orb = cv2.ORB_create(nfeatures=n_features)  # type: ignore[attr-defined]
    ka, da = orb.detectAndCompute(imgs[0], None)
    kb, db = orb.detectAndCompute(imgs[1], None)
    if da is None or db is None or len(ka) < 3 or len(kb) < 3:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(db, da, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 3:
        return None
    pb = np.float32([kb[m.queryIdx].pt for m in good])
    pa = np.float32([ka[m.trainIdx].pt for m in good])
    m, inl = cv2.estimateAffinePartial2D(pb, pa, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if m is None or inl is None or int(inl.sum()) < 3:
        return None
    # The rotation in world frames adds the origins' yaws to the pixel rotation.
    yaw = math.atan2(m[1, 0], m[0, 0]) + lats[0].origin.yaw - lats[1].origin.yaw
    keep = inl.ravel() > 0
    # Pixel (x=col, y=row) -> world of each map; the rigid translation fits the inliers.
    wa = _pixel_world(lats[0], pa[keep])
    wb = _pixel_world(lats[1], pb[keep])
    r = Rigid2D(0.0, 0.0, yaw)
    t = (wa - r.apply(wb)).mean(axis=0)
    return Rigid2D(float(t[0]), float(t[1]), yaw)


def _pixel_world(lat: Lattice, px: np.ndarray) -> np.ndarray:
    m = lat.pixel_to_world_matrix()
    return px.astype(np.float64) @ m[:2, :2].T + m[:2, 2]


def main(argv: list[str] | None = None) -> int:
    from pathlib import Path

    from remmerg.maps.mapio import read_map

    args = sys.argv[1:] if argv is None else argv
    cv2.setNumThreads(1)
    t = feature_baseline(read_map(Path(args[0])), read_map(Path(args[1])))
    print(json.dumps(None if t is None else t.as_dict()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

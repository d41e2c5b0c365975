"""Shared fixtures: small, generic helpers only."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN

#: map_saver's trinary grey levels.
PIXEL = {OCCUPIED: 0, FREE: 254, UNKNOWN: 205}


def write_trinary_map(path: Path, states: np.ndarray, *, resolution: float = 0.05,
                      origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Path:
    """Write a tri-state array (row 0 = bottom) as a map_saver-style YAML + P5 PGM.

    Written by hand (not with remmerg.maps.mapio) so mapio's tests do not test mapio
    with itself.
    """
    s = np.asarray(states)
    pix = np.full(s.shape, PIXEL[UNKNOWN], np.uint8)
    pix[s == OCCUPIED] = PIXEL[OCCUPIED]
    pix[s == FREE] = PIXEL[FREE]
    pix = np.flipud(pix)  # files store the top row first
    img = path.with_suffix(".pgm")
    img.write_bytes(f"P5\n{s.shape[1]} {s.shape[0]}\n255\n".encode() + pix.tobytes())
    path.write_text(
        f"image: {img.name}\nresolution: {resolution!r}\n"
        f"origin: [{origin[0]!r}, {origin[1]!r}, {origin[2]!r}]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    return path


@pytest.fixture
def tmp_map(tmp_path: Path) -> Callable[..., Path]:
    """Factory: ``tmp_map(states, name="map", resolution=0.05, origin=(x, y, yaw))``
    writes a ROS map pair in a temporary folder and returns the YAML's path."""

    def make(states: np.ndarray, name: str = "map", **kw: object) -> Path:
        return write_trinary_map(tmp_path / f"{name}.yaml", states, **kw)  # type: ignore[arg-type]

    return make

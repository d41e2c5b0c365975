"""ROS map_server map files: YAML metadata + PGM / PNG image, read and write.

Semantics follow Nav2's ``nav2_map_server`` (``map_io.cpp``):

* The image's shade of a pixel is the mean of its colour channels (R, G, B; a grey
  image counts its grey level three times) divided by the maximum value; in
  ``trinary`` mode an alpha channel is averaged in too. ``occ = 1 - shade``, or
  ``shade`` when ``negate`` is set.
* ``trinary``: occupied when ``occ > occupied_thresh``, free when
  ``occ < free_thresh``, unknown otherwise.
* ``scale``: a transparent pixel is unknown; every other pixel keeps its
  probability ``occ`` as log-odds (so the tri-state view thresholds it as above).
* ``raw``: ``round(shade * 255)`` in 0..100 is the occupancy in percent, anything
  else unknown.

Images store the top row first; grids keep row 0 at the bottom, so both readers
and writers flip. Writers produce 8-bit images and a YAML that ROS map_server and
Nav2 read; ``read -> write -> read`` reproduces the tri-state view exactly and is
idempotent on the log-odds (to the file's quantisation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import MapFormatError
from .flat_yaml import flat_yaml
from .grid import (
    DEFAULT_FREE_THRESH,
    DEFAULT_OCCUPIED_THRESH,
    LOGODDS_FREE,
    LOGODDS_OCCUPIED,
    OCCUPIED,
    UNKNOWN,
    OccupancyGrid,
    logit_clamped,
)
from .images import read_image
from .pnm import read_pnm, write_pgm
from .transform import Rigid2D

__all__ = [
    "MODES",
    "MapMeta",
    "from_ros_occupancy",
    "map_id",
    "read_map",
    "read_map_meta",
    "read_pnm",
    "to_ros_occupancy",
    "write_map",
    "write_pgm",
]


def _log_info(msg: str, *args: object) -> None:
    # logging is imported only here: reading a map is on every command's start-up path.
    import logging

    logging.getLogger(__name__).info(msg, *args)


MODES = ("trinary", "scale", "raw")
#: Probabilities are clamped to [_P_EPS, 1 - _P_EPS] before taking log-odds; small
#: enough that writing the clamped value back rounds to the extreme grey level.
_P_EPS = 1e-6
#: Pixel values of map_saver's trinary images.
_PIX_OCC, _PIX_FREE, _PIX_UNKNOWN = 0, 254, 205


@dataclass(frozen=True, slots=True)
class MapMeta:
    """The contents of a map YAML, validated."""

    image: Path
    resolution: float
    origin: Rigid2D
    mode: str = "trinary"
    negate: bool = False
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH
    free_thresh: float = DEFAULT_FREE_THRESH


def map_id(yaml_path: str | Path) -> str:
    """A map's id: the stem of its YAML file."""
    return Path(yaml_path).stem


# -- YAML -----------------------------------------------------------------------
def _number(doc: dict[str, Any], key: str, default: float | None, path: Path) -> float:
    if key not in doc or doc[key] is None:
        if default is None:
            raise MapFormatError(f"missing key '{key}'", path)
        return default
    v = doc[key]
    try:
        if isinstance(v, bool):
            raise TypeError
        f = float(v)
    except (TypeError, ValueError):
        raise MapFormatError(f"'{key}' must be a number, got {v!r}", path) from None
    if not math.isfinite(f):
        raise MapFormatError(f"'{key}' must be finite, got {v!r}", path)
    return f


def _origin(doc: dict[str, Any], path: Path) -> Rigid2D:
    v = doc.get("origin", [0.0, 0.0, 0.0])
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise MapFormatError(f"'origin' must be a list [x, y, yaw], got {v!r}", path)
    x, y, yaw = (_number({"origin": c}, "origin", None, path) for c in v)
    return Rigid2D(x, y, yaw)


def _negate(doc: dict[str, Any], path: Path) -> bool:
    v = doc.get("negate", 0)
    if isinstance(v, bool):
        return v
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    if isinstance(v, str) and v.strip().lower() in ("0", "1", "true", "false"):
        return v.strip().lower() in ("1", "true")
    raise MapFormatError(f"'negate' must be 0 or 1, got {v!r}", path)


def _load_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MapFormatError("map YAML not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFormatError(f"cannot read map YAML ({exc.__class__.__name__}: {exc})", path) from None
    doc = flat_yaml(text)
    if doc is None:  # anything beyond the flat form: PyYAML itself
        import yaml

        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            first = " ".join(str(exc).split())
            raise MapFormatError(f"not valid YAML ({first})", path) from None
    if not isinstance(doc, dict):
        raise MapFormatError(
            f"not a map YAML: expected a mapping with 'image' and 'resolution', got {type(doc).__name__}",
            path)
    return doc


def read_map_meta(yaml_path: str | Path, *, image: str | Path | None = None) -> MapMeta:
    """Read and validate a map YAML (the image is resolved but not read).

    Parameters
    ----------
    yaml_path
        The map's YAML file.
    image
        Use this image instead of the YAML's ``image`` entry.

    Raises
    ------
    MapFormatError
        Naming the file and the problem.
    """
    path = Path(yaml_path)
    doc = _load_yaml(path)
    res = _number(doc, "resolution", None, path)
    if res <= 0:
        raise MapFormatError(f"'resolution' must be positive, got {res!r}", path)
    occ_t = _number(doc, "occupied_thresh", DEFAULT_OCCUPIED_THRESH, path)
    free_t = _number(doc, "free_thresh", DEFAULT_FREE_THRESH, path)
    if not (0.0 <= free_t < occ_t <= 1.0):
        raise MapFormatError(
            f"thresholds must satisfy 0 <= free_thresh ({free_t}) < occupied_thresh ({occ_t}) <= 1",
            path)
    mode = doc.get("mode", "trinary")
    if mode is None:
        mode = "trinary"
    if not isinstance(mode, str) or mode.strip().lower() not in MODES:
        raise MapFormatError(f"'mode' must be one of {', '.join(MODES)}, got {mode!r}", path)
    return MapMeta(
        image=_resolve_image(path, doc, image),
        resolution=res,
        origin=_origin(doc, path),
        mode=mode.strip().lower(),
        negate=_negate(doc, path),
        occupied_thresh=occ_t,
        free_thresh=free_t,
    )


def _resolve_image(path: Path, doc: dict[str, Any], override: str | Path | None) -> Path:
    """The image file: the override, the YAML's entry, or a file next to the YAML.

    Some published YAMLs point nowhere (an absolute path on the author's machine,
    or a stale name); then the same file name, or the YAML's stem with the image's
    suffix (or .pgm / .png), next to the YAML is used.
    """
    if override is not None:
        p = Path(override)
        if not p.is_file():
            raise MapFormatError(f"image '{p}' not found", path)
        return p
    name = doc.get("image")
    if not isinstance(name, str) or not name.strip():
        raise MapFormatError(f"missing or empty key 'image' (got {name!r})", path)
    given = Path(name.strip())
    first = given if given.is_absolute() else path.parent / given
    suffixes = [s for s in (given.suffix, ".pgm", ".png") if s]
    tries = [first, path.parent / given.name]
    tries += [path.with_suffix(s) for s in dict.fromkeys(suffixes)]
    for p in dict.fromkeys(tries):
        if p.is_file():
            if p != first:
                _log_info("%s: image %s not found, using %s", path, first, p)
            return p
    tried = ", ".join(str(p) for p in dict.fromkeys(tries))
    raise MapFormatError(f"image '{name}' not found (tried {tried})", path)



# -- pixels -----------------------------------------------------------------------
def _shade_alpha(pix: NDArray[Any], maxval: int, with_alpha: bool) -> tuple[NDArray[np.float64], NDArray[np.bool_] | None]:
    """(shade in [0, 1] as Nav2 computes it, opaque mask or None without alpha)."""
    p = pix.astype(np.float64)
    if p.ndim == 2:
        return p / maxval, None
    n = p.shape[2]
    colour = p[:, :, :3] if n >= 3 else np.repeat(p[:, :, :1], 3, axis=2)
    alpha = p[:, :, n - 1] if n in (2, 4) else None
    channels = [colour[:, :, 0], colour[:, :, 1], colour[:, :, 2]]
    if with_alpha and alpha is not None:
        channels.append(alpha)
    shade = sum(channels[1:], channels[0]) / len(channels) / maxval
    return shade, None if alpha is None else alpha == maxval


def _state_logodds(occ_t: float, free_t: float) -> tuple[float, float, float]:
    """Log-odds given to occupied / free / unknown cells under the thresholds.

    The nominal values (p = 0.9 / 0.1 / 0.5) unless thresholds make them land in
    the wrong state; then values just inside the right interval.
    """
    occ_lo, free_lo = logit_clamped(occ_t), logit_clamped(free_t)
    lo_occ = LOGODDS_OCCUPIED if LOGODDS_OCCUPIED > occ_lo + 1e-3 else occ_lo + 1.0
    lo_free = LOGODDS_FREE if LOGODDS_FREE < free_lo - 1e-3 else free_lo - 1.0
    lo_unk = 0.0 if free_lo <= 0.0 <= occ_lo else 0.5 * (free_lo + occ_lo)
    return lo_occ, lo_free, lo_unk


def _pin(lo: NDArray[np.float32], want: NDArray[np.int8], occ_t: float, free_t: float) -> NDArray[np.float32]:
    """Nudge float32 log-odds so the grid's tri-state view equals ``want`` exactly.

    Needed only at the thresholds themselves, where float32 rounding of the
    log-odds could flip the strict comparisons.
    """
    g = OccupancyGrid(lo, 1.0, occupied_thresh=occ_t, free_thresh=free_t)
    bad = g.states() != want
    if not bad.any():
        return lo
    lo_occ, lo_free, lo_unk = _state_logodds(occ_t, free_t)
    fix = np.where(want == OCCUPIED, lo_occ, np.where(want == UNKNOWN, lo_unk, lo_free))
    lo = lo.copy()
    lo[bad] = fix[bad].astype(np.float32)
    return lo


def _decode(pix: NDArray[Any], maxval: int, meta: MapMeta) -> tuple[NDArray[np.float32], NDArray[np.int8]]:
    """(log-odds, tri-state) of image pixels (top row first) per the YAML's mode."""
    occ_t, free_t = meta.occupied_thresh, meta.free_thresh
    shade, opaque = _shade_alpha(pix, maxval, meta.mode == "trinary")
    occ = shade if meta.negate else 1.0 - shade
    states = np.full(shade.shape, UNKNOWN, np.int8)
    lo_occ, lo_free, lo_unk = _state_logodds(occ_t, free_t)
    if meta.mode == "raw":
        pct = np.round(shade * 255.0)
        known = (pct >= 0) & (pct <= 100)
        p = np.clip(pct / 100.0, _P_EPS, 1.0 - _P_EPS)
        lo = np.where(known, np.log(p / (1.0 - p)), lo_unk)
        g = OccupancyGrid(lo, 1.0, occupied_thresh=occ_t, free_thresh=free_t)
        states = g.states()
        return g.logodds, states
    states[occ > occ_t] = OCCUPIED
    states[occ < free_t] = 0
    if meta.mode == "trinary":
        lo = np.full(shade.shape, lo_unk, np.float32)
        lo[states == OCCUPIED] = lo_occ
        lo[states == 0] = lo_free
        return _pin(lo, states, occ_t, free_t), states
    p = np.clip(occ, _P_EPS, 1.0 - _P_EPS)
    lo64 = np.log(p / (1.0 - p))
    if opaque is not None:
        states[~opaque] = UNKNOWN
        lo64[~opaque] = lo_unk
    return _pin(lo64.astype(np.float32), states, occ_t, free_t), states


def _decode_levels(pix: NDArray[Any], maxval: int, meta: MapMeta
                   ) -> tuple[NDArray[np.float32], NDArray[np.int8]]:
    """:func:`_decode` of a grey trinary image, through tables of its ``maxval + 1``
    levels: every value there is a function of the pixel's level alone (divisions,
    comparisons, constants), so looking the levels up gives the same arrays as
    decoding every pixel, several times faster on a large map."""
    levels = np.arange(maxval + 1, dtype=pix.dtype)[None, :]
    lo, states = _decode(levels, maxval, meta)
    return lo[0][pix], states[0][pix]


def read_map(yaml_path: str | Path, *, image: str | Path | None = None,
             require_known: bool = False) -> OccupancyGrid:
    """Read a ROS map_server map (YAML + image) into an :class:`OccupancyGrid`.

    Parameters
    ----------
    yaml_path
        The map's YAML file; its ``image`` is relative to the YAML's folder
        unless absolute.
    image
        Read this image instead of the YAML's ``image`` entry.
    require_known
        Reject a map with no occupied or free cell.

    Returns
    -------
    OccupancyGrid
        Row 0 is the bottom row of the image; thresholds from the YAML.

    Raises
    ------
    MapFormatError
        Naming the file and the problem (missing image, bad key, empty map, ...).
    """
    path = Path(yaml_path)
    meta = read_map_meta(path, image=image)
    pix, maxval = read_image(meta.image, path)
    if pix.shape[0] == 0 or pix.shape[1] == 0:
        raise MapFormatError(f"image {meta.image} has no cells ({pix.shape[1]} x {pix.shape[0]})", path)
    if pix.ndim == 2 and meta.mode == "trinary" and pix.dtype in (np.uint8, np.uint16):
        # Bottom row first straight away: the tables' lookups are the grid's arrays.
        lo, states = _decode_levels(pix[::-1], maxval, meta)
    else:
        lo, states = _decode(pix, maxval, meta)
        lo, states = np.flipud(lo), np.flipud(states)
    if require_known and not (states != UNKNOWN).any():
        raise MapFormatError(f"map has no known (occupied or free) cell in {meta.image}", path)
    return OccupancyGrid(lo, meta.resolution, meta.origin,
                         occupied_thresh=meta.occupied_thresh, free_thresh=meta.free_thresh)


# -- writing --------------------------------------------------------------------
def _yaml_float(v: float) -> str:
    """A float that both yaml-cpp and PyYAML (YAML 1.1: needs a '.') read back exactly."""
    s = repr(float(v))
    if "e" in s and "." not in s:
        mant, exp = s.split("e")
        s = f"{mant}.0e{exp}"
    if "e" in s and s.split("e")[1][0] not in "+-":
        mant, exp = s.split("e")
        s = f"{mant}e+{exp}"
    return s


def _pixels_for(grid: OccupancyGrid, mode: str) -> NDArray[np.uint8]:
    """8-bit pixels (row 0 = bottom) whose decoding gives ``grid``'s tri-state view."""
    want = grid.states()
    meta = MapMeta(Path(), grid.resolution, grid.origin, mode, False,
                   grid.occupied_thresh, grid.free_thresh)
    # -1 (no level for a state) only for states absent from the grid (write_map checks).
    fallback = tuple(max(v, 0) for v in _trinary_pixels(grid.occupied_thresh, grid.free_thresh, mode))
    if mode == "trinary":
        v = np.full(want.shape, fallback[2], np.uint8)
        v[want == OCCUPIED] = fallback[0]
        v[want == 0] = fallback[1]
        return v
    p = 1.0 / (1.0 + np.exp(-grid.logodds.astype(np.float64)))
    lo_unk = np.float32(_state_logodds(grid.occupied_thresh, grid.free_thresh)[2])
    unknown = grid.logodds == lo_unk
    x = 255.0 * (1.0 - p) if mode == "scale" else 100.0 * p
    v = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    if mode == "raw":
        v[unknown] = 255
    # Rounding may move a cell lying near a threshold across it: try the other
    # rounding, then the state's canonical pixel.
    for alt in (np.clip(np.where(np.rint(x) > x, np.floor(x), np.ceil(x)), 0, 255).astype(np.uint8), None):
        bad = _decode(v, 255, meta)[1] != want
        if mode == "raw":
            bad &= ~unknown
        if not bad.any():
            break
        if alt is None:
            canon = np.where(want == OCCUPIED, fallback[0], np.where(want == 0, fallback[1], fallback[2]))
            v[bad] = canon[bad].astype(np.uint8)
        else:
            v[bad] = alt[bad]
    return v


def _trinary_pixels(occ_t: float, free_t: float, mode: str) -> tuple[int, int, int]:
    """Grey levels decoding to occupied / free / unknown under the thresholds.

    map_saver's 0 / 254 / 205 when they work (always, for sane thresholds).
    """
    meta = MapMeta(Path(), 1.0, Rigid2D(), mode, False, occ_t, free_t)
    levels = np.arange(256, dtype=np.uint8)[None, :]
    states = _decode(levels, 255, meta)[1][0]
    if mode == "raw":
        order: tuple[tuple[int, ...], ...] = ((100,), (0,), (255,))
    else:
        order = ((_PIX_OCC,), (_PIX_FREE, 255), (_PIX_UNKNOWN,))
    out = []
    for state, prefs in zip((OCCUPIED, 0, UNKNOWN), order, strict=True):
        ok = [v for v in prefs if states[v] == state]
        if not ok:
            cands = np.flatnonzero(states == state)
            if cands.size == 0:
                out.append(-1)
                continue
            ok = [int(cands[cands.size // 2])]
        out.append(int(ok[0]))
    return out[0], out[1], out[2]


def write_map(grid: OccupancyGrid, yaml_path: str | Path, *, mode: str = "trinary",
              image_format: str = "pgm") -> Path:
    """Write ``grid`` as NAME.yaml + NAME.pgm (or .png) that ROS map_server reads.

    Parameters
    ----------
    grid
        The map. Its thresholds and origin go into the YAML (``negate: 0``).
    yaml_path
        Where to write the YAML (missing folders are created); the image goes next
        to it with the same stem.
    mode
        ``"trinary"`` (map_saver's 0 / 254 / 205), ``"scale"`` (the probability as
        grey level) or ``"raw"`` (occupancy percent as the pixel value, 255 unknown).
    image_format
        ``"pgm"`` (P5) or ``"png"``. In scale mode only PNG can mark never-seen
        cells (log-odds exactly unknown) as unknown, through transparency, as Nav2's
        saver does; in a PGM they are written as p = 0.5.

    Returns
    -------
    Path
        The YAML's path.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if image_format not in ("pgm", "png"):
        raise ValueError(f"image_format must be 'pgm' or 'png', got {image_format!r}")
    if grid.shape[0] == 0 or grid.shape[1] == 0:
        raise MapFormatError("cannot write a map with no cells", yaml_path)
    path = Path(yaml_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img_path = path.with_suffix("." + image_format)
    levels = _trinary_pixels(grid.occupied_thresh, grid.free_thresh, mode)
    present = np.isin((OCCUPIED, 0, UNKNOWN), grid.states())
    for state, level, there in zip(("occupied", "free", "unknown"), levels, present, strict=True):
        if there and level < 0:
            raise MapFormatError(
                f"thresholds free {grid.free_thresh} / occupied {grid.occupied_thresh} leave no "
                f"grey level that reads back as {state}", path)
    v = np.flipud(_pixels_for(grid, mode))
    if image_format == "pgm":
        img_path.write_bytes(write_pgm(v, comment=f"CREATOR: remmerg {grid.resolution:.3f} m/pix"))
    else:
        img: NDArray[np.uint8] = v
        if mode == "scale":
            lo_unk = np.float32(_state_logodds(grid.occupied_thresh, grid.free_thresh)[2])
            alpha = np.where(np.flipud(grid.logodds) == lo_unk, 0, 255).astype(np.uint8)
            img = np.dstack([v, v, v, alpha])
        if not cv2.imwrite(str(img_path), img):
            raise MapFormatError(f"cannot write image {img_path}", path)
    o = grid.origin
    path.write_text(
        f"image: {img_path.name}\n"
        f"mode: {mode}\n"
        f"resolution: {_yaml_float(grid.resolution)}\n"
        f"origin: [{_yaml_float(o.x)}, {_yaml_float(o.y)}, {_yaml_float(o.yaw)}]\n"
        f"negate: 0\n"
        f"occupied_thresh: {_yaml_float(grid.occupied_thresh)}\n"
        f"free_thresh: {_yaml_float(grid.free_thresh)}\n",
        encoding="utf-8",
    )
    return path


# -- ROS messages -----------------------------------------------------------------
def to_ros_occupancy(grid: OccupancyGrid, *, mode: str = "trinary") -> NDArray[np.int8]:
    """``nav_msgs/OccupancyGrid`` data (row 0 = bottom, as the grid): -1 / 0..100.

    ``mode="trinary"`` gives 100 / 0 / -1 from the tri-state view (what Nav2's
    trinary map server publishes); ``"probability"`` gives ``round(100 p)`` for
    every cell except never-seen ones (log-odds exactly unknown), which get -1.
    """
    if mode == "trinary":
        return grid.states()
    if mode != "probability":
        raise ValueError(f"mode must be 'trinary' or 'probability', got {mode!r}")
    lo_unk = np.float32(_state_logodds(grid.occupied_thresh, grid.free_thresh)[2])
    pct = np.rint(100.0 / (1.0 + np.exp(-grid.logodds.astype(np.float64))))
    return np.where(grid.logodds == lo_unk, -1, pct).astype(np.int8)


def from_ros_occupancy(data: ArrayLike, resolution: float, origin: Rigid2D | None = None, *,
                       occupied_thresh: float = DEFAULT_OCCUPIED_THRESH,
                       free_thresh: float = DEFAULT_FREE_THRESH) -> OccupancyGrid:
    """A grid from ``nav_msgs/OccupancyGrid`` data shaped (rows, cols), row 0 = bottom.

    -1 is unknown; 0..100 is the occupancy probability in percent, kept as log-odds
    (so 100 / 0 land occupied / free under any thresholds but 1 / 0).
    """
    d = np.asarray(data)
    if d.ndim != 2:
        raise MapFormatError(f"occupancy data must be 2-D (rows, cols), got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.integer):
        raise MapFormatError(f"occupancy data must be integers, got dtype {d.dtype}")
    if ((d < -1) | (d > 100)).any():
        raise MapFormatError("occupancy data must lie in -1..100")
    lo_unk = _state_logodds(occupied_thresh, free_thresh)[2]
    p = np.clip(d.astype(np.float64) / 100.0, _P_EPS, 1.0 - _P_EPS)
    lo = np.where(d < 0, lo_unk, np.log(p / (1.0 - p)))
    return OccupancyGrid(lo, resolution, origin, occupied_thresh=occupied_thresh,
                         free_thresh=free_thresh)

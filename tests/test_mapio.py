"""ROS map files: semantics of every mode, orientation, round trips, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.errors import MapFormatError
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from remmerg.maps.mapio import (
    from_ros_occupancy,
    map_id,
    read_map,
    read_map_meta,
    to_ros_occupancy,
    write_map,
)
from remmerg.maps.pnm import read_pnm, write_pgm
from remmerg.maps.transform import Rigid2D

SHARED_MAPS = sorted((Path(__file__).resolve().parents[2] / "shared" / "maps").glob("*/*.yaml"))


def _yaml(path: Path, image: str, **kw: object) -> Path:
    doc = {"image": image, "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196}
    doc.update(kw)
    doc = {k: v for k, v in doc.items() if v is not None}
    path.write_text(yaml.safe_dump(doc))
    return path


def _pgm_row(tmp_path: Path, levels: list[int], **kw: object) -> Path:
    """A one-row P5 map with the given grey levels."""
    (tmp_path / "row.pgm").write_bytes(write_pgm(np.array([levels], np.uint8)))
    return _yaml(tmp_path / "row.yaml", "row.pgm", **kw)


# -- the maps we develop with ----------------------------------------------------
@pytest.mark.skipif(not SHARED_MAPS, reason="shared development maps not present")
@pytest.mark.parametrize("yaml_path", SHARED_MAPS, ids=lambda p: p.stem)
def test_reads_every_shared_map(yaml_path: Path) -> None:
    g = read_map(yaml_path, require_known=True)
    meta = read_map_meta(yaml_path)
    img = cv2.imread(str(meta.image), cv2.IMREAD_UNCHANGED)
    assert g.shape == img.shape[:2]
    assert g.resolution == meta.resolution and g.origin == meta.origin
    assert g.known_count() > 0 and (g.states() == OCCUPIED).any()


# -- semantics of the modes ------------------------------------------------------
def test_trinary_thresholds_follow_nav2(tmp_path: Path) -> None:
    # occ = 1 - v/255: 0 -> 1.0, 89 -> 0.6510 (> 0.65), 90 -> 0.6471, 204 -> 0.2,
    # 205 -> 0.19608 (not < 0.196: unknown), 254 -> 0.0039, 255 -> 0.
    g = read_map(_pgm_row(tmp_path, [0, 89, 90, 204, 205, 254, 255]))
    assert g.states()[0].tolist() == [OCCUPIED, OCCUPIED, UNKNOWN, UNKNOWN, UNKNOWN, FREE, FREE]


def test_negate_swaps_black_and_white(tmp_path: Path) -> None:
    # negate: occ = v/255: 0 -> 0 free, 50 -> 0.196 (unknown), 166 -> 0.651 occupied.
    g = read_map(_pgm_row(tmp_path, [0, 49, 50, 166, 255], negate=1))
    assert g.states()[0].tolist() == [FREE, FREE, UNKNOWN, OCCUPIED, OCCUPIED]


def test_scale_keeps_probabilities(tmp_path: Path) -> None:
    levels = [0, 60, 128, 200, 255]
    g = read_map(_pgm_row(tmp_path, levels, mode="scale"))
    p = np.clip(1.0 - np.array(levels) / 255.0, 1e-6, 1 - 1e-6)
    np.testing.assert_allclose(g.logodds[0], np.log(p / (1 - p)), rtol=1e-6, atol=1e-6)
    assert g.states()[0].tolist() == [OCCUPIED, OCCUPIED, UNKNOWN, UNKNOWN, FREE]


def test_raw_reads_percent(tmp_path: Path) -> None:
    # Raw: the pixel value is the occupancy percent; > 100 is unknown.
    g = read_map(_pgm_row(tmp_path, [0, 10, 50, 100, 101, 255], mode="raw"))
    assert g.states()[0].tolist() == [FREE, FREE, UNKNOWN, OCCUPIED, UNKNOWN, UNKNOWN]
    np.testing.assert_allclose(g.probabilities()[0, 1:3], [0.10, 0.50], atol=1e-6)


def test_png_colour_and_alpha(tmp_path: Path) -> None:
    # RGB averaged: (0, 0, 255) -> shade 1/3 -> occ 0.667 occupied; (255, 255, 0) ->
    # occ 0.333 unknown. Gray+alpha in trinary averages alpha as Nav2 does:
    # (254, 254, 254, alpha 0) -> shade 190.5/255 -> occ 0.253 unknown.
    bgr = np.array([[[255, 0, 0], [0, 255, 255], [254, 254, 254]]], np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    g = read_map(_yaml(tmp_path / "c.yaml", "c.png"))
    assert g.states()[0].tolist() == [OCCUPIED, UNKNOWN, FREE]
    bgra = np.array([[[254, 254, 254, 0], [254, 254, 254, 255], [0, 0, 0, 255]]], np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    assert read_map(_yaml(tmp_path / "a.yaml", "a.png")).states()[0].tolist() == [UNKNOWN, FREE, OCCUPIED]
    # Scale mode: a transparent pixel is unknown, whatever its grey level.
    g = read_map(_yaml(tmp_path / "s.yaml", "a.png", mode="scale"))
    assert g.states()[0].tolist() == [UNKNOWN, FREE, OCCUPIED]
    cv2.imwrite(str(tmp_path / "l.png"), np.array([[0, 128, 254]], np.uint8))
    assert read_map(_yaml(tmp_path / "l.yaml", "l.png")).states()[0].tolist() == [OCCUPIED, UNKNOWN, FREE]


def test_ascii_and_16_bit_pgm_match_p5(tmp_path: Path) -> None:
    levels = np.array([[0, 80, 200], [254, 255, 128]], np.uint8)  # not at a threshold
    (tmp_path / "a.pgm").write_bytes(write_pgm(levels))
    (tmp_path / "b.pgm").write_bytes(write_pgm(levels, ascii=True))
    wide = (levels.astype(np.uint32) * 257).astype(np.uint16)  # same shades at maxval 65535
    (tmp_path / "c.pgm").write_bytes(write_pgm(wide))
    odd = np.rint(levels / 255.0 * 1000).astype(np.uint16)  # maxval 1000, ASCII
    (tmp_path / "d.pgm").write_bytes(write_pgm(odd, ascii=True, maxval=1000))
    ref = read_map(_yaml(tmp_path / "a.yaml", "a.pgm")).states()
    for name in "bcd":
        g = read_map(_yaml(tmp_path / f"{name}.yaml", f"{name}.pgm"))
        assert (g.states() == ref).all(), name


def test_colour_ppm_is_averaged(tmp_path: Path) -> None:
    # P6 (binary) and P3 (ASCII) colour: mean of R, G, B. (0, 0, 255) -> occ 0.667.
    rgb = bytes([0, 0, 255, 255, 255, 0, 254, 254, 254])
    (tmp_path / "c.ppm").write_bytes(b"P6\n3 1\n255\n" + rgb)
    (tmp_path / "d.ppm").write_bytes(b"P3\n3 1\n255\n" + " ".join(map(str, rgb)).encode())
    for name in "cd":
        g = read_map(_yaml(tmp_path / f"{name}.yaml", f"{name}.ppm"))
        assert g.states()[0].tolist() == [OCCUPIED, UNKNOWN, FREE]


def test_write_creates_folders(tmp_path: Path) -> None:
    g = OccupancyGrid.from_states(np.array([[OCCUPIED]], np.int8), 0.1)
    p = write_map(g, tmp_path / "fleet" / "final" / "r1.yaml")
    assert read_map(p).states().tolist() == [[OCCUPIED]]


def test_pnm_codec_round_trip_and_comments() -> None:
    a = np.arange(12, dtype=np.uint8).reshape(3, 4)
    for ascii_ in (False, True):
        back, maxval = read_pnm(write_pgm(a, ascii=ascii_, comment="hello"))
        assert maxval == 255 and back.dtype == np.uint8 and (back == a).all()
    data = b"P2\n# a comment\n2 # width\n1\n# more\n9\n3 9\n"
    back, maxval = read_pnm(data)
    assert maxval == 9 and back.tolist() == [[3, 9]]
    ours = cv2.imdecode(np.frombuffer(write_pgm(a), np.uint8), cv2.IMREAD_UNCHANGED)
    assert (ours == a).all()  # our P5 is a normal PGM for other readers


# -- orientation -------------------------------------------------------------------
def test_orientation_ros_convention(tmp_path: Path) -> None:
    # A 4-row x 3-col image with one black pixel in its LAST file line, last
    # column: the file's last line is the map's bottom row (row 0), so the obstacle
    # is cell (row 0, col 2). Its centre, in cell units, is (x, y) = (2.5, 0.5);
    # at 0.5 m/cell and origin (1, 2, 0) that is world (1 + 1.25, 2 + 0.25).
    pix = np.full((4, 3), 254, np.uint8)
    pix[3, 2] = 0
    (tmp_path / "o.pgm").write_bytes(write_pgm(pix))
    g = read_map(_yaml(tmp_path / "o.yaml", "o.pgm", resolution=0.5, origin=[1.0, 2.0, 0.0]))
    occ = np.argwhere(g.states() == OCCUPIED).tolist()
    assert occ == [[0, 2]]
    np.testing.assert_allclose(g.lattice.cell_to_world(0, 2), [2.25, 2.25])
    assert g.lattice.world_to_cell([[2.25, 2.25]]).tolist() == [[0, 2]]
    # With yaw = +90 deg the local offset (1.25, 0.25) turns into (-0.25, 1.25):
    # the obstacle lands at world (1 - 0.25, 2 + 1.25).
    g = read_map(_yaml(tmp_path / "r.yaml", "o.pgm", resolution=0.5, origin=[1.0, 2.0, math.pi / 2]))
    np.testing.assert_allclose(g.lattice.cell_to_world(0, 2), [0.75, 3.25], atol=1e-12)
    assert g.lattice.world_to_cell([[0.75, 3.25]]).tolist() == [[0, 2]]


def test_fixture_map_bottom_row_first(tmp_map) -> None:
    s = np.full((3, 5), FREE, np.int8)
    s[0, 0] = OCCUPIED  # bottom-left
    g = read_map(tmp_map(s, origin=(0.0, 0.0, 0.0), resolution=1.0))
    assert (g.states() == s).all()
    assert g.lattice.world_to_cell([[0.5, 0.5]]).tolist() == [[0, 0]]


# -- round trips -------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.tuples(st.integers(1, 9), st.integers(1, 9)),
    free_t=st.floats(0.0, 0.5),
    gap=st.floats(0.01, 0.5),
    mode=st.sampled_from(["trinary", "scale", "raw"]),
    fmt=st.sampled_from(["pgm", "png"]),
    origin=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-3.14, 3.14)),
)
def test_round_trip_every_mode(tmp_path_factory, seed, shape, free_t, gap, mode, fmt, origin) -> None:
    rng = np.random.default_rng(seed)
    lo = rng.normal(0, 3, shape).astype(np.float32)
    lo[rng.random(shape) < 0.2] = 0.0
    g = OccupancyGrid(lo, 0.05, Rigid2D(*origin), occupied_thresh=min(free_t + gap, 1.0),
                      free_thresh=free_t)
    d = tmp_path_factory.mktemp("rt")
    g1 = read_map(write_map(g, d / "a.yaml", mode=mode, image_format=fmt))
    assert (g1.states() == g.states()).all()
    assert g1.origin == g.origin and g1.resolution == g.resolution
    assert (g1.occupied_thresh, g1.free_thresh) == (g.occupied_thresh, g.free_thresh)
    g2 = read_map(write_map(g1, d / "b.yaml", mode=mode, image_format=fmt))
    assert (g2.logodds == g1.logodds).all()  # exact on the file's quantisation


def test_written_files_are_map_saver_style(tmp_path: Path) -> None:
    s = np.array([[OCCUPIED, FREE], [UNKNOWN, FREE]], np.int8)
    g = OccupancyGrid.from_states(s, 1e-5, Rigid2D(-8.0, 1e-7, 0.25))
    path = write_map(g, tmp_path / "m.yaml")
    assert path == tmp_path / "m.yaml" and (tmp_path / "m.pgm").is_file()
    doc = yaml.safe_load(path.read_text())
    assert doc["image"] == "m.pgm" and doc["mode"] == "trinary" and doc["negate"] == 0
    assert isinstance(doc["resolution"], float) and doc["resolution"] == 1e-5
    assert doc["origin"] == [-8.0, 1e-7, 0.25]
    pix, maxval = read_pnm((tmp_path / "m.pgm").read_bytes())
    assert maxval == 255 and pix.tolist() == [[205, 254], [0, 254]]  # top row first


def test_map_id_is_the_yaml_stem() -> None:
    assert map_id("/some/where/robot_3.yaml") == "robot_3"


# -- where the image is --------------------------------------------------------------
def test_image_override_absolute_and_fallback(tmp_path: Path, tmp_map) -> None:
    s = np.array([[OCCUPIED, FREE]], np.int8)
    src = tmp_map(s, name="robot")
    img = src.with_suffix(".pgm")
    y = _yaml(tmp_path / "abs.yaml", str(img.resolve()))
    assert (read_map(y).states() == s).all()
    y = _yaml(tmp_path / "robot2.yaml", "nowhere.pgm")
    assert (read_map(y, image=img).states() == s).all()
    # An absolute path from another machine: fall back to the YAML's stem.
    y = _yaml(tmp_path / "robot.yaml", "/home/someone/maps/robot.pgm")
    assert (read_map(y).states() == s).all()
    with pytest.raises(MapFormatError, match=r"robot2\.yaml: image 'nowhere\.pgm' not found"):
        read_map(tmp_path / "robot2.yaml")


# -- bad input ---------------------------------------------------------------------
BAD_YAMLS = {
    "no_resolution": ({"resolution": None}, r"missing key 'resolution'"),
    "zero_resolution": ({"resolution": 0}, r"'resolution' must be positive"),
    "negative_resolution": ({"resolution": -0.05}, r"'resolution' must be positive"),
    "nan_resolution": ({"resolution": float("nan")}, r"'resolution' must be finite"),
    "text_resolution": ({"resolution": "fine"}, r"'resolution' must be a number"),
    "inf_origin": ({"origin": [0.0, float("inf"), 0.0]}, r"'origin' must be finite"),
    "short_origin": ({"origin": [0.0, 0.0]}, r"'origin' must be a list \[x, y, yaw\]"),
    "occ_above_one": ({"occupied_thresh": 1.5}, r"thresholds must satisfy"),
    "free_above_occ": ({"free_thresh": 0.7}, r"thresholds must satisfy"),
    "bad_mode": ({"mode": "fuzzy"}, r"'mode' must be one of"),
    "bad_negate": ({"negate": 3}, r"'negate' must be 0 or 1"),
    "no_image": ({"image": None}, r"missing or empty key 'image'"),
    "missing_image": ({"image": "gone.pgm"}, r"image 'gone\.pgm' not found"),
}


@pytest.mark.parametrize("case", sorted(BAD_YAMLS))
def test_bad_yaml_names_file_and_problem(tmp_path: Path, case: str) -> None:
    (tmp_path / "ok.pgm").write_bytes(write_pgm(np.array([[0, 254]], np.uint8)))
    changes, problem = BAD_YAMLS[case]
    rest = {k: v for k, v in changes.items() if k != "image"}
    y = _yaml(tmp_path / f"{case}.yaml", changes.get("image", "ok.pgm"), **rest)  # None drops a key
    with pytest.raises(MapFormatError, match=problem) as info:
        read_map(y)
    assert str(y) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("text, problem", [
    ("image: [unclosed\n", r"not valid YAML"),
    ("- just\n- a list\n", r"not a map YAML"),
    ("", r"not a map YAML"),
])
def test_not_a_map_yaml(tmp_path: Path, text: str, problem: str) -> None:
    y = tmp_path / "bad.yaml"
    y.write_text(text)
    with pytest.raises(MapFormatError, match=problem):
        read_map(y)
    with pytest.raises(MapFormatError, match=r"map YAML not found"):
        read_map(tmp_path / "absent.yaml")


@pytest.mark.parametrize("data, problem", [
    (b"P5\n4 4\n255\n\x00\x00", r"image data holds 2 values, header says 4 x 4"),
    (b"P2\n2 2\n255\n1 2 3\n", r"image data holds 3 values"),
    (b"P2\n2 1\n9\n1 12\n", r"pixel value 12 exceeds maxval 9"),
    (b"P4\n8 1\n\x00", r"expected P2, P3, P5 or P6"),
    (b"P5\n3", r"truncated or malformed PNM header"),
    (b"P5\n0 3\n255\n", r"has no cells"),
    (b"\x89PNG garbage", r"cannot decode image"),
])
def test_bad_image(tmp_path: Path, data: bytes, problem: str) -> None:
    suffix = ".png" if data.startswith(b"\x89") else ".pgm"
    (tmp_path / f"img{suffix}").write_bytes(data)
    y = _yaml(tmp_path / "m.yaml", f"img{suffix}")
    with pytest.raises(MapFormatError, match=problem) as info:
        read_map(y)
    assert str(y) in str(info.value)


def test_map_without_known_cells_when_required(tmp_path: Path, tmp_map) -> None:
    y = tmp_map(np.full((3, 3), UNKNOWN, np.int8))
    assert read_map(y).known_count() == 0
    with pytest.raises(MapFormatError, match=r"no known \(occupied or free\) cell"):
        read_map(y, require_known=True)


# -- ROS messages -----------------------------------------------------------------
def test_ros_occupancy_interop() -> None:
    data = np.array([[-1, 0, 100], [30, 70, 45]], np.int8)
    g = from_ros_occupancy(data, 0.1, Rigid2D(1.0, 2.0, 0.0))
    # 0.30 lies between free_thresh 0.196 and occupied_thresh 0.65 -> unknown; 0.70 occupied.
    assert g.states().tolist() == [[UNKNOWN, FREE, OCCUPIED], [UNKNOWN, OCCUPIED, UNKNOWN]]
    assert to_ros_occupancy(g).tolist() == g.states().tolist()
    assert (to_ros_occupancy(g, mode="probability") == data).all()
    tri = np.array([[-1, 0], [100, 0]], np.int8)
    assert (to_ros_occupancy(from_ros_occupancy(tri, 0.1)) == tri).all()
    with pytest.raises(MapFormatError, match=r"-1\.\.100"):
        from_ros_occupancy(np.array([[101]]), 0.1)

"""The map reader's fast paths give exactly what the general ones give.

``flat_yaml`` (remmerg.maps.flat_yaml) reads the flat YAML form map_server files use without PyYAML (and
must agree with ``yaml.safe_load`` wherever it answers); ``_decode_levels``
decodes grey trinary images through per-level tables (and must give the very
arrays ``_decode`` gives, pixel by pixel).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.maps import mapio
from remmerg.maps.flat_yaml import flat_yaml as _flat_yaml
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.mapio import MapMeta, _decode, _decode_levels, read_map, write_map
from remmerg.maps.transform import Rigid2D


def _same(x: object, y: object) -> bool:
    """Equal values of equal types (floats: same bits, so -0.0 is not 0.0)."""
    if type(x) is not type(y):
        return False
    if isinstance(x, float):
        assert isinstance(y, float)
        return x == y and math.copysign(1.0, x) == math.copysign(1.0, y)
    if isinstance(x, list):
        assert isinstance(y, list)
        return len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y, strict=True))
    if isinstance(x, dict):
        assert isinstance(y, dict)
        return x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    return x == y


# Scalars YAML 1.1 reads in many ways: numbers of every notation, booleans, null,
# dates, quoted text, words, and text that is not a plain scalar at all.
ATOMS = ["0", "-0", "+0", "1", "12", "007", "1.5", "-1.5", "+1.5", "1.", "-0.0", ".5", "1.0e5",
         "1.0e+5", "1.0E-05", "1e-3", "1_000", "0x1F", "0o7", "1:30", "2001-12-14", "yes", "no",
         "On", "off", "y", "n", "true", "False", "null", "~", "NULL", "map.pgm", "a-b",
         "a/b.png", "_x", "willow-full-0.05.pgm", ".inf", "-.inf", ".nan", "a#b", "a #b", "'q'",
         '"q"', "a:b", "a: b", "[1,2]", "", " ", "\u00e9", "1.5 ", "trinary", "<<", "=", "-",
         "0.034800000000000005", "12_3.4"]
KEYS = ["image", "mode", "resolution", "origin", "negate", "yes", "null", "x1", "_k", "1", "a b"]
_item = st.sampled_from(ATOMS)
_list = st.builds(lambda items, sep, open_, close: open_ + sep.join(items) + close,
                  st.lists(_item, max_size=4), st.sampled_from([", ", ",", " , "]),
                  st.sampled_from(["[", "[ "]), st.sampled_from(["]", " ]", "] # c", "],"]))
_entry = st.builds(lambda k, sep, v, tail: k + sep + v + tail, st.sampled_from(KEYS),
                   st.sampled_from([": ", ":  ", ":"]), st.one_of(_item, _list),
                   st.sampled_from(["", " "]))
_other = st.sampled_from(["", "# c", "  # c", "   ", "---", "...", "\t", " k: 1", "k:1", "k:",
                          "%YAML 1.1"])
_text = st.builds(lambda lines, end: "\n".join(lines) + end,
                  st.lists(st.one_of(_entry, _entry, _entry, _other), max_size=7),
                  st.sampled_from(["", "\n"]))


@settings(max_examples=1000, deadline=None)
@given(_text)
def test_flat_yaml_reads_what_pyyaml_reads(text: str) -> None:
    mine = _flat_yaml(text)
    if mine is None:
        return  # left to PyYAML
    assert _same(mine, yaml.safe_load(text)), text


def test_flat_yaml_reads_the_usual_map_files_and_leaves_the_rest() -> None:
    text = ("image: willow-full-0.05.pgm\nmode: trinary\nresolution: 0.05\n"
            "origin: [-50.1, -27.3, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    got = _flat_yaml(text)
    assert got is not None and _same(got, yaml.safe_load(text))
    for other in ("image: a.pgm  # comment\n", "---\nimage: a.pgm\n", "image: 'a.pgm'\n",
                  "origin:\n  - 0.0\n  - 0.0\n  - 0.0\n", "resolution: 5e-2\n", "", "# only\n",
                  "negate: yes\n", "image: 2019.pgm\n"):
        assert _flat_yaml(other) is None, other


def test_shared_maps_take_the_flat_path() -> None:
    maps = sorted((Path(__file__).resolve().parents[2] / "shared" / "maps").glob("*/*.yaml"))
    if not maps:
        pytest.skip("no ../shared/maps")
    for p in maps:
        text = p.read_text(encoding="utf-8")
        got = _flat_yaml(text)
        assert got is not None and _same(got, yaml.safe_load(text)), p


@pytest.mark.parametrize("maxval, dtype", [(255, np.uint8), (100, np.uint8), (65535, np.uint16),
                                           (1000, np.uint16)])
@pytest.mark.parametrize("negate", [False, True])
@pytest.mark.parametrize("thresh", [(0.65, 0.196), (0.5, 0.5 - 1e-9), (1.0, 0.0), (0.9, 0.1)])
def test_decode_levels_equals_decode(maxval: int, dtype: type, negate: bool,
                                     thresh: tuple[float, float]) -> None:
    rng = np.random.default_rng(maxval)
    pix = rng.integers(0, maxval + 1, (37, 53)).astype(dtype)
    pix[0, :4] = (0, maxval, maxval // 2, maxval - 1)
    meta = MapMeta(Path("x.pgm"), 0.05, Rigid2D(), "trinary", negate, *thresh)
    lo, states = _decode(pix, maxval, meta)
    lo2, states2 = _decode_levels(pix, maxval, meta)
    assert lo2.dtype == lo.dtype and states2.dtype == states.dtype
    assert np.array_equal(lo2.view(np.uint32), lo.view(np.uint32))
    assert np.array_equal(states2, states)


def test_read_map_same_grid_as_the_general_decoder(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    g = OccupancyGrid(rng.normal(0, 3, (40, 70)).astype(np.float32), 0.05, Rigid2D(1, 2, 0.3),
                      occupied_thresh=0.7, free_thresh=0.3)
    for mode in ("trinary", "scale", "raw"):
        path = write_map(g, tmp_path / f"m_{mode}.yaml", mode=mode)
        got = read_map(path)
        meta = mapio.read_map_meta(path)
        pix, maxval = mapio.read_image(meta.image, path)
        lo, _ = _decode(pix, maxval, meta)
        assert got.logodds.flags.c_contiguous and got.logodds.flags.owndata
        assert np.array_equal(got.logodds.view(np.uint32), np.flipud(lo).view(np.uint32)), mode
        assert np.array_equal(got.states(), g.states()), mode


def test_reading_a_map_loads_neither_pyyaml_nor_logging(tmp_path: Path) -> None:
    path = write_map(OccupancyGrid(np.ones((20, 30), np.float32) * 3, 0.05), tmp_path / "m.yaml")
    code = ("import sys\nfrom remmerg.maps.mapio import read_map\n"
            f"read_map({str(path)!r})\n"
            "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('yaml', 'logging'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""

"""Wire schemas: round trips, the stated loss, exact tri-state, and rejection of bad input."""

from __future__ import annotations

import math
import zlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from remmerg.codec import keys, wire
from remmerg.codec.wire import (
    MapMessage,
    decode_map,
    decode_tree,
    encode_map,
    encode_tree,
)
from remmerg.errors import WireFormatError
from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D

SUMMARY = {
    "hypotheses": [{"id": "h1", "left": "a", "right": "b", "x": 1.0, "y": -2.0, "yaw": 0.25,
                    "score": 0.97}],
    "roots": ["h1", "c"],
    "rejected": [{"left": "a", "right": "c", "x": 0.5, "y": 0.0, "yaw": 3.0, "score": 0.4}],
    "maps": {"a": {"root": "h1", "x": 0.0, "y": 0.0, "yaw": 0.0},
             "b": {"root": "h1", "x": 1.0, "y": -2.0, "yaw": 0.25},
             "c": {"root": "c", "x": 0.0, "y": 0.0, "yaw": 0.0}},
    "largest": 2,
}


def _grid(seed: int = 0, shape=(60, 80), sigma=3.0) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    lo = rng.normal(0.0, sigma, shape).astype(np.float32)
    lo[rng.random(shape) < 0.3] = 0.0  # unknown patches, as in real maps
    return OccupancyGrid(lo, 0.05, Rigid2D(1.5, -2.0, 0.3))


def _tree(**kw) -> bytes:
    args = dict(fleet="f1", merger_id="m1", epoch=2, version=7, stamp=123.5, summary=SUMMARY,
                map_versions={"a": 3, "b": 1, "c": 9},
                history=[{"left": "a", "right": "c", "attempts": 4}],
                params={"hset": 16, "threshold": 0.95, "merger": "hough"}, alive=["b", "a"],
                events=[{"kind": "accepted", "left": "a", "right": "b", "score": 0.97}],
                stats={"iteration": 12, "malformed": 0})
    args.update(kw)
    return encode_tree(**args)


def test_map_round_trip_keeps_metadata_and_tri_state():
    g = _grid()
    data = encode_map("r1", 5, g, fleet="f1", pose=Rigid2D(1, 2, 0.5), stamp=10.25)
    m = decode_map(data)
    assert isinstance(m, MapMessage)
    assert (m.robot, m.fleet, m.version, m.stamp) == ("r1", "f1", 5, 10.25)
    assert m.grid.shape == g.shape and m.grid.resolution == g.resolution
    assert m.grid.origin.close_to(g.origin, dist=1e-12, angle=1e-12)
    assert m.pose is not None and m.pose.close_to(Rigid2D(1, 2, 0.5), dist=1e-12, angle=1e-12)
    np.testing.assert_array_equal(m.grid.states(), g.states())


def test_map_loss_is_within_half_a_quantum():
    g = _grid(sigma=2.0)
    m = decode_map(encode_map("r1", 0, g, stamp=0.0))
    band = g.occupied_logodds() - g.free_logodds()
    scale = min(float(np.abs(g.logodds).max()) / 127.0, band / 4.0)
    inside = np.abs(g.logodds) <= 127 * scale
    err = np.abs(m.grid.logodds - g.logodds)[inside]
    # half a quantum of rounding, one more where the tri-state was nudged
    assert err.max() <= 1.5 * scale + 1e-6
    assert np.median(err) <= 0.5 * scale + 1e-6


def test_lossless_encoding_is_exact():
    g = _grid(seed=3)
    m = decode_map(encode_map("r1", 0, g, stamp=0.0, lossless=True))
    np.testing.assert_array_equal(m.grid.logodds, g.logodds)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.05, 200.0), st.floats(0.51, 0.99), st.floats(0.01, 0.49))
def test_tri_state_is_exact_for_any_values_and_thresholds(seed, sigma, occ, free):
    rng = np.random.default_rng(seed)
    lo = rng.normal(0.0, sigma, (17, 23)).astype(np.float32)
    # cells right at the thresholds are the hard ones
    lo.flat[:4] = np.float32([math.log(occ / (1 - occ)), math.log(free / (1 - free)), 0.0, 1e4])
    g = OccupancyGrid(lo, 0.1, occupied_thresh=occ, free_thresh=free)
    m = decode_map(encode_map("r", 1, g, stamp=0.0))
    np.testing.assert_array_equal(m.grid.states(), g.states())


def test_empty_and_unknown_maps_round_trip():
    for g in (OccupancyGrid.empty((0, 0), 0.05), OccupancyGrid.empty((10, 12), 0.1)):
        m = decode_map(encode_map("r", 0, g, stamp=0.0))
        assert m.grid.shape == g.shape
        np.testing.assert_array_equal(m.grid.states(), g.states())


def test_unknown_cells_compress_well():
    g = OccupancyGrid.empty((400, 400), 0.05)
    assert len(encode_map("r", 0, g, stamp=0.0)) < 2000


def test_tree_round_trip_and_summary():
    t = decode_tree(_tree())
    assert (t.fleet, t.merger_id, t.epoch, t.version, t.stamp) == ("f1", "m1", 2, 7, 123.5)
    assert t.map_versions == {"a": 3, "b": 1, "c": 9}
    assert t.summary() == SUMMARY
    assert t.history == [{"left": "a", "right": "c", "attempts": 4}]
    assert t.alive == ["a", "b"] and t.params["hset"] == 16 and t.stats["iteration"] == 12
    assert t.events[0]["kind"] == "accepted"


def test_tree_carries_the_merger_of_each_hypothesis_and_why_each_entry_was_rejected():
    hyp = dict(SUMMARY["hypotheses"][0], threshold=0.95, size=2, merger="features")
    rej = dict(SUMMARY["rejected"][0], id="h-9", kind="proposal", iteration=4, merger="hough",
               reason="best candidate 0.400 < threshold 0.950")
    t = decode_tree(_tree(summary=dict(SUMMARY, hypotheses=[hyp], rejected=[rej])))
    assert t.hypotheses == [hyp] and t.rejected == [rej]
    # a tree of an older merger, without these fields, still decodes (schema 1)
    assert decode_tree(_tree()).hypotheses == SUMMARY["hypotheses"]


@pytest.mark.parametrize("where, field, value, match", [
    ("hypotheses", "merger", 3, "merger"),
    ("hypotheses", "merger", "x" * 300, "merger"),
    ("hypotheses", "size", 0, "size"),
    ("hypotheses", "size", 2.5, "size"),
    ("hypotheses", "threshold", float("nan"), "finite"),
    ("hypotheses", "threshold", "high", "threshold"),
    ("rejected", "kind", 1, "kind"),
    ("rejected", "reason", "r" * 5000, "reason"),
    ("rejected", "iteration", -1, "iteration"),
    ("rejected", "iteration", True, "iteration"),
])
def test_bad_optional_tree_fields_are_rejected(where, field, value, match):
    recs = [dict(r, **{field: value}) for r in SUMMARY[where]]
    with pytest.raises(WireFormatError, match=match):
        decode_tree(_repack(TREE, **{where: recs}))


def test_encode_tree_refuses_what_decode_would_drop():
    bad = dict(SUMMARY, hypotheses=[dict(SUMMARY["hypotheses"][0], score=float("nan"))])
    with pytest.raises(WireFormatError, match="finite"):
        _tree(summary=bad)


def _repack(data: bytes, **changes) -> bytes:
    obj = msgpack.unpackb(data, raw=False)
    for k, v in changes.items():
        if v is KeyError:
            del obj[k]
        else:
            obj[k] = v
    return msgpack.packb(obj, use_bin_type=True)


MAP = encode_map("r1", 5, _grid(shape=(8, 9)), fleet="f1", stamp=1.0)
TREE = _tree()


@pytest.mark.parametrize("changes, match", [
    ({"schema": 2}, "schema"),
    ({"schema": True}, "schema"),
    ({"kind": "tree"}, "kind"),
    ({"version": -1}, "version"),
    ({"version": 1.5}, "version"),
    ({"robot": "a/b"}, "robot"),
    ({"robot": KeyError}, "robot"),
    ({"rows": 9}, "size"),
    ({"rows": 5000, "cols": 5000}, "limit"),
    ({"resolution": float("inf")}, "finite"),
    ({"resolution": 0.0}, "grid"),
    ({"origin": [0.0, float("nan"), 0.0]}, "finite"),
    ({"origin": [0.0, 0.0]}, "origin"),
    ({"stamp": "now"}, "stamp"),
    ({"pose": [1, 2, float("inf")]}, "finite"),
    ({"occupied_thresh": 2.0}, "grid"),
    ({"cells": {"enc": "q8z", "scale": 0.0, "data": b""}}, "scale"),
    ({"cells": {"enc": "png", "data": b""}}, "encoding"),
    ({"cells": {"enc": "q8z", "scale": 1.0, "data": b"not zlib"}}, "zlib"),
    ({"cells": {"enc": "q8z", "scale": 1.0, "data": zlib.compress(bytes(1000))}}, "size"),
    ({"cells": {"enc": "f32z", "data": zlib.compress(np.full(72, np.nan, "<f4").tobytes())}},
     "finite"),
    ({"cells": "abc"}, "map"),
])
def test_bad_map_messages_are_rejected(changes, match):
    with pytest.raises(WireFormatError, match=match):
        decode_map(_repack(MAP, **changes))


@pytest.mark.parametrize("changes, match", [
    ({"schema": 0}, "schema"),
    ({"kind": "map"}, "kind"),
    ({"version": "7"}, "version"),
    ({"epoch": -3}, "epoch"),
    ({"merger_id": ""}, "merger_id"),
    ({"map_versions": {"a": -1}}, "map_versions"),
    ({"map_versions": []}, "map_versions"),
    ({"hypotheses": [{"id": "h", "left": "a", "right": "b", "x": 0, "y": 0, "yaw": 0}]}, "score"),
    ({"hypotheses": [{"id": "h", "left": "a", "right": "b", "x": 0, "y": 0, "yaw": 0,
                      "score": float("-inf")}]}, "finite"),
    ({"hypotheses": "h1"}, "list"),
    ({"rejected": [{"left": 1, "right": "b", "x": 0, "y": 0, "yaw": 0, "score": 0}]}, "left"),
    ({"maps": {"a": {"root": "h1", "x": float("nan"), "y": 0, "yaw": 0}}}, "finite"),
    ({"largest": -1}, "largest"),
    ({"history": [{"left": "a", "right": "b"}]}, "attempts"),
    ({"params": {"x": [1, 2]}}, "scalar"),
    ({"events": [{"kind": "x"}] * 500}, "events"),
])
def test_bad_tree_messages_are_rejected(changes, match):
    with pytest.raises(WireFormatError, match=match):
        decode_tree(_repack(TREE, **changes))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_never_escapes_as_another_error(data):
    for decode in (decode_map, decode_tree):
        with pytest.raises(WireFormatError):
            decode(data)


def test_oversize_and_non_bytes_payloads_are_rejected(monkeypatch):
    monkeypatch.setattr(wire, "MAX_MAP_BYTES", 100)
    with pytest.raises(WireFormatError, match="exceeds"):
        decode_map(MAP)
    with pytest.raises(WireFormatError, match="bytes"):
        decode_tree("text")  # type: ignore[arg-type]
    with pytest.raises(WireFormatError, match="map"):
        decode_tree(msgpack.packb([1, 2, 3]))


def test_keys_and_ids():
    assert keys.map_key("f") == "remmerg/f/map/*"
    assert keys.map_key("f", "r1") == "remmerg/f/map/r1"
    assert keys.tree_key("f") == "remmerg/f/tree"
    assert keys.alive_key("f", "robot", "r1") == "remmerg/f/alive/robot/r1"
    assert keys.robot_of_key("remmerg/f/map/r1") == "r1"
    for bad in ("", "a/b", "a*", "$x", "a b", "x" * 200):
        with pytest.raises(ValueError):
            keys.check_chunk(bad)
    with pytest.raises(ValueError):
        encode_map("bad/id", 0, _grid(), stamp=0.0)
    with pytest.raises(ValueError):
        encode_map("r", -1, _grid(), stamp=0.0)

"""Engine state as msgpack: schema, round trip, malformed input, merge-log events."""

from __future__ import annotations

import math

import msgpack
import pytest

from remmerg.codec.state import STATE_SCHEMA, pack_state, state_from_bytes, unpack_state
from remmerg.errors import WireFormatError
from remmerg.global_merging.engine import Engine, EngineParams
from remmerg.global_merging.events import Event
from remmerg.global_merging.tree import PROPOSAL, Hypothesis
from remmerg.local_merging.local_merger import LocalMerger, MergeResult
from remmerg.maps.grid import FREE, OccupancyGrid
from remmerg.maps.transform import Rigid2D


class Nothing(LocalMerger):
    name = "nothing"

    def _propose(self, a, b, options):
        return MergeResult((), "never merges", self.name)


def small_engine() -> Engine:
    eng = Engine(EngineParams(merger="nothing", hset=8, adaptive=True, t_max=2.0), Nothing())
    g = OccupancyGrid.from_states([[FREE] * 20] * 20, 0.05)
    for m in ("r1", "r2", "r3"):
        eng.update_map(m, g, 4)
    h = Hypothesis.make("r1", "r2", Rigid2D(0.5, -0.25, 1.0), 0.97, 0.95, cell=0.05,
                        merger="nothing", versions={"r1": 4, "r2": 4})
    eng.tree.add(h)
    eng.rejected.add(Hypothesis.make(h.id, "r3", Rigid2D(1.0, 2.0, -0.5), 0.4, 0.948, cell=0.05),
                     kind=PROPOSAL, iteration=1, reason="test")
    eng.history.record(h.id, "r3", "sig")
    eng.t_lok = 0.125
    eng.iterate()
    return eng


def test_round_trip_restores_everything_but_the_cells():
    eng = small_engine()
    blob = pack_state(eng)
    back = unpack_state(blob, Nothing())
    assert back.to_state() == eng.to_state()
    assert back.summary() == eng.summary()
    assert back.params == eng.params and back.t_lok == eng.t_lok is not None
    assert back.map_versions() == {"r1": 4, "r2": 4, "r3": 4}
    assert back.missing_maps() == ["r1", "r2", "r3"]
    assert [e.line() for e in back.log] == [e.line() for e in eng.log]
    assert pack_state(back) == blob


def test_the_state_carries_its_schema_and_no_cells():
    state = msgpack.unpackb(pack_state(small_engine()))
    assert state["schema"] == STATE_SCHEMA
    assert len(pack_state(small_engine())) < 20_000


@pytest.mark.parametrize("blob, match", [
    (b"\xc1", "not valid msgpack"),
    (msgpack.packb([1, 2]), "must be a map"),
    (msgpack.packb({"schema": 99}), "schema 99"),
    (msgpack.packb({"schema": STATE_SCHEMA, "params": {}}), "malformed"),
])
def test_malformed_states_raise_wire_format_error(blob, match):
    with pytest.raises(WireFormatError, match=match):
        unpack_state(blob, Nothing())


def test_inconsistent_state_is_refused():
    state = small_engine().to_state()
    state["map_versions"].pop("r3")
    with pytest.raises(WireFormatError, match="differ"):
        Engine.from_state(state, Nothing())
    assert state_from_bytes(pack_state(small_engine()))["schema"] == STATE_SCHEMA


def test_events_round_trip_and_read_as_one_line():
    ev = Event("accept", 7, "r1", "h-0123456789", "h-aaaaaaaaaa", Rigid2D(1.5, -2.0, math.pi / 2),
               0.9712, 0.95, "score 0.971 >= 0.950", "hough")
    assert Event.from_dict(ev.to_dict()) == ev
    line = ev.line()
    assert "\n" not in line
    assert line.startswith("[  7] accept   r1 + h-0123456789 -> h-aaaaaaaaaa")
    assert "(1.50, -2.00, 90.0 deg)" in line and "score 0.971 (threshold 0.950)" in line
    assert Event("map", 1, "r1", reason="new map").line() == "[  1] map      r1 : new map"
    with pytest.raises(ValueError, match="unknown event kind"):
        Event("nope", 1)


@pytest.mark.parametrize("through", [{"h-1": ["r0"]}, {"h-1": "r0r1"}, {"h-1": [1, 2]},
                                     ["h-1", "r0", "r1"], {"h-1": ["r0", "r1", "r2"]}])
def test_a_malformed_pair_a_hypothesis_was_accepted_through_is_refused(through):
    state = small_engine().to_state()
    state["through"] = through
    with pytest.raises(WireFormatError, match="malformed"):
        unpack_state(msgpack.packb(state), Nothing())

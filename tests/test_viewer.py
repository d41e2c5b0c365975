"""Unit tests of the viewer: page model, rendering from tree + local maps, HTTP/SSE serving.

Messages go through the real wire codec (encode -> bytes -> Viewer.submit), and
the real renderer; no Zenoh here (tests/integration/test_viewer_browser.py has it).
"""

from __future__ import annotations

import http.client
import json
import math
import threading
import time

import cv2
import numpy as np
import pytest
from remmerg.tools.benchmarks.viewer import encode_tree_dict, synthetic_fleet
from remmerg.tools.viewer import Viewer, _finish_snapshot, main, make_server
from remmerg.tools.viewer_model import (
    COLOURS,
    ViewerModel,
    colourize,
    crop_known,
    rejected_rows,
    short_reason,
    tree_nodes,
)
from remmerg.tools.viewer_snapshot import snapshot_image, write_snapshot

from remmerg.codec.wire import encode_map
from remmerg.maps.grid import OCCUPIED, OccupancyGrid
from remmerg.maps.render import render_roots
from remmerg.maps.transform import Rigid2D

FLEET = "default"


@pytest.fixture(scope="module")
def fleet():
    maps, tree, poses = synthetic_fleet(5, 120, seed=3, roots=2)
    return maps, tree, poses


def _send_maps(v: Viewer, maps, poses, only=None, version=1):
    for r, g in maps.items():
        if only is None or r in only:
            v.submit("map", f"remmerg/{FLEET}/map/{r}",
                     encode_map(r, version, g, fleet=FLEET, pose=poses[r], stamp=time.time()))


def _send_tree(v: Viewer, tree, **change):
    v.submit("tree", f"remmerg/{FLEET}/tree", encode_tree_dict({**tree, **change}))


def _decoded(v: Viewer, root: str) -> np.ndarray:
    png = v.model.root_picture(root)
    assert png is not None
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def _expected(tree, maps, root):
    grid = render_roots(tree, maps)[root]
    return colourize(crop_known(grid))


def test_colourize_puts_row_zero_at_the_bottom():
    states = np.full((3, 4), -1, np.int8)
    states[0, 0] = OCCUPIED
    states[2, 3] = 0
    img = colourize(OccupancyGrid.from_states(states, 0.1))
    assert tuple(img[2, 0][::-1]) == COLOURS["occupied"]  # bottom-left on screen
    assert tuple(img[0, 3][::-1]) == COLOURS["free"]
    assert tuple(img[1, 1][::-1]) == COLOURS["unknown"]


def test_crop_known_keeps_known_cells_in_place():
    states = np.full((100, 120), -1, np.int8)
    states[40:50, 30:70] = 0
    states[45, 35] = OCCUPIED
    g = OccupancyGrid.from_states(states, 0.1, Rigid2D(1.0, 2.0, 0.3))
    c = crop_known(g)
    assert c.shape == (10 + 8, 40 + 8) and c.known_count() == g.known_count()
    # the occupied cell's centre is at the same world point in both lattices
    want = g.lattice.cell_to_world(45, 35)
    rc = c.lattice.world_to_cell(want[None])[0]
    assert c.states()[rc[0], rc[1]] == OCCUPIED
    empty = OccupancyGrid.empty((5, 5), 0.1)
    assert crop_known(empty) is empty


def test_global_maps_are_rebuilt_from_tree_and_local_maps(fleet):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses)
    _send_tree(v, tree)
    assert v.pump(0.01)
    page = json.loads(v.page_json)
    assert [r["id"] for r in page["roots"]] == sorted(tree["roots"], key=lambda r: -sum(
        1 for p in tree["maps"].values() if p["root"] == r))
    assert page["tree"]["version"] == tree["version"]
    for root in tree["roots"]:
        got, want = _decoded(v, root), _expected(tree, maps, root)
        assert got.shape == want.shape
        assert np.array_equal(got, want)  # lossless PNG of exactly render_roots' map
    assert all(r["complete"] for r in page["roots"])
    assert {r["id"] for r in page["robots"]} == set(maps)
    assert all("marker" in r for r in page["robots"])


def test_tree_with_missing_map_is_partial_then_completed(fleet):
    maps, tree, poses = fleet
    big_root = max(tree["roots"], key=lambda r: sum(p["root"] == r for p in tree["maps"].values()))
    late = [m for m, p in tree["maps"].items() if p["root"] == big_root][-1]
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_tree(v, tree)
    _send_maps(v, maps, poses, only=set(maps) - {late})
    v.pump(0.01)
    page = json.loads(v.page_json)
    root = next(r for r in page["roots"] if r["id"] == big_root)
    assert root["missing"] == [late] and not root["complete"] and page["missing"] == [late]
    present = {k: g for k, g in maps.items() if k != late}
    assert np.array_equal(_decoded(v, big_root), _expected(tree, present, big_root))
    _send_maps(v, maps, poses, only={late})
    assert v.pump(0.01)
    page = json.loads(v.page_json)
    assert page["missing"] == [] and all(r["complete"] for r in page["roots"])
    assert np.array_equal(_decoded(v, big_root), _expected(tree, maps, big_root))


def test_malformed_messages_are_counted_and_change_nothing(fleet):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses)
    _send_tree(v, tree)
    v.pump(0.01)
    before = {r: v.model.root_picture(r) for r in tree["roots"]}
    r1 = next(iter(maps))
    good = encode_map(r1, 9, maps[r1], fleet=FLEET, stamp=1.0)
    bad = [("map", f"remmerg/{FLEET}/map/{r1}", b"\x00garbage"),
           ("tree", f"remmerg/{FLEET}/tree", b"\x93\x01\x02"),
           ("map", f"remmerg/{FLEET}/map/other", good),  # robot name does not match its key
           ("map", f"remmerg/{FLEET}/map/{r1}", encode_map(r1, 10, maps[r1], fleet="elsewhere", stamp=1.0)),
           ("tree", f"remmerg/{FLEET}/tree", encode_tree_dict({**tree, "fleet": "elsewhere", "version": 99}))]
    for _ in range(3):
        for kind, key, payload in bad:
            v.submit(kind, key, payload)
        v.pump(0.01)  # one burst per pump: newest per key is decoded, each one counted
    page = json.loads(v.page_json)
    assert page["n_malformed"] >= 3 * 3
    assert page["tree"]["version"] == tree["version"]
    assert v.model.maps[r1].version == 1
    assert {r: v.model.root_picture(r) for r in tree["roots"]} == before
    assert page["last_malformed"]


def test_a_flood_in_one_burst_is_counted_message_by_message(fleet):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses, version=1)
    v.pump(0.01)
    r1 = next(iter(maps))
    key = f"remmerg/{FLEET}/map/{r1}"
    good = encode_map(r1, 7, maps[r1], fleet=FLEET, stamp=1.0)
    flood = [b"\x00garbage", b"\xc1" * 50, b"\x93\x01\x02"] * 100
    for payload in flood[:150] + [good] + flood[150:]:  # the newest message is garbage
        v.submit("map", key, payload)
    v.submit("tree", f"remmerg/{FLEET}/tree", b"\x00")
    v.pump(0.01)  # one burst
    assert v.model.malformed[key] == len(flood) and v.model.malformed[f"remmerg/{FLEET}/tree"] == 1
    assert v.model.maps[r1].version == 7  # garbage after a valid map does not mask it


def test_only_newer_versions_are_taken(fleet):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses, version=5)
    _send_tree(v, tree, version=7)
    v.pump(0.01)
    _send_tree(v, tree, version=6, roots=[])
    r1 = next(iter(maps))
    v.submit("map", f"remmerg/{FLEET}/map/{r1}", encode_map(r1, 4, maps[r1].with_logodds(
        np.zeros(maps[r1].shape)), fleet=FLEET, stamp=1.0))
    v.pump(0.01)
    assert v.model.tree["version"] == 7 and v.model.maps[r1].version == 5
    _send_tree(v, tree, version=8, rejected=[{"left": "r1", "right": "r2", "x": 0.5, "y": 0.0,
                                              "yaw": 0.2, "score": 0.41}])
    assert v.pump(0.01)
    page = json.loads(v.page_json)
    assert page["tree"]["version"] == 8
    assert [(r["left"], r["right"]) for r in page["rejected"]] == [("r1", "r2")]


def test_tree_nodes_nest_hypotheses_largest_first():
    tree = {"roots": ["m9", "h2"], "hypotheses": [
        {"id": "h1", "left": "a", "right": "b", "x": 1.0, "y": 0.0, "yaw": 0.0, "score": 0.97},
        {"id": "h2", "left": "h1", "right": "c", "x": 0.0, "y": 2.0, "yaw": 0.5, "score": 0.96}]}
    nodes = tree_nodes(tree)
    assert [n["id"] for n in nodes] == ["h2", "m9"]
    h2 = nodes[0]
    assert h2["maps"] == 3 and h2["score"] == 0.96
    assert [k["id"] for k in h2["children"]] == ["h1", "c"]
    assert [k["id"] for k in h2["children"][0]["children"]] == ["a", "b"]
    assert h2["children"][0]["children"][0]["kind"] == "map"


def test_tree_and_rejected_list_show_merger_and_reason():
    tree = {"roots": ["h1"], "hypotheses": [
        {"id": "h1", "left": "a", "right": "b", "x": 1.0, "y": 0.0, "yaw": 0.0, "score": 0.97,
         "threshold": 0.95, "size": 2, "merger": "features"}],
        "rejected": [
            {"left": "a", "right": "c", "x": 0.0, "y": 0.0, "yaw": 0.0, "score": 0.0,
             "kind": "proposal", "reason": "best candidate 0.000 < threshold 0.950"},
            {"left": "b", "right": "c", "x": 2.0, "y": 1.0, "yaw": 0.1, "score": 0.81,
             "kind": "proposal", "reason": "best candidate 0.810 < threshold 0.950"},
            {"left": "a", "right": "b", "x": 0.0, "y": 0.0, "yaw": 0.0, "score": 0.6}]}
    node = tree_nodes(tree)[0]
    assert (node["merger"], node["size"], node["threshold"]) == ("features", 2, 0.95)
    rows = rejected_rows(tree["rejected"])
    assert [(r["left"], r["right"]) for r in rows] == [("a", "b"), ("b", "c"), ("a", "c")]
    assert [r["note"] for r in rows] == ["", "0.810 < 0.950", "0.000 < 0.950"]
    assert [r["no_overlap"] for r in rows] == [False, False, True]
    long = short_reason("ambiguous: best distinct rival 0.951 within 0.050; " * 4, width=40)
    assert len(long) == 40 and long.startswith("ambiguous: rival 0.951") and long.endswith("\u2026")


def test_pose_marker_lands_on_the_robot_cell():
    states = np.full((50, 80), 0, np.int8)
    grid = OccupancyGrid.from_states(states, 0.1, Rigid2D(-2.0, 1.0, 0.0))
    v = Viewer(ViewerModel(), fleet=FLEET)
    pose = Rigid2D(-2.0 + 0.1 * 30.5, 1.0 + 0.1 * 10.5, math.pi / 2)  # centre of cell (10, 30)
    v.submit("map", f"remmerg/{FLEET}/map/r1", encode_map("r1", 1, grid, fleet=FLEET, pose=pose, stamp=0.0))
    v.pump(0.01)
    m = json.loads(v.page_json)["robots"][0]["marker"]
    assert m["x"] == pytest.approx(30.5) and m["y"] == pytest.approx(50 - 10.5)
    assert m["heading"] == pytest.approx(-90.0)  # facing +y: up on screen


def _get(port: int, path: str) -> tuple[int, dict[str, str], bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", path)
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, dict(r.getheaders()), body


def test_http_page_images_and_server_sent_updates(fleet):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses)
    _send_tree(v, tree)
    v.pump(0.01)
    srv = make_server(v, "127.0.0.1", 0)
    port = srv.server_address[1]
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        status, _, html = _get(port, "/")
        assert status == 200 and b'"version": 1' in html and b"__INITIAL_STATE__" not in html
        page = json.loads(_get(port, "/api/state")[2])
        img = page["roots"][0]["image"]
        status, headers, png = _get(port, f"/img/{img}")
        assert status == 200 and headers["Content-Type"] == "image/png"
        assert png == v.model.root_picture(page["roots"][0]["id"])
        assert _get(port, "/img/nope.png")[0] == 404
        assert _get(port, "/static/app.js")[0] == 200 and _get(port, "/static/../viewer.py")[0] == 404
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("GET", "/events")
        r = c.getresponse()
        first = _sse_event(r)
        assert first["tree"]["version"] == 1
        _send_tree(v, tree, version=2)
        v.pump(0.01)
        assert _sse_event(r)["tree"]["version"] == 2
        c.close()
    finally:
        v.stop()
        srv.shutdown()
        srv.server_close()
        th.join(5)


def _sse_event(resp) -> dict:
    data = b""
    while True:
        line = resp.fp.readline()
        assert line, "event stream closed"
        if line.startswith(b"data: "):
            data = line[6:]
        elif line == b"\n" and data:
            return json.loads(data)


def test_snapshot_shows_every_root(fleet, tmp_path):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses)
    _send_tree(v, tree)
    v.pump(0.01)
    img = snapshot_image(v.model)
    biggest = _decoded(v, json.loads(v.page_json)["roots"][0]["id"])
    assert img.shape[0] >= biggest.shape[0] and img.shape[1] > biggest.shape[1]
    out = write_snapshot(v.model, tmp_path / "snap.png")
    back = cv2.imread(str(out))
    assert back.shape == img.shape
    occ = np.array(COLOURS["occupied"][::-1], np.uint8)
    assert (back == occ).all(axis=2).sum() >= (biggest == occ).all(axis=2).sum() // 4


def test_bad_usage_exits_2(capsys):
    assert main(["--timeout", "-1"]) == 2
    assert "timeout" in capsys.readouterr().err


def test_snapshot_exit_status(fleet, tmp_path, capsys):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    assert _finish_snapshot(v.model, tmp_path / "none.png") == 1  # no tree: nothing to show
    assert "no tree" in capsys.readouterr().err and not (tmp_path / "none.png").exists()
    _send_tree(v, tree)
    _send_maps(v, maps, poses, only={"r1", "r2"})
    v.pump(0.01)
    assert _finish_snapshot(v.model, tmp_path / "part.png") == 0  # partial: written, warned
    assert "without" in capsys.readouterr().err and (tmp_path / "part.png").stat().st_size > 0


def test_superseded_pictures_stay_served_a_while(fleet, monkeypatch):
    import remmerg.tools.viewer_model as vm

    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses)
    _send_tree(v, tree)
    v.pump(0.01)
    r1 = next(iter(maps))
    first = next(r for r in json.loads(v.page_json)["robots"] if r["id"] == r1)["image"]
    _send_maps(v, maps, poses, only={r1}, version=2)
    v.pump(0.01)
    second = next(r for r in json.loads(v.page_json)["robots"] if r["id"] == r1)["image"]
    assert second != first and v.model.image(first) is not None  # a slow page still gets it
    monkeypatch.setattr(vm, "RETAIN_S", -1.0)
    _send_maps(v, maps, poses, only={r1}, version=3)
    v.pump(0.01)
    assert v.model.image(first) is None and v.model.image(second) is None
    third = next(r for r in json.loads(v.page_json)["robots"] if r["id"] == r1)["image"]
    assert v.model.image(third) is not None


def test_lower_version_from_another_merger_only_once_the_first_is_gone(fleet):
    _, tree, _ = fleet
    m = ViewerModel()
    m.set_alive("merger", "a", True)
    assert m.set_tree({**tree, "merger_id": "a", "version": 10})
    assert not m.set_tree({**tree, "merger_id": "b", "version": 3})  # a stand-by's echo
    m.set_alive("merger", "a", False)
    assert not m.set_tree({**tree, "merger_id": "a", "version": 9})
    assert m.set_tree({**tree, "merger_id": "b", "version": 4})  # a restarted without state
    assert m.tree["merger_id"] == "b"


def test_a_wild_transform_is_refused_not_rendered(fleet):
    maps, tree, poses = fleet
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_maps(v, maps, poses)
    wild = {k: dict(p) for k, p in tree["maps"].items()}
    far = next(m for m, p in wild.items() if p["root"] == tree["roots"][0] and (p["x"] or p["y"]))
    wild[far]["x"] = 1.0e6  # 20 million cells away at 0.05 m/cell
    _send_tree(v, tree, maps=wild)
    v.pump(0.01)
    page = json.loads(v.page_json)
    bad = next(r for r in page["roots"] if r["id"] == tree["roots"][0])
    assert "not rendered" in bad["error"] and page["errors"]
    assert all("image" in r for r in page["roots"] if r["id"] != bad["id"])  # the others are shown


def test_the_page_says_why_two_roots_stay_apart():
    # The merger publishes its recent events in the tree (items as JSON text, as
    # node/merge_service.py does). The page keeps, for every two roots apart, the
    # closest refusal of the latest iteration between their maps; refusals of items
    # the tree no longer holds, inside one root, or malformed are left out.
    tree = {"version": 1, "fleet": FLEET, "merger_id": "m1", "epoch": 1,
            "map_versions": {"a": 1, "b": 1, "c": 1, "d": 1}, "rejected": [],
            "roots": ["h1", "c", "d"], "largest": 2,
            "hypotheses": [{"id": "h1", "left": "a", "right": "b", "x": 1.0, "y": 0.0, "yaw": 0.0,
                            "score": 0.97}],
            "maps": {"a": {"root": "h1", "x": 0.0, "y": 0.0, "yaw": 0.0},
                     "b": {"root": "h1", "x": 1.0, "y": 0.0, "yaw": 0.0},
                     "c": {"root": "c", "x": 0.0, "y": 0.0, "yaw": 0.0},
                     "d": {"root": "d", "x": 0.0, "y": 0.0, "yaw": 0.0}},
            "events": [
                {"kind": "fail", "iteration": 3, "items": '["a", "c"]', "score": 0.99,
                 "reason": "early: best candidate 0.990 on smaller maps"},
                {"kind": "fail", "iteration": 7, "items": '["h1", "c"]', "score": 0.968,
                 "reason": "ambiguous: best distinct rival 0.962 within 0.050"},
                {"kind": "fail", "iteration": 7, "items": '["b", "c"]', "score": 0.93,
                 "reason": "best candidate 0.930 < threshold 0.950"},
                {"kind": "fail", "iteration": 8, "items": '["h-gone", "d"]', "score": 0.99,
                 "reason": "a deleted hypothesis"},
                {"kind": "fail", "iteration": 8, "items": '["a", "b"]', "score": 0.99,
                 "reason": "inside one root"},
                {"kind": "fail", "iteration": 9, "items": 5, "score": "x", "reason": "hostile"},
                {"kind": "fail", "iteration": 9, "items": "[not json", "score": 0.9},
                {"kind": "accept", "iteration": 9, "items": '["c", "d"]', "score": 0.99}]}
    v = Viewer(ViewerModel(), fleet=FLEET)
    _send_tree(v, tree)
    v.pump(0.01)
    page = json.loads(v.page_json)
    assert [(r["left"], r["right"], r["score"]) for r in page["apart"]] == [("h1", "c", 0.968)]
    assert page["apart"][0]["note"] == "ambiguous: rival 0.962 within 0.050"

"""Benchmark of the viewer: time from a new tree version to an updated page, bytes per update.

``tools/bench viewer [--robots 16] [--cells 1000] [--repeat 3]`` builds a synthetic
fleet (a procedural office world cut into overlapping, rotated robot maps), feeds
the viewer's main loop a tree message and the maps exactly as they come off the
wire (encoded with :mod:`remmerg.codec.wire`), then times new tree versions:

* ``new tree, same maps`` – a version that only changes the rejected list: the
  global maps are cached, only the page state is rebuilt;
* ``new tree, moved merge`` – one hypothesis changes: that root is re-rendered;
* ``one map update`` – one robot publishes a new map version: its thumbnail and
  its root are re-rendered;
* ``cold start`` – first tree with all maps: everything rendered and encoded.

Also usable as a library: :func:`synthetic_fleet` gives maps, a tree dict and
poses for tests.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import Any

import cv2
import numpy as np

from remmerg.maps.grid import LOGODDS_FREE, LOGODDS_OCCUPIED, Lattice, OccupancyGrid, warp_grid
from remmerg.maps.transform import Rigid2D

__all__ = ["synthetic_world", "synthetic_fleet", "encode_tree_dict", "main"]


def synthetic_world(cells: int, *, seed: int = 0, resolution: float = 0.05) -> OccupancyGrid:
    """A procedural office: rooms on a jittered grid, doors, a few boxes; unknown outside."""
    rng = np.random.default_rng(seed)
    lo = np.full((cells, cells), LOGODDS_FREE, np.float32)
    wall = np.zeros((cells, cells), np.uint8)
    step = max(40, cells // 8)
    for pos in range(0, cells, step):
        p = int(min(cells - 3, pos + rng.integers(-step // 6, step // 6 + 1))) if pos else 0
        cv2.line(wall, (p, 0), (p, cells - 1), 1, 2)
        cv2.line(wall, (0, p), (cells - 1, p), 1, 2)
    for _ in range(cells // 4):  # doors
        x, y = (int(v) for v in rng.integers(0, cells, 2))
        cv2.circle(wall, (x, y), int(rng.integers(6, 14)), 0, -1)
    for _ in range(cells // 25):  # furniture
        x, y = (int(v) for v in rng.integers(0, cells - 20, 2))
        w, h = (int(v) for v in rng.integers(4, 16, 2))
        cv2.rectangle(wall, (x, y), (x + w, y + h), 1, 2)
    cv2.rectangle(wall, (0, 0), (cells - 1, cells - 1), 1, 3)
    lo[wall > 0] = LOGODDS_OCCUPIED
    return OccupancyGrid(lo, resolution)


def synthetic_fleet(n_robots: int = 4, cells: int = 200, *, seed: int = 0, roots: int = 1,
                    ) -> tuple[dict[str, OccupancyGrid], dict[str, Any], dict[str, Rigid2D]]:
    """Overlapping, rotated robot maps of one world, the true tree, and robot poses.

    Returns ``(maps, tree, robot_poses)``: each map is a ``cells`` x ``cells``
    window of the world in the robot's own frame; ``tree`` is a tree-message dict
    (hypotheses chained with the true transforms, split into ``roots`` roots);
    ``robot_poses`` gives a pose per robot in its own map frame.
    """
    rng = np.random.default_rng(seed)
    side = int(cells * 1.7)
    world = synthetic_world(side, seed=seed)
    res = world.resolution
    names = [f"r{i + 1}" for i in range(n_robots)]
    truth: dict[str, Rigid2D] = {}
    maps: dict[str, OccupancyGrid] = {}
    half = Rigid2D(-0.5 * cells * res, -0.5 * cells * res, 0.0)
    for i, name in enumerate(names):
        # windows on a ring around the world's centre: neighbours overlap by about half
        a = 2 * math.pi * i / n_robots + float(rng.uniform(-0.2, 0.2))
        radius = 0.32 * cells * res * (1.0 if i % 2 == 0 else 0.6)
        cx = 0.5 * side * res + radius * math.cos(a)
        cy = 0.5 * side * res + radius * math.sin(a)
        yaw = float(rng.uniform(-math.pi, math.pi))
        # the robot frame's origin sits at its window's corner, rotated about the centre
        truth[name] = Rigid2D(cx, cy, yaw) @ half
        maps[name] = warp_grid(world, truth[name].inverse(), Lattice((cells, cells), res))
    groups = np.array_split(np.arange(n_robots), max(1, min(roots, n_robots)))
    hyps: list[dict[str, Any]] = []
    root_ids: list[str] = []
    poses: dict[str, dict[str, Any]] = {}
    for g in groups:
        members = [names[i] for i in g]
        item, first = members[0], members[0]
        for m in members[1:]:
            t = truth[first].inverse() @ truth[m]
            hid = f"h{len(hyps) + 1}"
            hyps.append({"id": hid, "left": item, "right": m, "score": 0.97, **t.as_dict()})
            item = hid
        root_ids.append(item)
        for m in members:
            poses[m] = {"root": item, **(truth[first].inverse() @ truth[m]).as_dict()}
    tree = {"schema": 1, "fleet": "default", "merger_id": "bench", "epoch": 1, "version": 1,
            "map_versions": {n: 1 for n in names}, "hypotheses": hyps, "roots": root_ids,
            "rejected": [], "history": [], "params": {}, "maps": poses,
            "largest": max(len(g) for g in groups), "events": []}
    robot_poses = {n: Rigid2D(0.5 * cells * res, 0.5 * cells * res, 0.3 * i) for i, n in enumerate(names)}
    return maps, tree, robot_poses


class _Bench:
    """The timed scenarios. Messages are encoded before the clock starts: encoding is the
    sender's cost; the viewer's is decode + apply + render + encode the page."""

    def __init__(self, robots: int, cells: int, max_pixels: int) -> None:
        from remmerg.codec.wire import encode_map

        self.encode_map = encode_map
        self.maps, self.tree, self.poses = synthetic_fleet(robots, cells, seed=1)
        self.max_pixels = max_pixels
        self.version = {"tree": 1, **{r: 1 for r in self.maps}}
        self.wire_maps = {r: self._map_bytes(r) for r in self.maps}
        self.viewer = self._new_viewer()

    def _new_viewer(self) -> Any:
        from remmerg.tools.viewer import Viewer
        from remmerg.tools.viewer_model import ViewerModel

        return Viewer(ViewerModel(max_pixels=self.max_pixels))

    def _map_bytes(self, r: str) -> bytes:
        return self.encode_map(r, self.version[r], self.maps[r], fleet="default", pose=self.poses[r],
                               stamp=time.time())

    def tree_bytes(self, **change: Any) -> bytes:
        self.version["tree"] += 1
        return encode_tree_dict({**self.tree, **change, "version": self.version["tree"]})

    def timed(self, prepare: Any, repeat: int) -> tuple[float, float, int]:
        """``prepare()`` returns the messages to queue; the clock covers queue -> page ready."""
        ts = []
        for _ in range(repeat):
            msgs = prepare()
            t0 = time.perf_counter()
            for kind, key, data in msgs:
                self.viewer.submit(kind, key, data)
            self.viewer.pump(0)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts), min(ts), self.viewer.last_update_bytes

    def cold(self) -> list[tuple[str, str, bytes]]:
        self.viewer = self._new_viewer()
        return [("map", f"remmerg/default/map/{r}", b) for r, b in self.wire_maps.items()] + \
            [("tree", "remmerg/default/tree", self.tree_bytes())]

    def same_maps(self) -> list[tuple[str, str, bytes]]:
        rej = [{"left": "r1", "right": "r2", "x": 1.0, "y": 2.0, "yaw": 0.1, "score": 0.4}]
        return [("tree", "remmerg/default/tree", self.tree_bytes(rejected=rej * self.version["tree"]))]

    def moved_maps(self) -> dict[str, dict[str, Any]]:
        maps_d = {k: dict(v) for k, v in self.tree["maps"].items()}
        maps_d[list(self.maps)[-1]]["x"] += 0.05 * self.version["tree"]
        return maps_d

    def moved(self) -> list[tuple[str, str, bytes]]:
        return [("tree", "remmerg/default/tree", self.tree_bytes(maps=self.moved_maps()))]

    def map_update(self) -> list[tuple[str, str, bytes]]:
        r = list(self.maps)[0]
        self.version[r] += 1
        return [("map", f"remmerg/default/map/{r}", self._map_bytes(r))]


def main(argv: list[str] | None = None) -> int:
    """Print a table of update latencies and bytes per update."""
    p = argparse.ArgumentParser(prog="tools/bench viewer", description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--cells", type=int, default=1000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--max-pixels", type=int, default=2048)
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    b = _Bench(a.robots, a.cells, a.max_pixels)
    print(f"fleet: {a.robots} robots x {a.cells}^2 cells (built in {time.perf_counter() - t0:.1f} s)")
    rows = [("cold start (all maps + tree)", *b.timed(b.cold, a.repeat)),
            ("new tree, same maps and poses", *b.timed(b.same_maps, a.repeat)),
            ("new tree, one map's pose changed", *b.timed(b.moved, a.repeat)),
            ("one robot's new map version", *b.timed(b.map_update, a.repeat))]
    page = b.viewer.model.page()["roots"][0]
    rows.append(("over HTTP: pose change -> SSE + PNG fetched", *_http_round(b, a.repeat)))
    print(f"{'update':<46} {'median s':>9} {'min s':>8} {'bytes/update':>13}")
    for name, med, best, nbytes in rows:
        print(f"{name:<46} {med:9.3f} {best:8.3f} {nbytes:13,d}")
    print(f"page state JSON alone: {len(b.viewer.page_json):,d} bytes; global map picture "
          f"{page.get('width')}x{page.get('height')} px")
    return 0


def _http_round(b: _Bench, repeat: int) -> tuple[float, float, int]:
    """Submit a tree whose pose moved; time until an SSE client has the state and the new PNG."""
    import http.client
    import json
    import threading

    from remmerg.tools.viewer import make_server

    viewer = b.viewer
    srv = make_server(viewer, "127.0.0.1", 0)
    port = srv.server_address[1]
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    loop = threading.Thread(target=lambda: [viewer.pump(0.02) for _ in iter(viewer.stopping.is_set, True)],
                            daemon=True)
    loop.start()
    sse = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    sse.request("GET", "/events")
    resp = sse.getresponse()  # keep it referenced: its file closes with it
    stream = resp.fp

    def next_state() -> dict[str, Any]:
        while True:
            line = stream.readline()
            if line.startswith(b"data: "):
                return json.loads(line[6:])

    next_state()
    times, nbytes = [], 0
    for _ in range(repeat):
        msg = b.tree_bytes(maps=b.moved_maps())
        t0 = time.perf_counter()
        viewer.submit("tree", "remmerg/default/tree", msg)
        st = next_state()
        img = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        img.request("GET", "/img/" + st["roots"][0]["image"])
        png = img.getresponse().read()
        img.close()
        times.append(time.perf_counter() - t0)
        nbytes = len(json.dumps(st)) + len(png)
    viewer.stop()
    sse.close()
    srv.shutdown()
    srv.server_close()
    loop.join(5)
    return statistics.median(times), min(times), nbytes


def encode_tree_dict(d: dict[str, Any]) -> bytes:
    """Encode a tree-message dict (as :func:`synthetic_fleet` returns) with the wire module."""
    from remmerg.codec.wire import encode_tree

    return encode_tree(fleet=d["fleet"], merger_id=d["merger_id"], epoch=d["epoch"],
                       version=d["version"], stamp=d.get("stamp", time.time()), summary=d,
                       map_versions=d["map_versions"], history=d.get("history"),
                       params=d.get("params"), events=d.get("events"), stats=d.get("stats"))

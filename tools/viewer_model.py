"""The viewer's page model: latest tree + local maps -> what the page shows.

Pure bookkeeping and rendering, no sockets or threads, so tests drive it
in-process. :class:`ViewerModel` keeps the newest tree message (as a dict with
the keys of the merger's tree message), the newest map of every robot, the
liveliness of every node and the count of malformed messages. :meth:`refresh`
rebuilds each root's global map **from the tree and the local maps** (never
from a merged map shipped by anyone), re-encoding only what changed, and
:meth:`page` returns a JSON-able dict for the browser.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from remmerg.tools.apart import kept_apart, refusals_from_events

from remmerg.maps.grid import OccupancyGrid
from remmerg.maps.transform import Rigid2D

__all__ = ["MapEntry", "ViewerModel", "COLOURS", "SHADES", "colourize", "shade", "crop_known", "png_bytes", "tree_nodes"]

#: Display grey levels of the three cell states (the legend uses the same). Grey, not
#: colour: a one-channel PNG encodes ~3x faster and ~40 % smaller than an RGB one.
SHADES: dict[str, int] = {"occupied": 38, "free": 252, "unknown": 208}
#: The same as RGB triplets.
COLOURS: dict[str, tuple[int, int, int]] = {k: (v, v, v) for k, v in SHADES.items()}

#: Distinct robot colours (RGB, Tableau-like) for pose markers and labels.
ROBOT_PALETTE = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#8c564b",
    "#bcbd22", "#393b79", "#637939", "#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354",
]

#: Superseded pictures stay served this long (s), within this many bytes in all.
RETAIN_S = 30.0
RETAIN_BYTES = 256 * 1024 * 1024

#: Largest global-map canvas rendered (cells): 16k x 16k, 1 GiB of float32.
MAX_CANVAS_CELLS = 16384 * 16384

Renderer = Callable[[dict[str, OccupancyGrid], dict[str, Rigid2D]], OccupancyGrid]


@dataclass(frozen=True)
class MapEntry:
    """The newest local map of one robot, as received."""

    robot: str
    version: int
    grid: OccupancyGrid
    pose: Rigid2D | None = None
    stamp: float = 0.0
    received: float = field(default_factory=time.time)


@dataclass
class _Image:
    """One rendered picture: PNG bytes plus how world points land on its pixels."""

    name: str
    png: bytes
    lattice_origin: Rigid2D
    resolution: float
    rows: int
    cols: int
    scale: float  # displayed pixels per cell

    def pixel(self, pose: Rigid2D) -> dict[str, float]:
        """Where a pose (in the image's world frame) lands, in displayed pixels (y down)."""
        local = self.lattice_origin.inverse() @ pose
        col = local.x / self.resolution
        row = local.y / self.resolution
        # Row 0 is the bottom row, the image's top row is the last one: flip y, and
        # a heading measured counter-clockwise in a y-up frame turns clockwise on screen.
        return {"x": col * self.scale, "y": (self.rows - row) * self.scale,
                "heading": -math.degrees(local.yaw)}

    def size(self) -> tuple[int, int]:
        return (round(self.cols * self.scale), round(self.rows * self.scale))


def shade(grid: OccupancyGrid) -> NDArray[np.uint8]:
    """One-channel image of a grid's tri-state view (:data:`SHADES`), top row first."""
    lo = grid.logodds
    # Same rule as OccupancyGrid.states(): occupied above, free below the thresholds.
    idx = (lo < grid.free_logodds()).view(np.uint8) + 2 * (lo > grid.occupied_logodds()).view(np.uint8)
    lut = np.full(256, SHADES["unknown"], np.uint8)
    lut[1], lut[2] = SHADES["free"], SHADES["occupied"]
    return cv2.LUT(cv2.flip(idx, 0), lut)


def colourize(grid: OccupancyGrid) -> NDArray[np.uint8]:
    """BGR image of a grid's tri-state view, top row first (as displayed)."""
    return cv2.cvtColor(shade(grid), cv2.COLOR_GRAY2BGR)


def crop_known(grid: OccupancyGrid, *, margin: float = 0.04) -> OccupancyGrid:
    """The part of ``grid`` holding its known cells, plus a small margin (all of it if none).

    Canvases cover every placed map's whole lattice, mostly unknown for real maps;
    the page shows what is known. The lattice origin moves with the crop, so poses
    still land on the right pixels.
    """
    box = grid.known_bbox()
    if box is None:
        return grid
    r0, c0, h, w = box
    pad = max(4, round(margin * max(h, w)))
    r0, c0 = max(0, r0 - pad), max(0, c0 - pad)
    r1, c1 = min(grid.shape[0], r0 + h + 2 * pad), min(grid.shape[1], c0 + w + 2 * pad)
    if (r0, c0, r1, c1) == (0, 0, *grid.shape):
        return grid
    lat = grid.lattice.sub(r0, c0, r1 - r0, c1 - c0)
    return OccupancyGrid(grid.logodds[r0:r1, c0:c1], lat.resolution, lat.origin,
                         occupied_thresh=grid.occupied_thresh, free_thresh=grid.free_thresh)


def png_bytes(img: NDArray[np.uint8], *, level: int = 1) -> bytes:
    """PNG encoding (fast compression: maps are mostly flat colour and compress well anyway)."""
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:  # pragma: no cover - cv2 fails only on impossible inputs
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _display(grid: OccupancyGrid, max_pixels: int) -> tuple[NDArray[np.uint8], float]:
    img = shade(grid)
    rows, cols = grid.shape
    big = max(rows, cols, 1)
    if big <= max_pixels:
        return img, 1.0
    scale = max_pixels / big
    size = (max(1, round(cols * scale)), max(1, round(rows * scale)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA), scale


def _check_canvas(maps: Mapping[str, OccupancyGrid], poses: Mapping[str, Rigid2D]) -> None:
    """Refuse a canvas no sane fleet needs (a wild transform would exhaust memory)."""
    res = min(g.resolution for g in maps.values())
    corners = np.concatenate([poses[k].apply(g.lattice.corners_world()) for k, g in maps.items()])
    span = (corners.max(axis=0) - corners.min(axis=0)) / res
    if float(span[0]) * float(span[1]) > MAX_CANVAS_CELLS:
        raise ValueError(f"the tree places its maps {span[0]:.0f} x {span[1]:.0f} cells apart "
                         f"(over {MAX_CANVAS_CELLS:,} cells): not rendered")


def _key(*parts: Any) -> str:
    return hashlib.blake2s(repr(parts).encode(), digest_size=6).hexdigest()


def _pose(d: Mapping[str, Any]) -> Rigid2D:
    return Rigid2D(float(d.get("x", 0.0)), float(d.get("y", 0.0)), float(d.get("yaw", 0.0)))


def tree_nodes(tree: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The hypothesis forest as nested dicts, one per root, largest first.

    Each node: ``{"id", "kind": "hypothesis"|"map", "score", "x", "y", "yaw",
    "maps": n_local_maps, "children": [left, right]}``, plus ``threshold``, ``merger``
    and ``size`` when the tree carries them; a child the tree names but
    does not define is shown as a map leaf (the tree's leaves are local maps).
    """
    hyps = {str(h["id"]): h for h in tree.get("hypotheses", []) if isinstance(h, Mapping) and "id" in h}

    def build(item: str, depth: int) -> dict[str, Any]:
        h = hyps.get(item)
        if h is None or depth > 256:  # a cycle (malformed tree) or absurd depth ends here
            return {"id": item, "kind": "map", "maps": 1, "children": []}
        kids = [build(str(h.get("left")), depth + 1), build(str(h.get("right")), depth + 1)]
        node = {"id": item, "kind": "hypothesis", "children": kids,
                "maps": sum(k["maps"] for k in kids)}
        for k in ("score", "x", "y", "yaw", "threshold", "merger", "size"):
            if k in h:
                node[k] = h[k]
        return node

    roots = [build(str(r), 0) for r in tree.get("roots", [])]
    roots.sort(key=lambda n: (-n["maps"], n["id"]))
    return roots


_SHORTER = [
    (re.compile(r"best candidate ([\d.]+) < threshold ([\d.]+)"), r"\1 < \2"),
    (re.compile(r"score ([\d.]+) < threshold ([\d.]+) on new map data"), r"\1 < \2 on new data"),
    (re.compile(r"best distinct rival"), "rival"),
    (re.compile(r" of the smaller map"), ""),
]


def short_reason(reason: Any, width: int = 64) -> str:
    """A rejection reason in a few words (the page shows the full one on hover)."""
    text = str(reason or "")
    for pat, rep in _SHORTER:
        text = pat.sub(rep, text)
    return text if len(text) <= width else text[:width - 1] + "\u2026"


def rejected_rows(rejected: list[Any], limit: int = 200) -> list[dict[str, Any]]:
    """The rejected list for the page, newest first, each with a short ``note``.

    An entry of score 0 is a proposal whose transform leaves the two maps without
    enough common known cells for EvaLIM (it forces 0 then): evidence of nothing
    but young or far-apart maps, so it is marked ``no_overlap`` (the page dims it).
    """
    out = []
    for r in [r for r in rejected if isinstance(r, Mapping)][-limit:][::-1]:
        row = dict(r)
        # its own row across the panel (app.js): room for two lines of reason
        row["note"] = short_reason(r.get("reason"), width=160)
        score = r.get("score")
        row["no_overlap"] = isinstance(score, int | float) and score <= 0.0
        out.append(row)
    return out


def apart_rows(tree: Mapping[str, Any], log: Any) -> list[dict[str, Any]]:
    """For every two roots kept apart, the closest refused placement between their
    maps in the merge log the page holds (:func:`remmerg.tools.apart.kept_apart`):
    ``{"left", "right", "score", "reason", "note"}``."""
    return [{"left": a, "right": b, "score": r.score, "reason": r.reason,
             "note": short_reason(r.reason, width=160)}
            for a, b, r in kept_apart(tree, refusals_from_events(log, tree))]


class ViewerModel:
    """What the viewer knows and shows; see the module docstring.

    Parameters
    ----------
    render
        ``render(maps, poses) -> OccupancyGrid`` fusing maps placed by poses on one
        canvas (:func:`remmerg.maps.render.render_global`); injectable for tests.
    max_pixels
        Largest displayed side of a picture; bigger maps are downscaled (INTER_AREA).
    log_len
        How many recent merge-log events the page keeps.
    """

    def __init__(self, render: Renderer | None = None, *, fleet: str = "default",
                 max_pixels: int = 2048, log_len: int = 40) -> None:
        if render is None:
            from remmerg.maps.render import render_global

            render = render_global
        self.render = render
        self.fleet = fleet
        self.max_pixels = int(max_pixels)
        self.tree: dict[str, Any] | None = None
        self.maps: dict[str, MapEntry] = {}
        self.alive: dict[str, dict[str, Any]] = {}
        self.malformed: dict[str, int] = {}
        self.last_malformed = ""
        self.log: deque[dict[str, Any]] = deque(maxlen=log_len)
        self.revision = 0
        self.errors: list[str] = []
        self._dirty = True
        self._roots: list[dict[str, Any]] = []
        self._root_images: dict[str, tuple[str, _Image]] = {}  # root -> (content key, image)
        self._map_images: dict[str, tuple[str, _Image]] = {}
        self._store: OrderedDict[str, bytes] = OrderedDict()  # image name -> PNG
        self._retired: dict[str, float] = {}  # superseded image name -> when (monotonic)
        self._page: dict[str, Any] = {}
        self._seen_events: set[str] = set()
        self._colours: dict[str, str] = {}
        self._known: dict[str, tuple[int, int]] = {}
        #: PNG bytes encoded by the last refresh (what a page fetches on that update).
        self.last_image_bytes = 0

    # -- input ----------------------------------------------------------------
    def set_tree(self, tree: Mapping[str, Any]) -> bool:
        """Take a tree message (dict); False when it is not newer than the one held."""
        if self.tree is not None and int(tree.get("version", 0)) <= int(self.tree.get("version", 0)):
            # Versions grow across merger restarts and take-overs (wire contract); the one
            # exception taken: a different merger while the held tree's merger is gone
            # (e.g. a merger restarted without its state).
            held_by = f"merger/{self.tree.get('merger_id')}"
            gone = self.alive.get(held_by, {}).get("alive") is False
            if not (gone and tree.get("merger_id") != self.tree.get("merger_id")):
                return False
        self.tree = dict(tree)
        for ev in tree.get("log") or tree.get("events") or []:
            key = _key(ev)
            if key not in self._seen_events:
                self._seen_events.add(key)
                self.log.appendleft(dict(ev) if isinstance(ev, Mapping) else {"text": str(ev)})
        if len(self._seen_events) > 4096:
            self._seen_events = {_key(e) for e in self.log}
        self._dirty = True
        return True

    def set_map(self, entry: MapEntry) -> bool:
        """Take a robot's map; False when an equal or newer version is held."""
        old = self.maps.get(entry.robot)
        if old is not None and entry.version <= old.version:
            return False
        self.maps[entry.robot] = entry
        self._dirty = True
        return True

    def set_alive(self, role: str, node_id: str, alive: bool) -> None:
        """A liveliness token of ``remmerg/FLEET/alive/ROLE/ID`` appeared or vanished."""
        key = f"{role}/{node_id}"
        prev = self.alive.get(key)
        if prev is not None and prev["alive"] == alive:
            return
        self.alive[key] = {"role": role, "id": node_id, "alive": alive, "since": time.time()}
        self._dirty = True

    def count_malformed(self, key: str, reason: str) -> None:
        """A message on ``key`` could not be decoded: count it, keep the last reason."""
        self.malformed[key] = self.malformed.get(key, 0) + 1
        self.last_malformed = f"{key}: {reason}"[:300]
        self._dirty = True

    # -- derived state --------------------------------------------------------
    def root_members(self) -> dict[str, list[str]]:
        """Root id -> its local map ids, from the tree's ``maps`` poses (tree order)."""
        if self.tree is None:
            return {}
        members: dict[str, list[str]] = {str(r): [] for r in self.tree.get("roots", [])}
        for m, p in (self.tree.get("maps") or {}).items():
            members.setdefault(str(p.get("root", m)), []).append(str(m))
        return members

    def missing(self) -> list[str]:
        """Local maps the tree names that have not arrived yet."""
        return sorted({m for ms in self.root_members().values() for m in ms} - set(self.maps))

    def complete(self) -> bool:
        """A tree is held and every local map it names has arrived."""
        return self.tree is not None and not self.missing()

    def root_picture(self, root: str) -> bytes | None:
        """PNG of a root's global map as last rendered (None before it has any map)."""
        held = self._root_images.get(root)
        return None if held is None else held[1].png

    def image(self, name: str) -> bytes | None:
        """PNG bytes of a picture named on the page (recent ones are kept a while)."""
        return self._store.get(name)

    def _put(self, name: str, png: bytes) -> None:
        self.last_image_bytes += len(png)
        self._store[name] = png
        self._store.move_to_end(name)

    def _retire(self) -> None:
        """Drop superseded pictures RETAIN_S seconds after they stopped being shown.

        A page may fetch a picture a moment after a newer state replaced it (a slow
        browser, a burst of map updates), so superseded ones stay a while; their total
        size is capped too.
        """
        now = time.monotonic()
        current = {img.name for _, img in self._root_images.values()}
        current |= {img.name for _, img in self._map_images.values()}
        for name in self._store:
            if name not in current:
                self._retired.setdefault(name, now)
        self._retired = {n: t for n, t in self._retired.items() if n not in current}
        old_bytes = sum(len(self._store[n]) for n in self._retired)
        for name, t in sorted(self._retired.items(), key=lambda kv: kv[1]):
            if now - t > RETAIN_S or old_bytes > RETAIN_BYTES:
                old_bytes -= len(self._store.pop(name))
                del self._retired[name]

    def _picture(self, kind: str, ident: str, key: str, grid: OccupancyGrid) -> _Image:
        grid = crop_known(grid)
        bgr, scale = _display(grid, self.max_pixels)
        name = f"{kind}-{_key(ident)}-{key}.png"
        img = _Image(name, png_bytes(bgr), grid.origin, grid.resolution, grid.shape[0],
                     grid.shape[1], scale)
        self._put(name, img.png)
        return img

    def _refresh_maps(self) -> None:
        for robot, e in self.maps.items():
            key = _key(e.version, e.grid.shape)
            held = self._map_images.get(robot)
            if held is None or held[0] != key:
                self._map_images[robot] = (key, self._picture("map", robot, key, e.grid))

    def _refresh_root(self, root: str, members: list[str]) -> dict[str, Any]:
        assert self.tree is not None
        poses_all = self.tree.get("maps") or {}
        have = [m for m in members if m in self.maps]
        poses = {m: _pose(poses_all[m]) if m in poses_all else Rigid2D.identity() for m in have}
        key = _key(root, [(m, self.maps[m].version, poses[m].as_dict()) for m in have])
        held = self._root_images.get(root)
        if have and (held is None or held[0] != key):
            placed = {m: self.maps[m].grid for m in have}
            _check_canvas(placed, poses)
            grid = self.render(placed, poses)
            self._root_images[root] = (key, self._picture("root", root, key, grid))
        info: dict[str, Any] = {"id": root, "maps": members, "have": have,
                                "missing": [m for m in members if m not in self.maps],
                                "complete": len(have) == len(members)}
        img = self._root_images.get(root, (None, None))[1] if have else None
        if img is not None:
            w, h = img.size()
            info.update(image=img.name, width=w, height=h, cells=[img.rows, img.cols],
                        resolution=img.resolution,
                        robots=self._markers(img, {m: poses[m] for m in have}))
        return info

    def _markers(self, img: _Image, placed: Mapping[str, Rigid2D]) -> list[dict[str, Any]]:
        """Pose markers of robots whose map message carries a pose, in the image's pixels."""
        out = []
        for m, t in placed.items():
            e = self.maps.get(m)
            if e is not None and e.pose is not None:
                out.append({"robot": m, "colour": self.colour(m), **img.pixel(t @ e.pose)})
        return out

    def _known_cells(self, e: MapEntry) -> int:
        """Known cells of a robot's map, counted once per version (a page rebuild is frequent)."""
        held = self._known.get(e.robot)
        if held is None or held[0] != e.version:
            held = self._known[e.robot] = (e.version, e.grid.known_count())
        return held[1]

    def colour(self, robot: str) -> str:
        """A stable colour per robot: assigned in the order robots are first seen."""
        if robot not in self._colours:
            self._colours[robot] = ROBOT_PALETTE[len(self._colours) % len(ROBOT_PALETTE)]
        return self._colours[robot]

    def refresh(self) -> bool:
        """Rebuild what changed since the last call; True when the page changed."""
        if not self._dirty:
            return False
        self._dirty = False
        self.last_image_bytes = 0
        self._refresh_maps()
        members = self.root_members()
        roots = []
        for root, ms in members.items():
            try:
                roots.append(self._refresh_root(root, ms))
            except Exception as exc:  # noqa: BLE001 - one bad root must not stop the page
                self.errors = (self.errors + [f"render {root}: {exc}"])[-5:]
                roots.append({"id": root, "maps": ms, "have": [], "missing": [], "complete": False,
                              "error": str(exc)})
        for gone in set(self._root_images) - set(members):
            del self._root_images[gone]
        roots.sort(key=lambda r: (-len(r["maps"]), -len(r["have"]), r["id"]))
        self._retire()
        self._roots = roots
        self.revision += 1
        self._page = self._build_page()
        return True

    # -- output ---------------------------------------------------------------
    def _robots(self) -> list[dict[str, Any]]:
        used = (self.tree or {}).get("map_versions") or {}
        alive = {v["id"]: v["alive"] for v in self.alive.values() if v["role"] == "robot"}
        names = sorted(set(self.maps) | set(alive) | {m for ms in self.root_members().values() for m in ms})
        out = []
        for r in names:
            e = self.maps.get(r)
            row: dict[str, Any] = {"id": r, "colour": self.colour(r), "alive": alive.get(r),
                                   "tree_version": used.get(r)}
            if e is not None:
                img = self._map_images[r][1]
                w, h = img.size()
                row.update(version=e.version, cells=list(e.grid.shape), resolution=e.grid.resolution,
                           known=self._known_cells(e), stamp=e.stamp, received=e.received,
                           image=img.name, width=w, height=h)
                if e.pose is not None:
                    row["pose"] = e.pose.as_dict()
                    row["marker"] = img.pixel(e.pose)
            out.append(row)
        return out

    def _build_page(self) -> dict[str, Any]:
        t = self.tree or {}
        rejected = [r for r in t.get("rejected", []) if isinstance(r, Mapping)]
        history = t.get("history")
        attempts = None
        if isinstance(history, Mapping):
            attempts = sum(int(v) for v in history.values() if isinstance(v, int | float))
        elif isinstance(history, list):
            attempts = sum(int(h.get("attempts", 1)) for h in history if isinstance(h, Mapping))
        return {
            "revision": self.revision,
            "fleet": self.fleet,
            "tree": None if self.tree is None else {
                "version": t.get("version"), "epoch": t.get("epoch"),
                "merger_id": t.get("merger_id"), "largest": t.get("largest"),
                "stamp": t.get("stamp"), "n_hypotheses": len(t.get("hypotheses", [])),
                "params": t.get("params"), "attempts": attempts, "stats": t.get("stats"),
            },
            "roots": self._roots,
            "forest": tree_nodes(t) if self.tree is not None else [],
            "rejected": rejected_rows(rejected),
            "apart": apart_rows(t, self.log) if self.tree is not None else [],
            "n_rejected": len(rejected),
            "n_rejected_no_overlap": sum(1 for r in rejected if r.get("score") == 0),
            "log": list(self.log),
            "robots": self._robots(),
            "alive": sorted(self.alive.values(), key=lambda v: (v["role"], v["id"])),
            "malformed": dict(self.malformed),
            "n_malformed": sum(self.malformed.values()),
            "last_malformed": self.last_malformed,
            "missing": self.missing(),
            "errors": list(self.errors),
            "colours": {k: "#{:02x}{:02x}{:02x}".format(*v) for k, v in COLOURS.items()},
        }

    def page(self) -> dict[str, Any]:
        """The JSON-able page state as of the last :meth:`refresh`."""
        if not self._page:
            self.refresh()
        return self._page

"""The viewer as a process on loopback Zenoh, checked through its HTTP API and headless Chromium.

A feed process (this file run as a script) publishes real map and tree messages
(remmerg.codec.wire over node/session.py, with queryables and liveliness tokens,
like the robot and merger nodes do); ``remmerg view`` runs as its own process.
Every expected picture is rebuilt here with ``render_roots`` from the same bytes.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.integration]

FLEET = "vt"
N_ROBOTS, CELLS, SEED = 4, 110, 5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fleet():
    from remmerg.tools.benchmarks.viewer import synthetic_fleet

    maps, tree, poses = synthetic_fleet(N_ROBOTS, CELLS, seed=SEED, roots=2)
    tree = {**tree, "fleet": FLEET, "merger_id": "feed", "stamp": 1.0}
    return maps, tree, poses


#: A rejected entry of score 1.000 (refused by a guard, later deleted): its reason is
#: what a person opens the panel for, and must be on the page in full.
REFUSED = {"left": "r2", "right": "r3", "x": 0.25, "y": 2.0, "yaw": -1.2, "score": 1.0,
           "threshold": 0.95, "kind": "deleted",
           "reason": "ambiguous: best distinct rival 0.990 within 0.05 of 1.000 (half-turn about "
                     "the overlap)"}


def _tree_v2(tree: dict) -> dict:
    """A new version: one more rejected pair, a new merge-log event."""
    rej = {"left": "r1", "right": "r4", "x": 1.5, "y": -0.5, "yaw": 0.4, "score": 0.52,
           "kind": "proposal", "reason": "best candidate 0.520 < threshold 0.950"}
    hyps = [{**h, "merger": "features"} for h in tree["hypotheses"]]
    return {**tree, "version": 2, "rejected": [REFUSED, rej], "hypotheses": hyps,
            "events": [{"kind": "rejected", "left": "r1", "right": "r4", "score": 0.52}]}


# -- the feed process -------------------------------------------------------------
def feed_main(port: int) -> None:
    """Publish on command (stdin JSON lines), answer queries with the latest, hold tokens."""
    from remmerg.node.session import ZenohOptions, open_session, publisher
    from remmerg.tools.benchmarks.viewer import encode_tree_dict

    from remmerg.codec.wire import encode_map

    maps, tree, poses = _fleet()
    latest: dict[str, bytes] = {}
    base = f"remmerg/{FLEET}"
    opts = ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"], connect=[], fleet=FLEET)
    with open_session(opts) as s:
        def answer(key: str):
            return lambda q: latest.get(key) is not None and q.reply(key, latest[key])

        keep = [s.declare_queryable(f"{base}/tree", answer(f"{base}/tree"))]
        for r in maps:
            keep.append(s.declare_queryable(f"{base}/map/{r}", answer(f"{base}/map/{r}")))
            keep.append(s.liveliness().declare_token(f"{base}/alive/robot/{r}"))
        keep.append(s.liveliness().declare_token(f"{base}/alive/merger/feed"))
        pubs: dict[str, object] = {}
        print("ready", flush=True)
        for line in sys.stdin:
            cmd = json.loads(line)
            if cmd["op"] == "map":
                r = cmd["robot"]
                key, data = f"{base}/map/{r}", encode_map(r, cmd["version"], maps[r], fleet=FLEET,
                                                          pose=poses[r], stamp=1.0)
            elif cmd["op"] == "tree":
                key = f"{base}/tree"
                data = encode_tree_dict(tree if cmd["version"] == 1 else _tree_v2(tree))
            else:  # garbage on a key
                key, data = cmd["key"], os.urandom(64)
            if cmd["op"] != "garbage":
                latest[key] = data
            pub = pubs.setdefault(key, publisher(s, key))
            pub.put(data)  # type: ignore[attr-defined]
            print("ok", flush=True)
        del keep


class Feed:
    def __init__(self, port: int) -> None:
        self.proc = subprocess.Popen([sys.executable, __file__, "--feed", str(port)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ready"

    def send(self, **cmd) -> None:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        assert self.proc.stdout.readline().strip() == "ok"

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self.proc.stdout.close()


class ViewerProc:
    def __init__(self, zport: int, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "remmerg.tools.cli", "view", "--fleet", FLEET, "--no-multicast",
             "--listen", "tcp/127.0.0.1:0", "--connect", f"tcp/127.0.0.1:{zport}", "--port", "0", *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.url = ""
        if "--snapshot" not in extra:
            self.url = self.proc.stdout.readline().strip()
            assert self.url.startswith("http://127.0.0.1:"), self.url

    def state(self) -> dict:
        with urllib.request.urlopen(self.url + "api/state", timeout=5) as r:
            return json.loads(r.read())

    def image(self, name: str) -> np.ndarray:
        import cv2

        with urllib.request.urlopen(self.url + "img/" + name, timeout=5) as r:
            return cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)

    def wait_health(self, pred, timeout: float = 30.0) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with urllib.request.urlopen(self.url + "api/health", timeout=5) as r:
                h = json.loads(r.read())
            if pred(h):
                return h
            time.sleep(0.05)
        raise AssertionError(f"viewer health never matched: {h}")

    def wait_for(self, pred, timeout: float = 15.0) -> dict:
        end = time.monotonic() + timeout
        st: dict = {}
        while time.monotonic() < end:
            try:
                st = self.state()
                if pred(st):
                    return st
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
        brief = {"tree": {k: (st.get("tree") or {}).get(k) for k in ("version", "merger_id")},
                 "missing": st.get("missing"), "n_malformed": st.get("n_malformed"),
                 "robots": [{k: r.get(k) for k in ("id", "version", "tree_version", "known")}
                            for r in st.get("robots", [])]}
        raise AssertionError(f"viewer state never matched; last: {json.dumps(brief)}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            rc = -9
        self.err = self.proc.stderr.read()
        self.proc.stdout.close()
        self.proc.stderr.close()
        return rc


def _chromium(url: str, *, screenshot: Path | None = None, size: str = "1400,1200") -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:  # CI installs Debian's chromium: missing it is a failure, never a skip
        pytest.fail("chromium not found: install Debian's chromium package (apt-get install chromium)")
    with tempfile.TemporaryDirectory() as profile:
        args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", f"--user-data-dir={profile}", f"--window-size={size}",
                "--hide-scrollbars"]
        if screenshot:
            # let the page settle (images decoded and painted) before the picture: its
            # event stream ends after one state, so the virtual-time budget can run out
            args += [f"--screenshot={screenshot}", "--virtual-time-budget=3000"]
            url += "?limit=1"
        else:
            args += ["--dump-dom"]
        out = subprocess.run(args + [url], capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def _chromium_live(url: str) -> tuple[subprocess.Popen, tempfile.TemporaryDirectory]:
    """Chromium keeping the page open until its event stream ends, then dumping its DOM."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium not found: install Debian's chromium package (apt-get install chromium)")
    profile = tempfile.TemporaryDirectory()
    args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-dev-shm-usage", f"--user-data-dir={profile.name}", "--virtual-time-budget=6000",
            "--dump-dom", url]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), profile


def _finish(live: tuple[subprocess.Popen, tempfile.TemporaryDirectory]) -> str:
    proc, profile = live
    try:
        out, err = proc.communicate(timeout=90)
    finally:
        profile.cleanup()
    assert proc.returncode == 0, err[-2000:]
    return out


def _expected_pictures(maps_sent: set[str], tree: dict) -> dict[str, np.ndarray]:
    """render_roots on exactly the grids the viewer decoded from the wire."""
    from remmerg.tools.viewer_model import colourize, crop_known

    from remmerg.codec.wire import decode_map, encode_map
    from remmerg.maps.render import render_roots

    maps, _, poses = _fleet()
    wire = {r: decode_map(encode_map(r, 1, maps[r], fleet=FLEET, pose=poses[r], stamp=1.0)).grid
            for r in maps_sent}
    return {root: colourize(crop_known(g)) for root, g in render_roots(tree, wire).items()}


def _assert_on_screen(shot: Path, root: dict, want: np.ndarray) -> None:
    """The largest root's map is on the screenshot, at the size the page gives it."""
    import cv2

    page = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    h, w = want.shape[:2]
    k = max(1.0, min(780 / w, 760 / h, 8))  # app.js: figure() enlarges small maps so
    size = (round(w * k), round(h * k))
    tmpl = cv2.resize(cv2.cvtColor(want, cv2.COLOR_BGR2GRAY), size, interpolation=cv2.INTER_NEAREST)
    score = float(cv2.matchTemplate(page, tmpl, cv2.TM_CCOEFF_NORMED).max())
    assert score > 0.8, f"{root['id']} not found on the screenshot (best match {score:.2f})"


def _assert_pictures(v: ViewerProc, st: dict, want: dict[str, np.ndarray]) -> None:
    for root in st["roots"]:
        got = v.image(root["image"])
        assert got.shape == want[root["id"]].shape
        agree = float((got == want[root["id"]]).all(axis=2).mean())
        assert agree == 1.0, f"{root['id']}: {agree:.4%} of pixels agree"


@pytest.mark.browser
def test_viewer_page_follows_the_fleet(tmp_path):
    _, tree, _ = _fleet()
    zport = _free_port()
    feed = Feed(zport)
    viewer = None
    try:
        # A tree that names r4 before r4's map exists, published before the viewer starts.
        for r in ("r1", "r2", "r3"):
            feed.send(op="map", robot=r, version=1)
        feed.send(op="tree", version=1)
        viewer = ViewerProc(zport)  # started late: it must query the current state
        st = viewer.wait_for(lambda s: s["tree"] and len([r for r in s["robots"] if "version" in r]) == 3
                             and len(s["alive"]) == N_ROBOTS + 2)  # robots, merger, this viewer
        assert st["missing"] == ["r4"] and st["tree"]["version"] == 1
        assert sorted(a["role"] for a in st["alive"]) == ["merger"] + ["robot"] * N_ROBOTS + ["viewer"]
        partial = next(r for r in st["roots"] if "r4" in r["maps"])
        assert not partial["complete"] and partial["missing"] == ["r4"]
        _assert_pictures(viewer, st, _expected_pictures({"r1", "r2", "r3"}, tree))
        dom = _chromium(viewer.url)
        assert f'data-root="{partial["id"]}" data-complete="false"' in dom
        assert 'data-version="1"' in dom and "waiting for" in dom

        # r4 arrives: the root is completed; then a new tree version with a rejected pair.
        feed.send(op="map", robot="r4", version=1)
        st = viewer.wait_for(lambda s: not s["missing"] and all(r["complete"] for r in s["roots"]))
        # A page already open gets the new version pushed (Server-Sent Events).
        viewer.wait_health(lambda h: h["clients"] == 0)  # earlier pages' streams are gone
        live = _chromium_live(viewer.url + "?limit=2")  # the state at connection, then v2
        viewer.wait_health(lambda h: h["clients"] >= 1)
        feed.send(op="tree", version=2)
        st = viewer.wait_for(lambda s: s["tree"]["version"] == 2)
        dom = _finish(live)
        assert 'data-version="2"' in dom and 'data-rejected="r1|r4"' in dom
        assert ">0.520 &lt; 0.950</td>" in dom and 'class="merger"' in dom and ">features<" in dom
        assert int(re.search(r'data-updates="(\d+)"', dom).group(1)) >= 2
        _assert_pictures(viewer, st, _expected_pictures({"r1", "r2", "r3", "r4"}, _tree_v2(tree)))
        assert [(r["left"], r["right"]) for r in st["rejected"]] == [("r1", "r4"), ("r2", "r3")]
        shot = tmp_path / "viewer.png"
        dom = _chromium(viewer.url)
        assert 'data-version="2"' in dom and 'data-rejected="r1|r4"' in dom
        # the reason of each entry in full, on a row of its own across the panel
        why = re.findall(r'<tr class="why[^"]*" title="[^"]*"><td colspan="4">([^<]*)</td>', dom)
        assert why == ["0.520 &lt; 0.950",
                       "ambiguous: rival 0.990 within 0.05 of 1.000 (half-turn about the overlap)"], why
        assert all(f'data-root="{r}" data-complete="true"' in dom for r in tree["roots"])
        for h in tree["hypotheses"]:
            assert f'data-node="{h["id"]}"' in dom
        _chromium(viewer.url, screenshot=shot)
        if os.environ.get("REMMERG_VIEWER_SHOT"):  # to look at it
            shutil.copy(shot, os.environ["REMMERG_VIEWER_SHOT"])
        _assert_on_screen(shot, st["roots"][0], _expected_pictures({"r1", "r2", "r3", "r4"},
                                                                   _tree_v2(tree))[st["roots"][0]["id"]])

        # Garbage on both keys: counted, shown, nothing else changes.
        before = viewer.state()
        for key in (f"remmerg/{FLEET}/map/r2", f"remmerg/{FLEET}/tree"):
            feed.send(op="garbage", key=key)
        st = viewer.wait_for(lambda s: s["n_malformed"] >= 2)
        assert st["tree"]["version"] == 2
        assert all(a["alive"] for a in st["alive"]), st["alive"]  # its own token too
        assert [r["image"] for r in st["roots"]] == [r["image"] for r in before["roots"]]
        assert viewer.proc.poll() is None

        # Restarted: the current state at once, from queries.
        assert viewer.stop() == 0
        viewer = ViewerProc(zport)
        st = viewer.wait_for(lambda s: s["tree"] and s["tree"]["version"] == 2 and not s["missing"]
                             and all(r["complete"] for r in s["roots"]), timeout=10)
        _assert_pictures(viewer, st, _expected_pictures({"r1", "r2", "r3", "r4"}, _tree_v2(tree)))
        assert viewer.stop() == 0
        viewer = None

        # --snapshot: one picture of the current state, then exit 0.
        out = tmp_path / "snap.png"
        snap = ViewerProc(zport, "--snapshot", str(out), "--timeout", "20")
        snap.proc.wait(40)
        assert snap.stop() == 0, snap.err
        assert out.stat().st_size > 10_000
    finally:
        if viewer is not None:
            viewer.stop()
        feed.close()


def _write_stages(out: Path) -> tuple[list[Path], dict[str, int]]:
    """Each robot replays two stages: its map with the left half unknown, then all of it."""
    from remmerg.tools.benchmarks.viewer import synthetic_fleet

    from remmerg.maps.mapio import write_map

    maps, _, _ = synthetic_fleet(3, 120, seed=11)
    dirs = []
    for r, g in maps.items():
        d = out / r
        d.mkdir(parents=True)
        half = g.logodds.copy()
        half[:, : g.shape[1] // 2] = 0.0
        write_map(g.with_logodds(half), d / "stage_00.yaml")
        write_map(g, d / "stage_01.yaml")
        dirs.append(d)
    return dirs, {r: g.known_count() for r, g in maps.items()}


def _query(zport: int) -> tuple[dict, dict]:
    """The merger's latest tree and every robot's latest map, fetched here by query."""
    from remmerg.node.session import ZenohOptions, open_session, query_latest

    from remmerg.codec.wire import decode_map, decode_tree

    opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{zport}"], fleet=FLEET)
    with open_session(opts) as s:
        time.sleep(0.3)  # let the link to the hub come up before asking
        trees = [decode_tree(b) for _, b in query_latest(s, f"remmerg/{FLEET}/tree", timeout=3)]
        maps = {m.robot: m for m in (decode_map(b) for _, b in
                                     query_latest(s, f"remmerg/{FLEET}/map/*", timeout=3))}
    tree = max(trees, key=lambda t: t.version)
    return {**tree.summary(), "version": tree.version, "map_versions": tree.map_versions}, maps


@pytest.mark.browser
@pytest.mark.slow
def test_viewer_against_merger_and_robots(tmp_path):
    """Real robot and merger processes: the page shows the merger's latest tree, rebuilt."""
    from remmerg.tools.viewer_model import colourize, crop_known

    from remmerg.maps.render import render_roots

    zport = _free_port()
    dirs, known = _write_stages(tmp_path / "fleet")
    z = ["--fleet", FLEET, "--no-multicast"]
    procs = [subprocess.Popen([sys.executable, "-m", "remmerg.tools.cli", "merger", *z, "--listen",
                               f"tcp/127.0.0.1:{zport}", "--t-max", "0.5", "--log-level", "WARNING"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    viewer = None
    try:
        viewer = ViewerProc(zport)
        for d in dirs:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "remmerg.tools.cli", "robot", *z, "--listen", "tcp/127.0.0.1:0",
                 "--connect", f"tcp/127.0.0.1:{zport}", "--replay", str(d), "--interval", "2",
                 "--log-level", "WARNING"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        versions: list[int] = []  # tree versions as the page showed them, in order

        def settled(s: dict) -> bool:
            if s["tree"] and (not versions or versions[-1] != s["tree"]["version"]):
                versions.append(s["tree"]["version"])
            return (len(s["robots"]) == 3 and not s["missing"] and len(versions) >= 2
                    and all(r.get("version") is not None and r["tree_version"] == r["version"]
                            for r in s["robots"]))
        try:
            viewer.wait_for(lambda s: settled(s) and all(r.get("known") == known[r["id"]]
                                                          for r in s["robots"]), timeout=60)
        except AssertionError as exc:
            raise AssertionError(f"{exc}; tree versions seen {versions}") from None
        # The merger may still publish: compare against the tree this process fetches itself.
        for _ in range(20):
            tree, maps = _query(zport)
            st = viewer.wait_for(lambda s, v=tree["version"]: s["tree"]["version"] >= v, timeout=10)
            if st["tree"]["version"] == tree["version"] and all(
                    maps[r["id"]].version == r["version"] for r in st["robots"]):
                break
        else:
            raise AssertionError("the merger never settled")
        assert versions == sorted(set(versions)) and len(versions) >= 2  # followed, never went back
        grids = render_roots(tree, {r: m.grid for r, m in maps.items()})
        want = {root: colourize(crop_known(g)) for root, g in grids.items()}
        assert {r["id"] for r in st["roots"]} == set(tree["roots"]) == set(want)
        _assert_pictures(viewer, st, want)
        dom = _chromium(viewer.url)
        assert f'data-version="{tree["version"]}"' in dom
        assert all(f'data-root="{r}"' in dom for r in tree["roots"])
        assert all(f'data-node="{h["id"]}"' in dom for h in tree["hypotheses"])
        assert dom.count("data-rejected=") == min(len(tree["rejected"]), 200)
    finally:
        if viewer is not None:
            viewer.stop()
        for p in procs[::-1]:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "--feed":
    feed_main(int(sys.argv[2]))

"""A fleet split in two halves and healed, over real Zenoh on loopback.

Each half has its own router (clients only: they never gossip-connect around
the cut), robots, a merger and a watcher; a third router connects to both and is
the link. Stopping it cuts the fleet in two; starting it again heals it.
"""

from __future__ import annotations

import signal
import socket
from pathlib import Path

import numpy as np
import pytest

from .conftest import Proc, free_port, read_json, read_jsonl, remmerg, wait_for, write_fleet_maps

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

FLEET = "split"

#: Deadline of each step (a merge, a deletion, a heal): a few seconds on an idle
#: machine, but each step waits for local merges of its merger process, which a
#: 2-core machine running other jobs can slow several times over.
STEP_S = 150


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _shifted(path: Path, out: Path, cells: int = 40) -> Path:
    """The same robot's map after its frame jumped: the content moved by ``cells``
    (an odometry reset), so a merge accepted on the old map is contradicted."""
    from remmerg.maps.grid import OccupancyGrid
    from remmerg.maps.mapio import read_map, write_map

    g = read_map(path)
    s = np.full_like(g.states(), -1)
    s[:, cells:] = g.states()[:, :-cells]
    return write_map(OccupancyGrid.from_states(s, g.resolution), out)


class Split:
    """Two halves A and B, a linking router, and their processes."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.logs = tmp, tmp / "logs"
        self.logs.mkdir()
        self.maps = write_fleet_maps(tmp / "maps", n=4)
        self.ports = {"A": free_port(), "B": free_port()}
        self.procs: dict[str, Proc] = {}
        self.links = 0

    def z(self, half: str) -> list[str]:
        return ["--fleet", FLEET, "--no-multicast", "--mode", "client",
                "--connect", f"tcp/127.0.0.1:{self.ports[half]}"]

    def start(self, name: str, argv: list[str]) -> Proc:
        self.procs[name] = Proc(name, argv, self.logs).start()
        return self.procs[name]

    def router(self, half: str) -> None:
        self.start(f"router-{half}", remmerg("router", "--id", half, "--fleet", FLEET, "--no-multicast",
                                             "--listen", f"tcp/127.0.0.1:{self.ports[half]}"))
        wait_for(lambda: _listening(self.ports[half]), 30, f"router {half} to listen")

    def link(self) -> Proc:
        self.links += 1
        return self.start("link", remmerg(
            "router", "--id", f"link{self.links}", "--fleet", FLEET, "--no-multicast",
            "--listen", f"tcp/127.0.0.1:{free_port()}",
            "--connect", f"tcp/127.0.0.1:{self.ports['A']}", "--connect", f"tcp/127.0.0.1:{self.ports['B']}"))

    def robot(self, name: str, half: str, path: Path) -> Proc:
        return self.start(name, remmerg("robot", "--robot", name, "--replay", str(path),
                                        "--state-dir", str(self.tmp), "--rate", "5",
                                        "--status", str(self.tmp / f"{name}.status.json"), *self.z(half)))

    def merger(self, name: str, half: str, *extra: str) -> Proc:
        # Every jump of a robot's frame must leave a *deleted* entry, the evidence
        # these tests carry across the partition: on these small maps a jumped
        # placement can still score over the decisive floor, and would leave a
        # proposal entry (release_decayed, tested in tests/test_acceptance.py).
        return self.start(name, remmerg(
            "merger", "--id", name, "--state", str(self.tmp / f"{name}.state"),
            "--status", str(self.tmp / f"{name}.status.json"), "--t-max", "0.5",
            "--discover", "0.5", "--idle", "2", "--param", "release_decayed=false",
            *extra, *self.z(half)))

    def watcher(self, half: str) -> Proc:
        return self.start(f"watch-{half}", [
            __import__("sys").executable, str(Path(__file__).parent / "watch_tree.py"),
            "--out", str(self.tmp / f"watch-{half}.jsonl"), *self.z(half)])

    def status(self, name: str) -> dict | None:
        return read_json(self.tmp / f"{name}.status.json")

    def seen(self, half: str) -> list[dict]:
        return [s for s in read_jsonl(self.tmp / f"watch-{half}.jsonl") if "version" in s]

    def stop_all(self) -> list[tuple[str, int | None]]:
        return [(n, p.stop()) for n, p in reversed(list(self.procs.items()))]

    def text(self) -> str:
        return "\n".join(f"--- {n}\n{p.text()[-2500:]}" for n, p in self.procs.items())


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    s = Split(tmp_path_factory.mktemp("split"))
    try:
        yield s
    finally:
        codes = s.stop_all()
        assert all(p.p is None or p.p.poll() is not None for p in s.procs.values())
        assert all(c in (0, -9, None) for _, c in codes), codes


def _st(split: Split, name: str, cond, timeout: float, what: str) -> dict:
    return wait_for(lambda: (s := split.status(name)) and cond(s) and s, timeout, what)


def _persisted_deleted(split: Split, name: str) -> set[str]:
    """The deleted entries in merger ``name``'s state file (what a kill cannot take)."""
    from remmerg.node.persist import load_merger_state

    from remmerg.codec.state import unpack_state

    snap = load_merger_state(split.tmp / f"{name}.state")
    assert snap is not None
    return {e.hyp.id for e in unpack_state(snap.engine).rejected if e.kind == "deleted"}


def _kept(split: Split, want: set[str], s: dict) -> bool:
    """Whether merger status ``s`` holds every deleted entry of ``want``, but those
    a merger dropped by the engine's rule: a later deletion removed one of the
    entry's components (thesis 3.2.2, scenario 3; e.g. a1's jumped map, taken in
    after the heal, contradicts the merge under a deleted entry of side B)."""
    dropped = {d for m in ("m-a", "m-b") for d in (split.status(m) or {}).get("dropped", [])}
    return want <= set(s["deleted"]) | dropped


def _why(split: Split, want: set[str]) -> str:
    """What the mergers' statuses say, for a failed wait."""
    keys = ("active", "mergers", "absorbed", "deleted", "dropped", "handovers", "map_versions")
    return "\n".join([f"want {sorted(want)}"] + [
        f"{m} {({k: s.get(k) for k in keys} if (s := split.status(m)) else None)}"
        for m in ("m-a", "m-b")])


def _each_half_merges_and_rejects(split: Split) -> dict[str, list[str]]:
    """Cut the link; each half's merger merges, then a robot's frame jumps and the
    merge is deleted. Returns each merger's deleted entries."""
    split.procs["link"].stop()
    _st(split, "m-b", lambda s: s["active"] and s["mergers"] == [], 30, "m-b to take over half B")
    _st(split, "m-a", lambda s: s["active"] and s["mergers"] == [], 30, "m-a to see m-b gone")
    deleted = {}
    for m, robot, i in (("m-a", "a1", 1), ("m-b", "b1", 3)):
        _st(split, m, lambda s: s["hypotheses"] >= 1, STEP_S, f"{m} to merge its half")
        before = set(split.status(m)["deleted"])
        half = "A" if m == "m-a" else "B"
        split.procs[robot].stop(signal.SIGKILL)
        jumped = _shifted(split.maps[i], split.tmp / f"{robot}-{split.links}.yaml", 40 + 10 * split.links)
        split.robot(robot, half, jumped)
        deleted[m] = _st(split, m, lambda s, b=before: set(s["deleted"]) - b, STEP_S,
                         f"{m} to delete a merge contradicted by {robot}'s jump")["deleted"]
    return deleted


def test_two_halves_merge_apart_and_their_trees_merge_on_heal(split: Split):
    try:
        for half in ("A", "B"):
            split.router(half)
        split.link()
        split.watcher("A")
        split.watcher("B")
        split.merger("m-a", "A")
        split.merger("m-b", "B", "--standby")  # e.g. a robot that can run a merger
        for name, half, i in (("a0", "A", 0), ("a1", "A", 1), ("b0", "B", 2), ("b1", "B", 3)):
            split.robot(name, half, split.maps[i])
        _st(split, "m-a", lambda s: s["active"] and len(s["map_versions"]) == 4, STEP_S,
            "m-a to hold all four maps")
        _st(split, "m-b", lambda s: not s["active"] and s["mergers"] == ["m-a"], 30, "m-b to stand by")
        deleted = _each_half_merges_and_rejects(split)
        seen_b = len(split.seen("B"))
        assert {s["merger_id"] for s in split.seen("B")[seen_b - 3:]} == {"m-b"}
        split.link()  # heal
        want = set(deleted["m-a"]) | set(deleted["m-b"])
        a = _st(split, "m-a", lambda s: s["handovers"] >= 1 and s["active"]
                and _kept(split, want, s)
                and {"a0", "a1", "b0", "b1"} <= set(s["map_versions"]), STEP_S,
                "m-a to adopt both halves' states")
        b = _st(split, "m-b", lambda s: not s["active"], 30, "m-b to step down")
        assert all(a["map_versions"][m] >= v for m, v in b["map_versions"].items())  # none back
        for half in ("A", "B"):
            last = wait_for(lambda h=half: [s for s in split.seen(h) if s["merger_id"] == "m-a"
                                            and s["epoch"] >= a["epoch"] and len(s["map_versions"]) == 4],
                            30, f"half {half}'s watcher to see the merged tree")[-1]
            seen = split.seen(half)
            first = next(k for k, s in enumerate(seen) if (s["merger_id"], s["version"])
                         == (last["merger_id"], last["version"]))
            before = [s["version"] for s in seen[:first]]
            assert last["version"] > max(before)  # above both halves' versions
            # what a subscriber accepts (newer versions only) ends on the merged tree
            accepted = [s for k, s in enumerate(split.seen(half))
                        if all(s["version"] > t["version"] for t in split.seen(half)[:k])]
            assert set(accepted[-1]["map_versions"]) == {"a0", "a1", "b0", "b1"}
        for v in split.seen("A") + split.seen("B"):
            assert v["merger_id"] in ("m-a", "m-b")
    except AssertionError:
        print(split.text())
        raise


def test_a_merger_killed_during_the_heal_loses_nothing_it_persisted(split: Split):
    try:
        deleted = _each_half_merges_and_rejects(split)
        split.link()
        split.procs["m-a"].stop(signal.SIGKILL)  # in the middle of the heal
        _st(split, "m-b", lambda s: s["active"] and s["mergers"] == [], 30,
            "m-b to take over the healed fleet")
        persisted = _persisted_deleted(split, "m-a")  # what the kill left on disk
        assert persisted, "m-a persisted none of its deleted entries"
        split.merger("m-a", "A")  # back, with its state file
        # Which of the two ends active depends on who sees whom first (the larger
        # id steps down when both are). What must hold either way: an active merger
        # has taken in what the other persisted, with both sides' deleted entries.
        # The restarted m-a usually stands by (it sees m-b's token); m-b then asks
        # for its state as soon as it sees m-a's token, and again until it gets it.
        want = persisted | set(deleted["m-b"])

        def holds_both() -> dict | None:
            for m, other in (("m-a", "m-b"), ("m-b", "m-a")):
                s = split.status(m)
                if (s and s["active"] and other in s["absorbed"] and _kept(split, want, s)
                        and {"a0", "a1", "b0", "b1"} <= set(s["map_versions"])):
                    return s
            return None

        try:
            s = wait_for(holds_both, STEP_S, "an active merger holding both sides' persisted state")
        except AssertionError:
            print(_why(split, want))
            raise
        assert s["active"]
    except AssertionError:
        print(split.text())
        raise

"""Multi-process harness: node processes on loopback, each stopped by its own pid.

Every process is started with ``subprocess`` (never a bare fork once zenoh is
loaded), peer mode, explicit ``tcp/127.0.0.1:PORT`` endpoints and multicast
scouting off. Waits poll a condition until a deadline; nothing sleeps blindly.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], Any], timeout: float, what: str, every: float = 0.1) -> Any:
    """Poll ``cond`` until it returns a truthy value or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a line being written
    return out


class Proc:
    """One node process with its log file."""

    def __init__(self, name: str, argv: list[str], logdir: Path) -> None:
        self.name, self.argv = name, argv
        self.log = logdir / f"{name}.log"
        self.p: subprocess.Popen[bytes] | None = None

    def start(self) -> Proc:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.log, "ab") as f:
            self.p = subprocess.Popen(self.argv, stdout=f, stderr=subprocess.STDOUT, env=env)
        return self

    def alive(self) -> bool:
        return self.p is not None and self.p.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int | None:
        # More than Zenoh's own session-close timeout (10 s): on a loaded host
        # session.close() can take all of it before the node logs the timeout and
        # exits 0 (eclipse-zenoh/zenoh#2675); a kill at 10 s would race it.
        if self.p is None:
            return None
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        return self.p.returncode

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


def remmerg(*args: str) -> list[str]:
    return [sys.executable, "-m", "remmerg.tools.cli", *args]


SHARED_WORLD = Path(__file__).resolve().parents[3] / "shared" / "maps" / "freiburg_101" / "freiburg_101.yaml"


def _world_states() -> np.ndarray:
    """A real floor plan at 0.1 m (freiburg_101 from ../shared/maps), cropped to its known
    part; a generated building when the shared maps are not next to the repository."""
    from remmerg.maps.mapio import read_map
    from remmerg.robot_side.world import generate_rooms

    if not SHARED_WORLD.is_file():
        # 2 x 4 rooms with 5 boxes each: distinct enough that the engine's ambiguity
        # guard accepts the right merges (checked: the rendered global map has exactly
        # the world's known cells for these crops, with hough and auto).
        return generate_rooms(7, rows=2, cols=4, resolution=0.1, boxes=5).states()
    s = read_map(SHARED_WORLD).states()[::2, ::2]  # 0.05 -> 0.1 m, nearest cell
    known = s != -1
    rows, cols = np.flatnonzero(known.any(1)), np.flatnonzero(known.any(0))
    return s[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]


def write_fleet_maps(out: Path, n: int = 3) -> list[Path]:
    """n overlapping crops along the plan's long side (half of it each, 65 % for two),
    rotated by k * 90 deg."""
    from remmerg.maps.grid import OccupancyGrid
    from remmerg.maps.mapio import write_map

    out.mkdir(parents=True, exist_ok=True)
    s = _world_states()
    axis = int(np.argmax(s.shape))
    cw = int(s.shape[axis] * (0.5 if n >= 3 else 0.65))
    paths = []
    for i, o in enumerate(np.linspace(0, s.shape[axis] - cw, n).astype(int)):
        crop = s[:, o:o + cw] if axis == 1 else s[o:o + cw, :]
        crop = np.rot90(crop, i % 4).copy()
        paths.append(write_map(OccupancyGrid.from_states(crop, 0.1), out / f"r{i}.yaml"))
    return paths


class Fleet:
    """A merger, robots and a watcher process on one fleet, all on loopback."""

    def __init__(self, tmp: Path, fleet: str, maps: list[Path]) -> None:
        self.tmp, self.fleet, self.maps = tmp, fleet, maps
        self.hub = f"tcp/127.0.0.1:{free_port()}"
        self.seed = f"tcp/127.0.0.1:{free_port()}"  # robot r0 listens here: a second way in
        self.procs: dict[str, Proc] = {}
        (tmp / "logs").mkdir(exist_ok=True)

    def zargs(self, listen: str | None = None) -> list[str]:
        listen = listen or "tcp/127.0.0.1:0"
        connect = [e for e in (self.hub, self.seed) if e != listen]
        return ["--fleet", self.fleet, "--no-multicast", "--listen", listen,
                *[x for e in connect for x in ("--connect", e)]]

    def start(self, name: str, argv: list[str]) -> Proc:
        proc = Proc(name, argv, self.tmp / "logs").start()
        self.procs[name] = proc
        return proc

    def merger(self, name: str = "merger", *extra: str, state: Path | None = None,
               hub: bool = True) -> Proc:
        """A merger; the first one listens on the hub port, others (hub=False) connect to it."""
        where = ["--listen", self.hub, "--connect", self.seed] if hub else self.zargs()[2:]
        return self.start(name, remmerg(
            "merger", "--id", name, "--state", str(state or self.tmp / f"{name}.state"),
            "--status", str(self.status_path(name)), "--t-max", "0.5", "--discover", "0.5",
            "--fleet", self.fleet, "--no-multicast", *where, *extra))

    def robot(self, i: int) -> Proc:
        name = f"r{i}"
        listen = self.seed if i == 0 else None
        return self.start(name, remmerg(
            "robot", "--replay", str(self.maps[i]), "--state-dir", str(self.tmp),
            "--status", str(self.status_path(name)), "--rate", "5", *self.zargs(listen)))

    def watcher(self, name: str = "watch") -> Proc:
        return self.start(name, [sys.executable, str(HERE / "watch_tree.py"), "--out",
                                 str(self.tmp / f"{name}.jsonl"), *self.zargs()])

    def status_path(self, name: str) -> Path:
        return self.tmp / f"{name}.status.json"

    def status(self, name: str) -> dict[str, Any] | None:
        return read_json(self.status_path(name))

    def seen(self, name: str = "watch") -> list[dict[str, Any]]:
        return read_jsonl(self.tmp / f"{name}.jsonl")

    def stop_all(self) -> None:
        for proc in reversed(list(self.procs.values())):
            proc.stop()

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{p.text()[-3000:]}" for n, p in self.procs.items())


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    tmp = tmp_path_factory.mktemp("fleet")
    maps = write_fleet_maps(tmp / "maps", n=3)
    f = Fleet(tmp, "itest", maps)
    try:
        yield f
    finally:
        f.stop_all()

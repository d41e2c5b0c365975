"""The set-up the Roomba integration tests share: an emulated Roomba on a pty, a
robot node process driving it, and a Zenoh session collecting the maps it
publishes (loopback endpoints, multicast off, every process stopped by pid)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from remmerg.node.session import Mailbox, ZenohOptions, open_session

from remmerg.codec.keys import map_key
from remmerg.codec.wire import decode_map
from remmerg.maps.grid import OCCUPIED

from .conftest import Proc, free_port, remmerg


@dataclass
class RoombaRig:
    """What a test sees: the emulator's hello line, the robot node, its status file
    and the maps received so far."""

    hello: dict[str, Any]
    robot: Proc
    status: Path
    box: Mailbox
    maps: list[Any] = field(default_factory=list)

    def bumped(self) -> bool:
        """Take the maps that arrived (waiting up to 0.2 s); True once the newest
        one has bumped (occupied) cells."""
        self.box.wait(0.2)
        self.maps.extend(decode_map(p) for _, p in self.box.take()[0])
        return bool(self.maps) and int((self.maps[-1].grid.states() == OCCUPIED).sum()) > 0


@contextmanager
def roomba_rig(tmp_path: Path, fleet: str, emulator_args: Sequence[str],
               robot_args: Callable[[dict[str, Any]], Sequence[str]] = lambda hello: (),
               ) -> Iterator[RoombaRig]:
    """Start ``remmerg emulator EMULATOR_ARGS``, then ``remmerg robot --source roomba``
    on its pty with ``robot_args(hello)`` added, and subscribe to its maps."""
    emu = subprocess.Popen([sys.executable, "-m", "remmerg.tools.cli", "emulator", *emulator_args],
                           stdout=subprocess.PIPE, text=True)
    robot = None
    try:
        assert emu.stdout is not None
        hello = json.loads(emu.stdout.readline())
        hub = f"tcp/127.0.0.1:{free_port()}"
        status = tmp_path / "r.json"
        (tmp_path / "logs").mkdir()
        robot = Proc("robot", remmerg("robot", "--source", "roomba", "--serial", hello["port"],
                                      "--robot", "roomba", "--rate", "2", "--status", str(status),
                                      *robot_args(hello), "--fleet", fleet, "--no-multicast",
                                      "--listen", hub),
                     tmp_path / "logs").start()
        box = Mailbox()
        opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[hub], fleet=fleet)
        with open_session(opts) as s:
            sub = s.declare_subscriber(map_key(fleet, "roomba"), box.on_sample)
            try:
                yield RoombaRig(hello, robot, status, box)
            finally:
                sub.undeclare()
    finally:
        if robot is not None:
            robot.stop()
        emu.terminate()
        emu.wait(10)
        if emu.stdout:
            emu.stdout.close()

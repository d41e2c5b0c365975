"""``remmerg demo``: the whole distributed system on this machine, with one command.

It starts N simulated robot node processes, one merger process and the viewer
(``remmerg view``), all Zenoh peers on 127.0.0.1 with explicit endpoints and
multicast scouting off, prints the viewer's URL as the first line on stdout, and
runs until Ctrl-C (or ``--duration S``). Then it stops every process it started,
by pid: SIGTERM, a bounded wait, SIGKILL for any that did not stop.

``--headless --duration S --out DIR`` runs without the viewer and writes
``DIR/tree.json`` (the ``remmerg merge`` object of the merger's last published
tree, plus its version and epoch), ``DIR/truth.json`` (as ``remmerg sim``) and the
global map of every root, ``DIR/ROOT.yaml`` / ``.pgm``.

The default world is a real map from ``../shared/maps`` next to the repository
when it is there, else a generated building.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from remmerg.tools.common import ArgumentParser, UsageError, check_out_dir, cli_entry, write_trinary

__all__ = ["DemoConfig", "default_world", "run", "main"]

FLEET = "demo"
DEFAULT_WORLD = "freiburg_101/freiburg_101.yaml"


def default_world() -> str:
    """A map from ``../shared/maps`` next to the repository, else ``generated:1``."""
    import remmerg

    repo = Path(remmerg.__file__).resolve().parents[1]
    for base in (repo.parent / "shared" / "maps", repo / "shared" / "maps"):
        if (base / DEFAULT_WORLD).is_file():
            return str(base / DEFAULT_WORLD)
    return "generated:1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class DemoConfig(argparse.Namespace):
    """Parsed flags of ``remmerg demo``."""

    world: str | None
    robots: int
    headless: bool
    duration: float | None
    out: Path | None
    seed: int
    speed: float
    port: int
    t_max: float
    spread: float | None
    param: list[str]


class Launcher:
    """Child processes, each stopped by its own pid (never by name)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []
        (workdir / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str], *, stdout: Any = None) -> subprocess.Popen[bytes]:
        log = open(self.workdir / "logs" / f"{name}.log", "ab")  # noqa: SIM115 - owned by the child
        argv = [sys.executable, "-m", "remmerg.tools.cli", *args]
        p = subprocess.Popen(argv, stdout=stdout or log, stderr=log, stdin=subprocess.DEVNULL,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        log.close()
        self.procs.append((name, p))
        return p

    def discard(self, p: subprocess.Popen[bytes]) -> None:
        """Stop one child now (bounded) and forget it."""
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.procs = [(n, q) for n, q in self.procs if q is not p]

    def dead(self) -> list[str]:
        return [f"{n} (exit {p.returncode})" for n, p in self.procs if p.poll() is not None]

    def stop_all(self, grace: float = 8.0) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for name, p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"remmerg demo: {name} (pid {p.pid}) did not stop; killing it", file=sys.stderr)
                p.kill()
                p.wait(5)


def _robot_args(cfg: DemoConfig, world: str, i: int, zargs: list[str], work: Path) -> list[str]:
    return ["robot", "--source", "sim", "--robot", f"robot{i:02d}", "--world", world, "--index", str(i),
            "--robots", str(cfg.robots), "--seed", str(cfg.seed), "--speed", str(cfg.speed),
            "--rate", "1", "--state-dir", str(work / "state"),
            *([] if cfg.spread is None else ["--spread", str(cfg.spread)]),
            "--status", str(work / "status" / f"robot{i:02d}.json"), *zargs]


def _start_fleet(cfg: DemoConfig, world: str, work: Path,
                 launcher: Launcher) -> tuple[list[str], list[str]]:
    """Merger and robots; returns the zenoh flags a further peer uses to join, and the
    endpoints it connects to."""
    hub, seed = f"tcp/127.0.0.1:{_free_port()}", f"tcp/127.0.0.1:{_free_port()}"
    base = ["--fleet", FLEET, "--no-multicast"]
    join = [*base, "--listen", "tcp/127.0.0.1:0", "--connect", hub, "--connect", seed]
    launcher.start("merger", ["merger", "--id", "merger", "--state", str(work / "state" / "merger.state"),
                              "--status", str(work / "status" / "merger.json"), "--t-max", str(cfg.t_max),
                              *[x for p in cfg.param for x in ("--param", p)],
                              *base, "--listen", hub, "--connect", seed])
    for i in range(cfg.robots):
        z = [*base, "--listen", seed, "--connect", hub] if i == 0 else join
        launcher.start(f"robot{i:02d}", _robot_args(cfg, world, i, z, work))
    return join, [hub, seed]


def _start_viewer(cfg: DemoConfig, join: list[str], launcher: Launcher) -> str | None:
    """Start ``remmerg view`` and return its URL (its first stdout line), or None."""
    if importlib.util.find_spec("remmerg.tools.viewer") is None:
        print("remmerg demo: the viewer is not part of this build; running headless",
              file=sys.stderr)
        return None
    p = launcher.start("viewer", ["view", "--port", str(cfg.port), *join], stdout=subprocess.PIPE)
    first = threading.Event()
    line: list[bytes] = []

    def drain() -> None:  # the first line is the URL; keep reading so the pipe never fills
        assert p.stdout is not None
        line.append(p.stdout.readline())
        first.set()
        for _ in p.stdout:
            pass

    threading.Thread(target=drain, name="viewer-stdout", daemon=True).start()
    first.wait(60.0)
    url = line[0].decode().strip() if line and line[0] else ""
    if not url.startswith("http"):
        print("remmerg demo: the viewer did not start (see its log); running without it",
              file=sys.stderr)
        launcher.discard(p)
        return None
    return url


class Collector:
    """The demo's own Zenoh peer: keeps the latest tree and map of every robot."""

    def __init__(self, session: Any) -> None:
        from remmerg.node.session import Mailbox

        from remmerg.codec.keys import map_key, tree_key

        self.box = Mailbox()
        self.session = session
        self.tree: Any = None
        self.maps: dict[str, Any] = {}
        self.subs = [session.declare_subscriber(tree_key(FLEET), self.box.on_sample),
                     session.declare_subscriber(map_key(FLEET), self.box.on_sample)]

    def pump(self, timeout: float) -> None:
        from remmerg.codec.wire import decode_map, decode_tree
        from remmerg.errors import WireFormatError

        self.box.wait(timeout)
        for key, payload in self.box.take()[0]:
            try:
                if key.endswith("/tree"):
                    t = decode_tree(payload)
                    if self.tree is None or t.version > self.tree.version:
                        self.tree = t
                else:
                    m = decode_map(payload)
                    if m.robot not in self.maps or m.version > self.maps[m.robot].version:
                        self.maps[m.robot] = m
            except WireFormatError as exc:
                print(f"remmerg demo: dropped a malformed message on {key}: {exc}", file=sys.stderr)

    def refresh(self) -> None:
        """Ask for the latest tree and maps (what was missed while starting up)."""
        from remmerg.codec.keys import map_key, tree_key

        self.session.get(tree_key(FLEET), handler=self.box.on_reply, timeout=2.0)
        self.session.get(map_key(FLEET), handler=self.box.on_reply, timeout=2.0)


def _remove_previous_roots(out: Path) -> None:
    """Delete the global maps an earlier run wrote into ``out`` (the roots of its
    tree.json), so the directory holds this run's roots only; nothing else is touched."""
    try:
        roots = json.loads((out / "tree.json").read_text()).get("roots", [])
    except (OSError, ValueError, AttributeError):
        return
    for root in roots if isinstance(roots, list) else []:
        if isinstance(root, str) and root and "/" not in root and not root.startswith("."):
            for suffix in (".yaml", ".pgm"):
                (out / f"{root}{suffix}").unlink(missing_ok=True)


def _write_outputs(out: Path, world: str, work: Path, col: Collector) -> dict[str, Any]:
    """DIR/tree.json, DIR/truth.json and DIR/ROOT.yaml/.pgm of every root."""
    from remmerg.maps.render import render_roots

    out.mkdir(parents=True, exist_ok=True)
    _remove_previous_roots(out)
    tree = col.tree
    summary = tree.summary() if tree is not None else \
        {"hypotheses": [], "roots": [], "rejected": [], "maps": {}, "largest": 0}
    doc = dict(summary)
    if tree is not None:
        doc.update(version=tree.version, epoch=tree.epoch, map_versions=tree.map_versions,
                   merger_id=tree.merger_id)
    (out / "tree.json").write_text(json.dumps(doc, indent=1) + "\n")
    truth = {}
    for f in sorted((work / "status").glob("robot*.json")):
        st = json.loads(f.read_text())
        if st.get("map_to_world"):
            truth[st["robot"]] = st["map_to_world"]
    (out / "truth.json").write_text(json.dumps({"world": world, "maps": truth}, indent=1) + "\n")
    grids = {r: m.grid for r, m in col.maps.items()}
    written = []
    for root, grid in render_roots(summary, grids).items():
        write_trinary(grid, out / f"{root}.yaml")  # map_saver's 0/254/205, default thresholds
        written.append(root)
    return {"roots": written, "largest": summary["largest"], "maps": sorted(grids)}


def prepare_workdir(out: Path | None) -> Path:
    """The run's working directory (state, status files, logs): ``OUT/.demo``, emptied,
    or a new temporary one.

    A run starts fresh: a merger resuming the state file of an earlier run into the
    same ``--out`` would publish that run's tree (its versions, hypotheses, maps).
    """
    work = Path(tempfile.mkdtemp(prefix="remmerg-demo-")) if out is None else out / ".demo"
    for d in ("state", "status", "logs"):
        shutil.rmtree(work / d, ignore_errors=True)
        (work / d).mkdir(parents=True, exist_ok=True)
    return work


def run(cfg: DemoConfig) -> int:
    """Start the fleet, wait for Ctrl-C or the duration, stop everything, write outputs."""
    from remmerg.node.session import ZenohOptions, open_session

    world = cfg.world or default_world()
    _check_world(world)
    work = prepare_workdir(cfg.out)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    launcher = Launcher(work)
    failed: list[str] = []
    try:
        join, endpoints = _start_fleet(cfg, world, work, launcher)
        url = None if cfg.headless else _start_viewer(cfg, join, launcher)
        if url:
            print(url, flush=True)
        print(f"remmerg demo: {cfg.robots} robots in {world}; logs in {work / 'logs'}",
              file=sys.stderr)
        opts = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=endpoints, fleet=FLEET)
        with open_session(opts) as session:
            col = Collector(session)
            failed = _watch(cfg, col, launcher, stop)
            col.refresh()
            col.pump(2.0)
            if cfg.out is not None:
                res = _write_outputs(cfg.out, world, work, col)
                print(f"remmerg demo: wrote {cfg.out}: {len(res['maps'])} maps, "
                      f"largest merge {res['largest']}, roots {', '.join(res['roots'])}",
                      file=sys.stderr)
    finally:
        launcher.stop_all()
    if failed:
        print(f"remmerg demo: error: {', '.join(failed)} exited early; see their logs in "
              f"{work / 'logs'}", file=sys.stderr)
        return 1
    return 0


def _watch(cfg: DemoConfig, col: Collector, launcher: Launcher,
           stop: threading.Event) -> list[str]:
    """Report the tree as it changes until the end; returns the children that died."""
    start = time.monotonic()
    last: tuple[int, ...] = ()
    col.refresh()
    while not stop.is_set():
        if cfg.duration is not None and time.monotonic() - start >= cfg.duration:
            break
        col.pump(0.5)
        t = col.tree
        if t is not None and (shape := (len(t.map_versions), len(t.hypotheses), len(t.rejected),
                                         t.largest)) != last:  # its shape, not every version
            last = shape
            print(f"remmerg demo: {time.monotonic() - start:5.1f} s tree v{t.version}: "
                  f"{shape[0]} maps, {shape[1]} hypotheses, {shape[2]} rejected, "
                  f"largest {shape[3]}", file=sys.stderr)
        dead = launcher.dead()
        if dead:
            return dead
    return []


def _check_world(world: str) -> None:
    """Load the world as the robot nodes will, so a bad one fails here (exit 2), once."""
    from remmerg.node.sources import load_world

    if world.startswith("generated") and not (
            world == "generated" or world.partition(":")[2].isdigit()):
        raise UsageError(f"--world {world!r}: use a map YAML, generated or generated:SEED")
    if not world.startswith("generated") and Path(world).is_dir():
        raise UsageError(f"--world {world}: is a directory, not a map YAML")
    if load_world(world).known_count() == 0:
        raise UsageError(f"--world {world}: map has no known (occupied or free) cell")


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"--{name} must be a positive number, got {value}")


def _check_config(cfg: DemoConfig) -> None:
    """Every flag the children would refuse, refused here with one line (exit 2)."""
    if not 1 <= cfg.robots <= 64:
        raise UsageError(f"--robots must lie in [1, 64], got {cfg.robots}")
    for name in ("duration", "speed", "t_max", "spread"):
        _positive(name.replace("_", "-"), getattr(cfg, name))
    if not 0 <= cfg.port <= 65535:
        raise UsageError(f"--port must lie in [0, 65535], got {cfg.port}")
    from remmerg.node.merge_service_process import _engine_params

    from remmerg.global_merging.engine import EngineParams

    params = _engine_params(cfg.param)  # NodeUsageError (exit 2) on a bad NAME=VALUE
    try:
        EngineParams.from_dict(params)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"--param {' '.join(cfg.param)}: {exc}") from None
    check_out_dir(cfg.out)


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="remmerg demo", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="\n\n".join((__doc__ or "").split("\n\n")[:4]).split(": ", 1)[1]
        .replace("``", "").replace("the whole", "The whole", 1),
        epilog="examples:\n  remmerg demo                      # prints the viewer's URL; Ctrl-C stops\n"
               "  remmerg demo --headless --duration 60 --out out/demo\n"
               "exit status: 0 ok, 2 bad usage or world, 1 a process failed or internal error")
    p.add_argument("--world", default=None, metavar="WORLD",
                   help="world map YAML (default: a map of ../shared/maps, else a generated one)")
    p.add_argument("--robots", type=int, default=3, metavar="N",
                   help="simulated robot processes, 1..64 (default 3)")
    p.add_argument("--headless", action="store_true", help="no viewer; use with --duration and --out")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of wall time (default: Ctrl-C; headless: 90)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="at the end write DIR/tree.json, DIR/truth.json and DIR/ROOT.yaml "
                        "(+ .pgm) of every root; child logs in DIR/.demo/logs")
    p.add_argument("--seed", type=int, default=0, help="fleet seed: start poses, noise (default 0)")
    p.add_argument("--speed", type=float, default=10.0, help="simulated seconds per wall second (default 10)")
    p.add_argument("--port", type=int, default=0, help="viewer HTTP port (default: a free one)")
    p.add_argument("--t-max", type=float, default=1.0, help="merger time budget per iteration in seconds (default 1)")
    p.add_argument("--spread", type=float, default=4.0,
                   help="robots start within this many metres of one point, as a fleet released "
                        "from one spot (default 4; a large value starts them anywhere)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="an engine parameter for the merger (see remmerg merger --help)")
    return p


@cli_entry("remmerg demo")
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``remmerg demo``."""
    cfg = _parser().parse_args(argv, namespace=DemoConfig())
    if cfg.headless and cfg.duration is None:
        cfg.duration = 90.0
    _check_config(cfg)
    return run(cfg)

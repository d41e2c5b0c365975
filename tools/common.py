"""Shared pieces of the command-line tools: error handling, JSON output, progress."""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TypeVar

from remmerg.errors import RemmergError

if TYPE_CHECKING:
    from remmerg.maps.grid import OccupancyGrid

T = TypeVar("T")

#: ``--dmax``'s help (the unit is :func:`remmerg.local_merging.evalim.rule_cell`;
#: the figure is its MIN_RULE_CELL, checked by the tests; not imported here, to keep
#: every command's start-up light).
D_MAX_HELP = "EvaLIM distance tolerance in cells of the coarser map, never cells under 0.05 m"

__all__ = ["ArgumentParser", "add_guard_options", "check_guard_options", "cli_entry", "shared_maps", "print_json", "progress", "UsageError",
           "check_out_dir", "check_map_file", "write_trinary"]


class UsageError(RemmergError, ValueError):
    """Bad command-line usage or input: printed as one line, exit status 2."""


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are ONE line on stderr (exit status 2).

    argparse prints the whole usage block before the error; the CLI contract asks
    for one clear line, so the usage is left to ``--help``.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} "
                     f"(see '{self.prog} --help')\n")


def add_guard_options(p: argparse.ArgumentParser) -> None:
    """``--ambiguity``, ``--accept-overlap``, ``--min-constraint``,
    ``--min-shared-walls``, ``--ambiguity-ratio`` and ``--decisive-floor``: the guards of
    the acceptance rule (:class:`remmerg.local_merging.acceptance.AcceptRule`), shared by ``pair``
    and ``merge``."""
    from remmerg.local_merging.acceptance import AcceptRule

    rule = AcceptRule()
    p.add_argument("--ambiguity", type=float, default=rule.ambiguity, metavar="A",
                   help="refuse a placement when a distinct one scores within A of it "
                        f"(default {rule.ambiguity}; 0: the thesis's rule)")
    p.add_argument("--accept-overlap", type=float, default=rule.accept_overlap, metavar="F",
                   help="refuse a placement whose maps share less than F of the smaller map's "
                        f"known cells (default {rule.accept_overlap}; 0: the thesis's rule)")
    p.add_argument("--min-constraint", type=float, default=rule.min_constraint, metavar="C",
                   help="refuse a placement whose shared walls pin it in one direction only: "
                        "the weaker direction's share of the wall evidence below C (a stretch "
                        f"of corridor; default {rule.min_constraint}; 0: the thesis's rule)")
    p.add_argument("--min-shared-walls", type=float, default=rule.min_shared_walls, metavar="M",
                   help="refuse a placement that rests on less than M metres of wall (the mean "
                        "of both maps' walls on the other's known cells): a metre of wall fits "
                        f"in many places (default {rule.min_shared_walls}; 0: the thesis's rule)")
    p.add_argument("--ambiguity-ratio", type=float, default=rule.ambiguity_ratio, metavar="R",
                   help="a rival within the --ambiguity margin is still not ambiguous when it "
                        "leaves R times the best's disagreement (1 - score) unexplained "
                        f"(default {rule.ambiguity_ratio}; 0: the fixed margin alone)")
    p.add_argument("--decisive-floor", type=float, default=rule.decisive_floor, metavar="S",
                   help="a best scoring at least S but under the threshold is accepted when it "
                        "passes every guard and its best distinct rival leaves R "
                        "(--ambiguity-ratio) times its disagreement: the evidence of a noisier "
                        f"sensor's maps (default {rule.decisive_floor}; 0: the threshold alone)")


def check_guard_options(a: argparse.Namespace) -> None:
    """UsageError unless the guard options of :func:`add_guard_options` lie in [0, 1]."""
    for flag, v in (("--ambiguity", a.ambiguity), ("--accept-overlap", a.accept_overlap),
                    ("--min-constraint", a.min_constraint), ("--decisive-floor", a.decisive_floor)):
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise UsageError(f"{flag} must lie in [0, 1], got {v}")
    if not (math.isfinite(a.ambiguity_ratio) and a.ambiguity_ratio >= 0.0):
        raise UsageError(f"--ambiguity-ratio must be >= 0, got {a.ambiguity_ratio}")
    if not (math.isfinite(a.min_shared_walls) and a.min_shared_walls >= 0.0):
        raise UsageError(f"--min-shared-walls must be >= 0 metres, got {a.min_shared_walls}")


def shared_maps() -> Path:
    """The development maps: ``$REMMERG_MAPS``, else ``../shared/maps`` beside the
    repository (where the benchmarks and tests expect them)."""
    env = os.environ.get("REMMERG_MAPS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "maps"


def check_out_dir(path: Path | None, option: str = "--out") -> None:
    """Fail early (UsageError) when an output directory cannot be one: it is a file."""
    if path is None:
        return
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise UsageError(f"{option} {path}: {p} exists and is not a directory")
            return


def check_map_file(path: Path | str, what: str = "map") -> Path:
    """Fail early (UsageError) when a map YAML path names a directory or nothing."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{p}: is a directory, not a {what} YAML")
    if not p.exists():
        raise UsageError(f"{p}: {what} YAML not found")
    return p


def write_trinary(grid: OccupancyGrid, path: Path) -> Path:
    """Write the tri-state view as a standard map_saver file: PGM 0 / 254 / 205 and the
    default thresholds (0.65 / 0.196), whatever thresholds the grid carries, so any
    ROS tool reads it exactly as remmerg does."""
    from remmerg.maps.grid import OccupancyGrid as Grid
    from remmerg.maps.mapio import write_map

    return write_map(Grid.from_states(grid.states(), grid.resolution, grid.origin), path)


def cli_entry(prog: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Wrap a ``main(argv)``: bad input -> one line on stderr and exit 2; a bug -> exit 1.

    Set ``REMMERG_DEBUG=1`` to see the traceback of bad-input errors too.
    """

    def deco(fn: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> int:
            try:
                return int(fn(*args, **kwargs) or 0)
            except (RemmergError, OSError) as exc:
                if os.environ.get("REMMERG_DEBUG"):
                    traceback.print_exc()
                msg = str(exc) if not isinstance(exc, OSError) or not exc.filename else \
                    f"{exc.filename}: {exc.strerror}"
                print(f"{prog}: error: {' '.join(msg.split())}", file=sys.stderr)
                return 2
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return 130
            except Exception:  # noqa: BLE001 - the last line of defence of a CLI
                traceback.print_exc()
                print(f"{prog}: internal error (please report it)", file=sys.stderr)
                return 1

        return wrapper

    return deco


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    return o


def print_json(obj: Any) -> None:
    """Print exactly one JSON object on stdout."""
    sys.stdout.write(json.dumps(_finite(obj), default=_json_default, allow_nan=False) + "\n")
    sys.stdout.flush()


def progress(items: Iterable[T], *, total: int | None = None, desc: str = "",
             stream: Any = None, enabled: bool | None = None) -> Iterator[T]:
    """A progress bar on stderr (only when stderr is a terminal, unless ``enabled``)."""
    stream = stream or sys.stderr
    if enabled is None:
        enabled = stream.isatty()
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    if not enabled:
        yield from items
        return
    start = time.monotonic()
    last = 0.0
    n = 0
    for n, item in enumerate(items, 1):
        yield item
        now = time.monotonic()
        if now - last >= 0.1 or (total is not None and n == total):
            last = now
            el = now - start
            if total:
                frac = n / total
                bar = "#" * int(30 * frac)
                eta = el / frac - el if frac > 0 else 0.0
                stream.write(f"\r{desc} [{bar:<30}] {n}/{total} {el:5.1f}s eta {eta:5.1f}s")
            else:
                stream.write(f"\r{desc} {n} {el:5.1f}s")
            stream.flush()
    if n:
        stream.write("\n")
        stream.flush()

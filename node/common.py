"""Process plumbing shared by the node commands: exit codes, logging, stop signals.

(``node`` never imports ``tools``, so this mirrors ``tools.common.cli_entry``.)
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from typing import Any

from remmerg.errors import RemmergError

__all__ = ["NodeUsageError", "chunk_arg", "run_cli", "setup_logging", "stop_on_signals"]


class NodeUsageError(RemmergError, ValueError):
    """Bad flags or inputs of a node: one line on stderr, exit status 2."""


def chunk_arg(name: str, what: str) -> str:
    """Validate an id given on the command line as a key chunk (NodeUsageError if not)."""
    from remmerg.codec.keys import check_chunk

    try:
        return check_chunk(name, what)
    except ValueError as exc:
        raise NodeUsageError(str(exc)) from None


def run_cli(prog: str, fn: Callable[[], int]) -> int:
    """Run ``fn``: bad input -> one line and exit 2; Ctrl-C -> 130; a bug -> traceback, exit 1."""
    try:
        return int(fn() or 0)
    except (RemmergError, OSError) as exc:
        if os.environ.get("REMMERG_DEBUG"):
            traceback.print_exc()
        msg = f"{exc.filename}: {exc.strerror}" if isinstance(exc, OSError) and exc.filename \
            else str(exc)
        print(f"{prog}: error: {' '.join(msg.split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception:  # noqa: BLE001 - the last line of defence of a process
        traceback.print_exc()
        print(f"{prog}: internal error (please report it)", file=sys.stderr)
        return 1


def setup_logging(level: str, name: str) -> None:
    """One-line logs on stderr, prefixed with the node's name."""
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO), stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s", force=True)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (call from the main thread)."""
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop

"""``remmerg router``: a Zenoh router for fleets that span several machines.

No ``zenohd`` binary ships with the Python package, so this is a Python Zenoh
session in ``router`` mode: it routes every key between the peers and clients
connected to it, and between routers connected to each other. Robots on Wi-Fi
connect to it (``remmerg robot --mode client --connect tcp/ROUTER:7447``); TLS,
user/password authentication and access control are set in its JSON5 file
(``--config``), as ``docs/service.md`` shows. By default it listens on
``tcp/127.0.0.1:7447`` only; give ``--listen tcp/ADDRESS:7447`` (the router
host's LAN address) to serve other machines.

It declares ``remmerg/FLEET/alive/router/ID`` and logs the fleet's nodes (their
liveliness tokens) as they come and go. SIGINT / SIGTERM stop it, closing the session.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from typing import Any

import zenoh

from remmerg.codec.keys import alive_key

from .common import NodeUsageError, chunk_arg, run_cli, setup_logging, stop_on_signals
from .session import ZenohOptions, add_zenoh_args, open_session, zenoh_config, zenoh_options

__all__ = ["run", "main"]

log = logging.getLogger("remmerg.router")


def run(opts: ZenohOptions, *, router_id: str = "router", duration: float | None = None,
        stop: threading.Event | None = None) -> int:
    """Route until SIGINT/SIGTERM, ``stop`` or ``duration`` seconds."""
    stop = stop or stop_on_signals()
    if opts.mode is None:
        opts.mode = "router"
    try:
        conf = zenoh_config(opts)
    except ValueError as exc:  # a malformed endpoint or setting: bad usage, not a bug
        raise NodeUsageError(str(exc).split(" at /", 1)[0]) from None
    with open_session(conf) as session:
        token = session.liveliness().declare_token(alive_key(opts.fleet, "router", router_id))

        def on_token(sample: Any) -> None:  # logging only: short enough for a callback
            what = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
            log.info("%s %s", str(sample.key_expr).split("/alive/", 1)[-1].replace("/", " "), what)

        watch = session.liveliness().declare_subscriber(alive_key(opts.fleet), on_token, history=True)
        log.info("router %s up (zid %s), mode %s", router_id, session.zid(), opts.mode)
        start = time.monotonic()
        while not stop.wait(0.5):
            if duration is not None and time.monotonic() - start >= duration:
                break
        watch.undeclare()
        token.undeclare()
    log.info("router %s stopped", router_id)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``remmerg router``."""
    p = argparse.ArgumentParser(
        prog="remmerg router", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="\n\n".join((__doc__ or "").split("\n\n")[:3]).split(": ", 1)[1]
        .replace("``", "").replace("a Zenoh", "A Zenoh", 1))
    p.add_argument("--id", dest="router_id", default="router", help="router id (default: router)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="(default INFO)")
    add_zenoh_args(p)
    a = p.parse_args(argv)

    def go() -> int:
        if a.duration is not None and not (math.isfinite(a.duration) and a.duration > 0):
            raise NodeUsageError(f"--duration must be a positive number, got {a.duration}")
        setup_logging(a.log_level, f"router[{a.router_id}]")
        opts = zenoh_options(a, hub=True)
        return run(opts, router_id=chunk_arg(a.router_id, "router id"), duration=a.duration)

    return run_cli("remmerg router", go)


if __name__ == "__main__":
    sys.exit(main())

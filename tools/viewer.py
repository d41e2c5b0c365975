"""``remmerg view``: a live web page of a fleet's global maps, rebuilt from tree + local maps.

The viewer subscribes to ``remmerg/FLEET/tree`` and ``remmerg/FLEET/map/*`` (and
queries both at start, so it shows the current state at once however late it
starts), watches the liveliness tokens under ``remmerg/FLEET/alive/**``, and
rebuilds every root's global map from the merger's hypothesis tree and the
robots' own local maps with :func:`remmerg.maps.render.render_global` — never from a
merged map shipped by anyone. The page is served on 127.0.0.1 by the standard
library's HTTP server; updates are pushed with Server-Sent Events.

Zenoh callbacks only queue raw payloads; one main loop decodes, updates the
:class:`~remmerg.tools.viewer_model.ViewerModel`, renders and notifies the page.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from remmerg.tools.common import UsageError, cli_entry
from remmerg.tools.viewer_model import MapEntry, ViewerModel
from remmerg.tools.viewer_snapshot import write_snapshot

from remmerg.codec.wire import check_envelope

__all__ = ["Viewer", "ViewerConfig", "make_server", "attach_zenoh", "main", "run"]

STATIC = Path(__file__).resolve().parent / "static"
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8", ".png": "image/png"}


def _to_dict(msg: Any) -> dict[str, Any]:
    """A decoded tree message as a plain dict (the wire module may return a dataclass)."""
    if isinstance(msg, Mapping):
        return dict(msg)
    for name in ("to_dict", "as_dict"):
        if callable(getattr(msg, name, None)):
            return dict(getattr(msg, name)())
    if hasattr(msg, "__dataclass_fields__"):
        return {k: getattr(msg, k) for k in msg.__dataclass_fields__}
    raise TypeError(f"cannot read a tree message of type {type(msg).__name__}")


def _default_decoders() -> tuple[Callable[[bytes], Any], Callable[[bytes], Any]]:
    from remmerg.codec.wire import decode_map, decode_tree

    return decode_tree, decode_map


class Viewer:
    """The viewer's main loop: a queue of raw messages in, a page model out.

    ``submit`` is thread-safe and cheap (Zenoh callbacks call it); :meth:`pump`
    runs on the main thread, decodes, applies, renders, and wakes page clients.
    Tests drive it in-process by calling ``submit`` / ``pump`` directly.
    """

    def __init__(self, model: ViewerModel, *, fleet: str = "default",
                 decode_tree: Callable[[bytes], Any] | None = None,
                 decode_map: Callable[[bytes], Any] | None = None) -> None:
        if decode_tree is None or decode_map is None:
            dt, dm = _default_decoders()
            decode_tree, decode_map = decode_tree or dt, decode_map or dm
        self.model = model
        self.fleet = fleet
        self.decode_tree = decode_tree
        self.decode_map = decode_map
        self.inbox: queue.SimpleQueue[tuple[str, str, Any]] = queue.SimpleQueue()
        self.changed = threading.Condition()
        self.page_json = b"{}"
        self.revision = -1
        self.last_update_bytes = 0
        self.last_update_seconds = 0.0
        self.stopping = threading.Event()
        self.clients = 0  # open /events streams
        self._publish(time.perf_counter())  # a page (empty) before any message

    # -- input (any thread) ---------------------------------------------------
    def submit(self, kind: str, key: str, payload: Any) -> None:
        """Queue one message: kind ``tree``/``map`` with bytes, or ``alive`` with a bool."""
        self.inbox.put((kind, key, payload))

    # -- main loop --------------------------------------------------------------
    def _apply(self, kind: str, key: str, payload: Any) -> bool:
        """Decode and apply one message; False when it was malformed (counted)."""
        m = self.model
        if kind == "alive":
            parts = key.split("/")
            if len(parts) >= 5:
                m.set_alive(parts[3], "/".join(parts[4:]), bool(payload))
            return True
        try:
            if kind == "tree":
                tree = _to_dict(self.decode_tree(payload))
                if tree.get("fleet", self.fleet) != self.fleet:
                    raise ValueError(f"tree of fleet {tree.get('fleet')!r}")
                m.set_tree(tree)
            elif kind == "map":
                msg = self.decode_map(payload)
                robot = str(msg.robot)
                if key.rsplit("/", 1)[-1] != robot:
                    raise ValueError(f"map of robot {robot!r} on another robot's key")
                if getattr(msg, "fleet", self.fleet) != self.fleet:
                    raise ValueError(f"map of fleet {msg.fleet!r}")
                m.set_map(MapEntry(robot, int(msg.version), msg.grid, getattr(msg, "pose", None),
                                   float(getattr(msg, "stamp", 0.0) or 0.0)))
        except Exception as exc:  # noqa: BLE001 - any malformed message is counted and dropped
            self._malformed(key, exc)
            return False
        return True

    def _apply_newest(self, items: list[tuple[str, str, Any]]) -> None:
        """Apply the newest message of one key that decodes; check the rest cheaply."""
        rest = list(items)
        while rest:
            if self._apply(*rest.pop()):
                break
        for kind, key, payload in rest:
            try:
                check_envelope(payload, kind)
            except Exception as exc:  # noqa: BLE001 - counted like any malformed message
                self._malformed(key, exc)

    def _malformed(self, key: str, exc: Exception) -> None:
        m = self.model
        m.count_malformed(key, f"{type(exc).__name__}: {exc}")
        n = m.malformed[key]
        if n <= 5 or n & (n - 1) == 0:  # a flood logs the first few, then at powers of 2
            print(f"remmerg view: dropped malformed message #{n} on {key}: {exc}", file=sys.stderr)

    def pump(self, timeout: float = 0.2) -> bool:
        """Wait up to ``timeout`` for messages, apply all queued, re-render; True if the page changed."""
        try:
            first = self.inbox.get(timeout=timeout)
        except queue.Empty:
            first = None
        start = time.perf_counter()
        batch = [first] if first is not None else []
        while True:  # coalesce a burst into one render
            try:
                batch.append(self.inbox.get_nowait())
            except queue.Empty:
                break
        # Maps and trees are states, not streams: only the newest valid message per
        # key matters, so a burst fully decodes each key's newest (falling back to
        # older ones while they fail); the older ones get the cheap envelope check,
        # so a flood of garbage is counted message by message. Liveliness keeps order.
        per_key: dict[str, list[tuple[str, str, Any]]] = {}
        for item in batch:
            if item[0] == "alive":
                self._apply(*item)
            else:
                per_key.setdefault(item[1], []).append(item)
        for items in per_key.values():
            self._apply_newest(items)
        if not self.model.refresh():
            return False
        self._publish(start)
        return True

    def _publish(self, start: float) -> None:
        self.model.refresh()
        body = json.dumps(self.model.page(), default=_json_default, allow_nan=False).encode()
        with self.changed:
            self.page_json = body
            self.revision = self.model.revision
            self.last_update_bytes = len(body) + self.model.last_image_bytes
            self.last_update_seconds = time.perf_counter() - start
            self.changed.notify_all()

    def stop(self) -> None:
        self.stopping.set()
        with self.changed:
            self.changed.notify_all()


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "as_dict"):
        return o.as_dict()
    return str(o)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - base signature
        pass  # one line per image request would drown the terminal

    def _send(self, code: int, body: bytes, ctype: str, *, cache: str = "no-cache") -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:  # noqa: N802 - http.server naming
        self.do_GET()

    def do_GET(self) -> None:  # noqa: N802 - http.server naming
        v = self.server.viewer
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            page = (STATIC / "index.html").read_text(encoding="utf-8")
            state = v.page_json.decode().replace("</", "<\\/")
            self._send(200, page.replace("__INITIAL_STATE__", state).encode(), _CONTENT_TYPES[".html"])
        elif path.startswith("/static/") and "/" not in path[8:] and (STATIC / path[8:]).is_file():
            f = STATIC / path[8:]
            self._send(200, f.read_bytes(), _CONTENT_TYPES.get(f.suffix, "application/octet-stream"))
        elif path == "/api/state":
            self._send(200, v.page_json, "application/json")
        elif path.startswith("/img/"):
            png = v.model.image(path[5:])
            if png is None:
                self._send(404, b"no such image (superseded)\n", "text/plain")
            else:  # image names carry a content key: they never change
                self._send(200, png, "image/png", cache="public, max-age=86400, immutable")
        elif path == "/api/health":
            body = json.dumps({"revision": v.revision, "clients": v.clients,
                               "tree_version": (v.model.tree or {}).get("version"),
                               "malformed": sum(v.model.malformed.values())}).encode()
            self._send(200, body, "application/json")
        elif path == "/events":
            self._events()
        else:
            self._send(404, b"not found\n", "text/plain")

    def _events(self) -> None:
        """Server-Sent Events: the full page state at each new revision, a ping every 15 s.

        ``/events?limit=N`` ends the stream after N states (and asks the browser not to
        reconnect for a day): for scripts, and for headless browsers that wait for idle.
        """
        v = self.server.viewer
        query = parse_qs(urlsplit(self.path).query)
        try:
            limit = int(query.get("limit", ["0"])[0])
        except ValueError:
            limit = 0
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-cache")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        with v.changed:
            v.clients += 1
        try:
            if limit > 0:
                self.wfile.write(b"retry: 86400000\n\n")
            self._stream(limit)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page went away
        finally:
            with v.changed:
                v.clients -= 1

    def _stream(self, limit: int) -> None:
        v = self.server.viewer
        sent, count, last_write = -1, 0, time.monotonic()
        while not v.stopping.is_set() and not (0 < limit <= count):
            with v.changed:
                v.changed.wait_for(lambda s=sent: v.revision != s or v.stopping.is_set(), timeout=1.0)
                rev, body = v.revision, v.page_json
            if v.stopping.is_set() or self._peer_closed():
                break
            if rev != sent:
                self.wfile.write(b"id: %d\ndata: %s\n\n" % (rev, body))
                sent, count = rev, count + 1
            elif time.monotonic() - last_write >= 15.0:
                self.wfile.write(b": ping\n\n")
            else:
                continue
            self.wfile.flush()
            last_write = time.monotonic()

    def _peer_closed(self) -> bool:
        """An event-stream client never sends after its request: readable means it hung up."""
        try:
            readable, _, _ = select.select([self.connection], [], [], 0)
        except (OSError, ValueError):
            return True
        return bool(readable)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, addr: tuple[str, int], viewer: Viewer) -> None:
        self.viewer = viewer
        super().__init__(addr, _Handler)


def make_server(viewer: Viewer, host: str = "127.0.0.1", port: int = 0) -> ThreadingHTTPServer:
    """An HTTP server for the page (not started: call ``serve_forever`` on a thread)."""
    return _Server((host, port), viewer)


def attach_zenoh(viewer: Viewer, session: Any, fleet: str) -> list[Any]:
    """Subscribe the viewer to a fleet's keys on an open session and query the current state.

    Declares the liveliness token ``remmerg/FLEET/alive/viewer/view-PID``. Returns the
    declared entities (keep them referenced; they close with the session).
    """
    import zenoh

    base = f"remmerg/{fleet}"

    def on_sample(kind: str) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            viewer.submit(kind, str(sample.key_expr), sample.payload.to_bytes())
        return cb

    def on_alive(sample: Any) -> None:
        viewer.submit("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def on_reply(kind: str) -> Callable[[Any], None]:
        def cb(reply: Any) -> None:
            ok = reply.ok
            if ok is not None:
                viewer.submit(kind, str(ok.key_expr), ok.payload.to_bytes())
        return cb

    subs = [
        # the viewer shows up in every node's view of the fleet (mergers ignore the role)
        session.liveliness().declare_token(f"{base}/alive/viewer/view-{os.getpid()}"),
        session.declare_subscriber(f"{base}/tree", on_sample("tree")),
        session.declare_subscriber(f"{base}/map/*", on_sample("map")),
        session.liveliness().declare_subscriber(f"{base}/alive/**", on_alive, history=True),
    ]
    # Late joiners: whatever is already published is answered by the queryables.
    session.get(f"{base}/tree", on_reply("tree"), timeout=5.0)
    session.get(f"{base}/map/*", on_reply("map"), timeout=5.0)
    return subs


@dataclass
class ViewerConfig:
    """Everything ``run`` needs; built from the command line by :func:`main`."""

    zenoh_args: argparse.Namespace
    fleet: str = "default"
    host: str = "127.0.0.1"
    port: int = 8765
    snapshot: Path | None = None
    timeout: float | None = None
    max_pixels: int = 2048


def run(config: ViewerConfig) -> int:
    """Run the viewer until SIGINT/SIGTERM (or ``--timeout``), or write one snapshot."""
    from remmerg.node.session import open_session, zenoh_options

    viewer = Viewer(ViewerModel(fleet=config.fleet, max_pixels=config.max_pixels), fleet=config.fleet)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    deadline = None if config.timeout is None else time.monotonic() + config.timeout
    server = None
    with open_session(zenoh_options(config.zenoh_args)) as session:
        # keep the entities referenced: a dropped liveliness token is withdrawn at once
        keep = attach_zenoh(viewer, session, config.fleet)
        if config.snapshot is None:
            try:
                server = make_server(viewer, config.host, config.port)
            except OSError as exc:
                raise UsageError(f"cannot serve on {config.host}:{config.port}: {exc.strerror}") from exc
            port = server.server_address[1]
            threading.Thread(target=server.serve_forever, name="viewer-http", daemon=True).start()
            print(f"http://{config.host}:{port}/", flush=True)
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                viewer.pump(0.2)
                if config.snapshot is not None and viewer.model.complete():
                    break
        finally:
            viewer.stop()
            if server is not None:
                server.shutdown()
                server.server_close()
            del keep
    if config.snapshot is not None:
        return _finish_snapshot(viewer.model, config.snapshot)
    return 0


def _finish_snapshot(model: ViewerModel, out: Path) -> int:
    model.refresh()
    if model.tree is None:
        print("remmerg view: error: no tree received before the timeout", file=sys.stderr)
        return 1
    if model.missing():
        print(f"remmerg view: warning: snapshot without {', '.join(model.missing())} "
              "(not received before the timeout)", file=sys.stderr)
    write_snapshot(model, out)
    print(str(out), flush=True)
    return 0


def _parser() -> argparse.ArgumentParser:
    from remmerg.node.session import add_zenoh_args

    p = argparse.ArgumentParser(
        prog="remmerg view",
        description="Live web viewer of a fleet's global maps, rebuilt from the merger's "
                    "hypothesis tree plus the robots' local maps.")
    add_zenoh_args(p)
    p.add_argument("--port", type=int, default=8765, help="HTTP port (0 picks a free one; default 8765)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP address to serve on (default 127.0.0.1)")
    p.add_argument("--snapshot", type=Path, metavar="OUT.png",
                   help="wait for a tree and its maps, write one picture, exit")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="stop after S seconds (with --snapshot: the longest wait; default 30)")
    p.add_argument("--max-pixels", type=int, default=2048,
                   help="largest side of a displayed map; bigger ones are downscaled (default 2048)")
    return p


@cli_entry("remmerg view")
def main(argv: list[str] | None = None) -> int:
    """Parse the command line and :func:`run` the viewer."""
    args = _parser().parse_args(argv)
    timeout = args.timeout
    if timeout is None and args.snapshot is not None:
        timeout = 30.0
    if timeout is not None and timeout <= 0:
        raise UsageError("--timeout must be positive")
    if not 0 <= args.port < 65536:
        raise UsageError(f"--port must be in 0..65535, got {args.port}")
    fleet = getattr(args, "fleet", "default") or "default"
    return run(ViewerConfig(args, fleet=fleet, host=args.host, port=args.port, snapshot=args.snapshot,
                            timeout=timeout, max_pixels=max(64, args.max_pixels)))


if __name__ == "__main__":
    sys.exit(main())

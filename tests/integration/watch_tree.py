"""A subscriber process for the integration tests: logs every tree message it sees.

Usage: python watch_tree.py --fleet F --connect E --out FILE.jsonl
Each decoded tree becomes one JSON line (src "put" for published samples, "query"
for answers to the query it repeats every second; version, epoch, merger_id,
largest, map_versions); malformed ones become {"malformed": reason}. Stops on SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time

from remmerg.node.session import Mailbox, add_zenoh_args, open_session, zenoh_config

from remmerg.codec.keys import tree_key
from remmerg.codec.wire import decode_tree
from remmerg.errors import WireFormatError


def _record(payload: bytes, src: str) -> dict:
    try:
        t = decode_tree(payload)
    except WireFormatError as exc:
        return {"src": src, "malformed": str(exc)}
    return {"src": src, "version": t.version, "epoch": t.epoch, "merger_id": t.merger_id,
            "largest": t.largest, "map_versions": t.map_versions}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    add_zenoh_args(p)
    a = p.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    box, replies = Mailbox(), Mailbox()
    with open_session(zenoh_config(a)) as s, open(a.out, "w") as out:
        sub = s.declare_subscriber(tree_key(a.fleet), box.on_sample)
        next_query = 0.0
        while not stop.is_set():
            box.wait(0.1)
            if time.monotonic() >= next_query:  # a late joiner also asks for the latest
                s.get(tree_key(a.fleet), handler=replies.on_reply, timeout=1.0)
                next_query = time.monotonic() + 1.0
            for src, mailbox in (("put", box), ("query", replies)):
                for _key, payload in mailbox.take()[0]:
                    out.write(json.dumps(_record(payload, src)) + "\n")
            out.flush()
        sub.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

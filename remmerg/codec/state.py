"""The engine's persisted state as msgpack bytes (schema :data:`STATE_SCHEMA`).

The state holds the hypothesis tree, the rejected list, the merge history, the
parameters, the running local-merge time, the map versions and the recent merge
log -- not the map cells, which the robots publish. After :func:`unpack_state`,
give the engine its maps again (``update_map`` with the same versions) and it
continues exactly where the saved one stopped.
"""

from __future__ import annotations

from typing import Any

import msgpack

from ..errors import WireFormatError
from ..global_merging.engine import STATE_SCHEMA, Engine
from ..local_merging.local_merger import LocalMerger

__all__ = ["STATE_SCHEMA", "pack_state", "unpack_state", "state_from_bytes"]


def pack_state(engine: Engine) -> bytes:
    """The engine's state (:meth:`Engine.to_state`) as msgpack bytes."""
    return msgpack.packb(engine.to_state(), use_bin_type=True)


def state_from_bytes(data: bytes) -> dict[str, Any]:
    """Decode msgpack bytes into a state dict (schema-checked, not yet an engine)."""
    try:
        state = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError) as exc:
        raise WireFormatError(f"engine state is not valid msgpack: {exc}") from exc
    if not isinstance(state, dict):
        raise WireFormatError(f"engine state must be a map, got {type(state).__name__}")
    if state.get("schema") != STATE_SCHEMA:
        raise WireFormatError(f"engine state schema {state.get('schema')!r}, expected {STATE_SCHEMA}")
    return state


def unpack_state(data: bytes, merger: LocalMerger | None = None) -> Engine:
    """An engine from :func:`pack_state` bytes; ``WireFormatError`` if malformed."""
    return Engine.from_state(state_from_bytes(data), merger)

"""Wire schemas of remote local merges (merger <-> ``remmerg worker``), schema 1.

Key: ``remmerg/FLEET/work/WORKER/merge`` (:func:`work_key`), a queryable of each
worker; the worker's liveliness token is ``remmerg/FLEET/alive/worker/WORKER``.
The merger queries one worker's key per request (``session.get`` with the
request as payload) and reads one reply.

Request (``kind: "merge_request"``)::

    id: str                  the requester's id of this request (<= 256 chars)
    merger: str              local merger name (``get_merger``)
    options: {field: scalar} every MergeOptions field
    rejected: [[x, y, yaw]]  the pair's rejected transforms (b -> a), <= 10000
    a, b: {"hash": str, "map": bytes | nil}
                             the content hash of each map
                             (:func:`remmerg.global_merging.proposer.content_hash`) and,
                             unless the worker has it cached, the map as a lossless
                             map message (:func:`remmerg.codec.wire.encode_map`, ``f32z``)

Replies: ``kind: "merge_reply"``::

    id, a, b: str            the request's id and the two hashes, echoed
    merger, reason: str      candidates, skipped: [[x, y, yaw, score, s_occ, s_free,
                             overlap_cells, merger]]   (each <= 1024)
    seconds: float           the worker's compute time

or ``kind: "merge_missing"`` (``id``, ``missing: [hash]``): the worker does not hold
those maps; the merger sends the request again with them.

Decoders check everything (types, sizes, finiteness, that an inlined map has
the hash it claims) and raise :class:`~remmerg.errors.WireFormatError`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import msgpack

from ..errors import WireFormatError
from ..global_merging.proposer import ProposalRequest, content_hash
from ..local_merging.local_merger import Candidate, MergeOptions, MergeResult
from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .fields import MAX_STR, as_float, as_int, as_pose, need
from .keys import check_chunk
from .wire import MAX_MAP_BYTES, decode_map, encode_map
from .wire import _unpack as unpack_envelope

__all__ = ["MAX_CANDIDATES", "MergeReply", "WorkRequest", "decode_reply", "decode_request",
           "encode_missing", "encode_reply", "encode_request", "work_key"]

SCHEMA = 1
MAX_REJECTED = 10_000
MAX_CANDIDATES = 1024
MAX_REQUEST_BYTES = 2 * MAX_MAP_BYTES + (1 << 20)
MAX_REPLY_BYTES = 1 << 20
_HASH_LEN = 40


def work_key(fleet: str, worker: str = "*") -> str:
    """``remmerg/FLEET/work/WORKER/merge`` (``*``: every worker)."""
    w = worker if worker == "*" else check_chunk(worker, "worker id")
    return f"remmerg/{check_chunk(fleet, 'fleet')}/work/{w}/merge"


@dataclass(frozen=True)
class WorkRequest:
    """A decoded request; a side's grid is None when only its hash came."""

    id: str
    merger: str
    options: MergeOptions
    rejected: tuple[Rigid2D, ...]
    a_hash: str
    b_hash: str
    a: OccupancyGrid | None
    b: OccupancyGrid | None


@dataclass(frozen=True)
class MergeReply:
    """A decoded reply: the result, or the hashes the worker lacks."""

    id: str
    a_hash: str = ""
    b_hash: str = ""
    result: MergeResult | None = None
    missing: tuple[str, ...] = ()
    seconds: float = 0.0


def _map_side(grid: OccupancyGrid, digest: str, inline: bool) -> dict[str, Any]:
    data = encode_map("c" + digest[:32], 0, grid, stamp=0.0, lossless=True, level=1) \
        if inline else None
    return {"hash": digest, "map": data}


def encode_request(req: ProposalRequest, rid: str, *, inline_a: bool, inline_b: bool) -> bytes:
    """Pack ``req`` (maps inlined where asked)."""
    msg = {"schema": SCHEMA, "kind": "merge_request", "id": rid, "merger": req.merger,
           "options": {f.name: getattr(req.options, f.name) for f in fields(MergeOptions)},
           "rejected": [[t.x, t.y, t.yaw] for t in req.rejected],
           "a": _map_side(req.a, req.a_hash, inline_a), "b": _map_side(req.b, req.b_hash, inline_b)}
    return msgpack.packb(msg, use_bin_type=True)


def _hash(v: Any, where: str) -> str:
    if not isinstance(v, str) or len(v) != _HASH_LEN or any(c not in "0123456789abcdef" for c in v):
        raise WireFormatError(f"{where} must be a {_HASH_LEN}-digit hex content hash")
    return v


def _id(v: Any) -> str:
    if not isinstance(v, str) or not 0 < len(v) <= MAX_STR:
        raise WireFormatError(f"id must be a string of 1-{MAX_STR} chars")
    return v


def _side(v: Any, where: str) -> tuple[str, OccupancyGrid | None]:
    if not isinstance(v, dict):
        raise WireFormatError(f"{where} must be a map")
    digest = _hash(v.get("hash"), f"{where}.hash")
    data = v.get("map")
    if data is None:
        return digest, None
    grid = decode_map(data).grid
    if content_hash(grid) != digest:
        raise WireFormatError(f"{where}: the map does not have the hash it claims")
    return digest, grid


def _options(v: Any) -> MergeOptions:
    if not isinstance(v, dict):
        raise WireFormatError("options must be a map")
    kw: dict[str, Any] = {}
    for f in fields(MergeOptions):
        if f.name not in v:
            raise WireFormatError(f"options lack {f.name!r}")
        x, default = v[f.name], f.default
        if x is None and f.name in ("seed", "time_budget"):
            kw[f.name] = None
        elif isinstance(default, int) and not isinstance(default, bool) or f.name == "seed":
            kw[f.name] = as_int(x, f"options.{f.name}", -(2 ** 63), 2 ** 63 - 1)
        else:
            kw[f.name] = as_float(x, f"options.{f.name}")
    try:
        return MergeOptions(**kw)
    except (TypeError, ValueError) as exc:
        raise WireFormatError(f"invalid options: {exc}") from None


def decode_request(data: bytes) -> WorkRequest:
    """Unpack and validate a request (inlined maps are checked against their hashes)."""
    m = unpack_envelope(data, MAX_REQUEST_BYTES, "merge_request")
    rej = need(m, "rejected", list)
    if len(rej) > MAX_REJECTED:
        raise WireFormatError(f"more than {MAX_REJECTED} rejected transforms")
    merger = need(m, "merger", str)
    if not 0 < len(merger) <= MAX_STR:
        raise WireFormatError("merger must be a short name")
    a_hash, a = _side(m.get("a"), "a")
    b_hash, b = _side(m.get("b"), "b")
    return WorkRequest(_id(m.get("id")), merger, _options(m.get("options")),
                       tuple(as_pose(t, f"rejected[{i}]") for i, t in enumerate(rej)),
                       a_hash, b_hash, a, b)


def _cand_row(c: Candidate) -> list[Any]:
    t = c.transform
    return [t.x, t.y, t.yaw, c.score, c.s_occ, c.s_free, int(c.overlap_cells), c.merger]


def encode_reply(rid: str, a_hash: str, b_hash: str, result: MergeResult, seconds: float) -> bytes:
    """Pack a worker's result."""
    msg = {"schema": SCHEMA, "kind": "merge_reply", "id": rid, "a": a_hash, "b": b_hash,
           "merger": result.merger, "reason": result.reason[:4096],
           "candidates": [_cand_row(c) for c in result.candidates],
           "skipped": [_cand_row(c) for c in result.skipped], "seconds": float(seconds)}
    return msgpack.packb(msg, use_bin_type=True)


def encode_missing(rid: str, missing: list[str]) -> bytes:
    """Pack "I do not hold these maps"."""
    return msgpack.packb({"schema": SCHEMA, "kind": "merge_missing", "id": rid,
                          "missing": list(missing)}, use_bin_type=True)


def _cands(v: Any, where: str) -> tuple[Candidate, ...]:
    if not isinstance(v, list) or len(v) > MAX_CANDIDATES:
        raise WireFormatError(f"{where} must be a list of at most {MAX_CANDIDATES}")
    out = []
    for i, row in enumerate(v):
        w = f"{where}[{i}]"
        if not isinstance(row, list) or len(row) != 8 or not isinstance(row[7], str) \
                or len(row[7]) > MAX_STR:
            raise WireFormatError(f"{w} must be [x, y, yaw, score, s_occ, s_free, overlap, merger]")
        x, y, yaw, score, s_occ, s_free = (as_float(row[k], f"{w}[{k}]") for k in range(6))
        if not all(0.0 <= s <= 1.0 for s in (score, s_occ, s_free)):
            raise WireFormatError(f"{w}: scores must lie in [0, 1]")
        out.append(Candidate(Rigid2D(x, y, yaw), score, s_occ, s_free,
                             as_int(row[6], f"{w}[6]"), row[7]))
    return tuple(out)


def decode_reply(data: bytes) -> MergeReply:
    """Unpack and validate a reply of either kind."""
    try:
        kind = msgpack.unpackb(bytes(data), raw=False).get("kind") \
            if isinstance(data, bytes | bytearray) and len(data) <= MAX_REPLY_BYTES else None
    except Exception:  # noqa: BLE001 - the envelope check below names the problem
        kind = None
    if kind == "merge_missing":
        m = unpack_envelope(data, MAX_REPLY_BYTES, "merge_missing")
        miss = need(m, "missing", list)
        if len(miss) > 2:
            raise WireFormatError("missing lists more than two maps")
        return MergeReply(_id(m.get("id")), missing=tuple(_hash(h, "missing") for h in miss))
    m = unpack_envelope(data, MAX_REPLY_BYTES, "merge_reply")
    reason = m.get("reason", "")
    merger = m.get("merger", "")
    if not isinstance(reason, str) or len(reason) > 4096 or not isinstance(merger, str) \
            or len(merger) > MAX_STR:
        raise WireFormatError("reason and merger must be strings")
    result = MergeResult(_cands(m.get("candidates"), "candidates"), reason, merger, {},
                         _cands(m.get("skipped"), "skipped"))
    return MergeReply(_id(m.get("id")), _hash(m.get("a"), "a"), _hash(m.get("b"), "b"), result,
                      seconds=max(0.0, as_float(m.get("seconds", 0.0), "seconds")))

"""Field validators of the wire decoders (:mod:`remmerg.codec.wire`).

Each takes a decoded msgpack value and where it sits in the message (for the
error), and returns it typed, or raises :class:`~remmerg.errors.WireFormatError`.
"""

from __future__ import annotations

import math
from typing import Any

from ..errors import WireFormatError
from ..maps.transform import Rigid2D
from .keys import CHUNK

__all__ = ["MAX_ITEMS", "MAX_STR", "as_chunk", "as_float", "as_int", "as_number", "as_pose",
           "as_scalar", "as_str", "need", "need_map", "records"]

MAX_ITEMS = 100_000
MAX_STR = 256


def need(d: dict[str, Any], key: str, typ: type, where: str = "message") -> Any:
    if key not in d:
        raise WireFormatError(f"{where} lacks field {key!r}")
    v = d[key]
    if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
        raise WireFormatError(f"{where}.{key} must be {typ.__name__}, got {type(v).__name__}")
    return v


def need_map(v: Any, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise WireFormatError(f"{where} must be a map, got {type(v).__name__}")
    return v


def as_float(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireFormatError(f"{where} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise WireFormatError(f"{where} is not finite")
    return f


def as_number(v: Any, where: str) -> int | float:
    """A finite number, keeping integers integers."""
    if isinstance(v, int) and not isinstance(v, bool):
        return v
    return as_float(v, where)


def as_int(v: Any, where: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise WireFormatError(f"{where} must be an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def as_str(v: Any, where: str) -> str:
    if not isinstance(v, str) or not 0 < len(v) <= MAX_STR:
        raise WireFormatError(f"{where} must be a non-empty string of at most {MAX_STR} chars")
    return v


def as_chunk(v: Any, where: str) -> str:
    if not isinstance(v, str) or not CHUNK.match(v):
        raise WireFormatError(f"{where} must be a key chunk (letters, digits, '_.-'), got {v!r}")
    return v


def as_pose(v: Any, where: str) -> Rigid2D:
    if not isinstance(v, list) or len(v) != 3:
        raise WireFormatError(f"{where} must be [x, y, yaw]")
    return Rigid2D(*(as_float(x, f"{where}[{i}]") for i, x in enumerate(v)))


def as_scalar(v: Any, where: str) -> Any:
    if v is None or isinstance(v, bool | int):
        return v
    if isinstance(v, float):
        return as_float(v, where)
    if isinstance(v, str):
        if len(v) > 4096:
            raise WireFormatError(f"{where} is a string over 4096 chars")
        return v
    raise WireFormatError(f"{where} must be a scalar, got {type(v).__name__}")


def records(v: Any, where: str, numeric: tuple[str, ...], text: tuple[str, ...],
             limit: int = MAX_ITEMS) -> list[dict[str, Any]]:
    """A list of maps with required numeric / string fields; extras must be scalars."""
    if not isinstance(v, list) or len(v) > limit:
        raise WireFormatError(f"{where} must be a list of at most {limit} entries")
    out = []
    for i, rec in enumerate(v):
        w = f"{where}[{i}]"
        need_map(rec, w)
        for k in numeric:
            if k not in rec:
                raise WireFormatError(f"{w} lacks field {k!r}")
        for k in text:
            as_str(rec.get(k), f"{w}.{k}")
        clean = {}
        for k, x in rec.items():
            clean[k] = as_number(x, f"{w}.{k}") if k in numeric else as_scalar(x, f"{w}.{k}")
        out.append(clean)
    return out

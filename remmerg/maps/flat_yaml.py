"""The flat YAML of map_server map files, read without PyYAML.

A map YAML is nearly always a few ``key: value`` lines. Loading PyYAML for them
costs ~10 ms of every process that reads a map (``remmerg pair`` among them), so
:func:`flat_yaml` reads that flat form itself and gives exactly what
``yaml.safe_load`` gives, or None for anything else, which then goes to PyYAML
(:func:`remmerg.maps.mapio.read_map`), errors included.
"""

from __future__ import annotations

import re
from typing import Any

__all__ = ["flat_yaml"]


#: The flat form of a map_server YAML that :func:`flat_yaml` reads itself: lines
#: ``key: value`` at column 0, values plain scalars or flow lists of them, blank
#: lines and whole-line comments. Only ASCII printable characters and spaces.
_FLAT_KEY = re.compile(r"([A-Za-z_][A-Za-z0-9_]*):(?: +(.*?))? *")
_FLAT_INT = re.compile(r"[-+]?(?:0|[1-9][0-9]*)")
_FLAT_FLOAT = re.compile(r"[-+]?[0-9]+\.[0-9]*(?:[eE][-+][0-9]+)?")
_FLAT_WORD = re.compile(r"[A-Za-z][A-Za-z0-9_./-]*")
#: Plain words YAML 1.1 (PyYAML's safe loader) reads as booleans or null, not text.
_YAML_WORDS = frozenset(
    "yes Yes YES no No NO true True TRUE false False FALSE on On ON off Off OFF "
    "null Null NULL".split())
_NOT_SCALAR = object()


def _flat_scalar(s: str) -> Any:
    """A plain scalar as PyYAML's safe loader reads it, for the forms whose reading
    is certain: decimal ints, floats with a '.', words that are not booleans or
    null; ``_NOT_SCALAR`` for anything else."""
    if _FLAT_INT.fullmatch(s):
        return int(s)
    if _FLAT_FLOAT.fullmatch(s):
        return float(s)
    if _FLAT_WORD.fullmatch(s) and s not in _YAML_WORDS:
        return s
    return _NOT_SCALAR


def flat_yaml(text: str) -> dict[str, Any] | None:
    """The mapping of a map YAML in the flat form map_server files use (see
    ``_FLAT_KEY``), exactly as ``yaml.safe_load`` gives it; None for any other
    text (then PyYAML reads it, errors included). Saves loading PyYAML, ~10 ms of
    every process that reads a map."""
    doc: dict[str, Any] = {}
    for line in text.split("\n"):
        if not line.strip(" "):
            continue
        if line.lstrip(" ").startswith("#"):
            if not line.isascii() or not line.isprintable():
                return None
            continue
        m = _FLAT_KEY.fullmatch(line)
        if m is None or m.group(1) in _YAML_WORDS or not m.group(2):
            return None
        key, value = m.group(1), m.group(2)
        if value.startswith("["):
            if not value.endswith("]"):
                return None
            inner = value[1:-1].strip(" ")
            items = [_flat_scalar(v.strip(" ")) for v in inner.split(",")] if inner else []
            if any(v is _NOT_SCALAR for v in items):
                return None
            doc[key] = items
        else:
            v = _flat_scalar(value)
            if v is _NOT_SCALAR:
                return None
            doc[key] = v
    return doc or None

"""Map images: PGM / PPM through :mod:`.pnm`, PNG and the rest through OpenCV.

A PNG is checked before OpenCV sees it (chunk lengths, CRCs, an IEND, a complete
zlib stream in the IDAT chunks): OpenCV's PNG reader reports a damaged file
through libpng and its own log on stderr, which a caller cannot catch, and the
command line promises one line per error. The check turns every such file into a
:class:`~remmerg.errors.MapFormatError` naming the problem.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import MapFormatError
from .pnm import read_pnm

__all__ = ["PNM_SUFFIXES", "check_png", "read_image"]

PNM_SUFFIXES = {".pgm", ".pnm", ".ppm"}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png(data: bytes) -> None:
    """Raise ``ValueError`` naming the first damage found in PNG bytes ``data``."""
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError("not a PNG file (bad signature)")
    pos, inflate, ended = len(_PNG_SIGNATURE), zlib.decompressobj(), False
    while pos < len(data):
        if pos + 8 > len(data):
            raise ValueError("truncated PNG chunk header")
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise ValueError(f"truncated PNG chunk {kind.decode('latin-1')!r}")
        body = data[pos + 4:end - 4]
        # libpng refuses a critical chunk (upper-case first letter) with a bad CRC
        # and skips an ancillary one; so does this check.
        if zlib.crc32(body) != struct.unpack(">I", data[end - 4:end])[0] and kind[:1].isupper():
            raise ValueError(f"PNG chunk {kind.decode('latin-1')!r}: CRC error")
        if kind == b"IDAT":
            stream = body[4:]
            try:
                while stream:  # inflated in bounded pieces, and thrown away
                    inflate.decompress(stream, 1 << 20)
                    stream = inflate.unconsumed_tail
            except zlib.error as exc:
                raise ValueError(f"PNG image data: {exc}") from None
        pos = end
        if kind == b"IEND":
            ended = True
            break
    if not ended:
        raise ValueError("truncated PNG (no IEND chunk)")
    if not inflate.eof:
        raise ValueError("truncated PNG image data")


def read_image(img_path: Path, yaml_path: Path) -> tuple[NDArray[Any], int]:
    """(pixels (rows, cols[, channels]) top row first, maxval) of a map's image."""
    try:
        data = img_path.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"cannot read image {img_path}: {exc.strerror}", yaml_path) from None
    if img_path.suffix.lower() in PNM_SUFFIXES:
        try:
            return read_pnm(data)
        except ValueError as exc:
            raise MapFormatError(f"image {img_path}: {exc}", yaml_path) from None
    if data.startswith(_PNG_SIGNATURE):
        try:
            check_png(data)
        except ValueError as exc:
            raise MapFormatError(f"cannot decode image {img_path}: {exc}", yaml_path) from None
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise MapFormatError(f"cannot decode image {img_path}", yaml_path)
    if arr.dtype == np.uint8:
        maxval = 255
    elif arr.dtype == np.uint16:
        maxval = 65535
    else:
        raise MapFormatError(f"image {img_path}: unsupported pixel type {arr.dtype}", yaml_path)
    if arr.ndim == 3 and arr.shape[2] not in (1, 2, 3, 4):
        raise MapFormatError(f"image {img_path}: unsupported {arr.shape[2]} channels", yaml_path)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    return arr, maxval

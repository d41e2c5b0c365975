"""Netpbm images (PGM P2 / P5, PPM P3 / P6) without OpenCV.

OpenCV does not read ASCII PGM (P2) and maps arbitrary maxvals inconsistently;
ROS maps use both, so remmerg decodes them itself. Rows are top row first, as in
the file.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["read_pnm", "write_pgm"]

def _pnm_header(data: bytes) -> tuple[bytes, list[int], int]:
    """(magic, [width, height, maxval] or [width, height], offset of the raster)."""
    magic = data[:2]
    need = 2 if magic in (b"P1", b"P4") else 3
    vals: list[int] = []
    i = 2
    while len(vals) < need:
        while i < len(data) and data[i:i + 1].isspace():
            i += 1
        if i < len(data) and data[i:i + 1] == b"#":
            while i < len(data) and data[i:i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        j = i
        while j < len(data) and data[j:j + 1].isdigit():
            j += 1
        if j == i:
            raise ValueError("truncated or malformed PNM header")
        vals.append(int(data[i:j]))
        i = j
    if i >= len(data) or not data[i:i + 1].isspace():
        if magic in (b"P5", b"P6"):
            raise ValueError("truncated or malformed PNM header")
    return magic, vals, i + 1


def read_pnm(data: bytes) -> tuple[NDArray[Any], int]:
    """Decode a PGM (P2, P5) or PPM (P3, P6) image, any maxval up to 65535.

    Returns
    -------
    (pixels, maxval)
        ``pixels`` is (rows, cols) or (rows, cols, 3), top row first, uint8 when
        maxval < 256 else uint16.

    Raises
    ------
    ValueError
        On a malformed or truncated file, or a pixel above maxval.
    """
    magic = data[:2]
    if magic not in (b"P2", b"P3", b"P5", b"P6"):
        raise ValueError(f"not a grey or colour PNM image (magic {magic!r}); expected P2, P3, P5 or P6")
    _, (w, h, maxval), off = _pnm_header(data)
    if not 0 < maxval < 65536:
        raise ValueError(f"PNM maxval must be in 1..65535, got {maxval}")
    ch = 3 if magic in (b"P3", b"P6") else 1
    n = w * h * ch
    dtype = np.uint8 if maxval < 256 else np.uint16
    if magic in (b"P5", b"P6"):
        width = 1 if maxval < 256 else 2
        raw = data[off:off + n * width]
        if len(raw) < n * width:
            raise ValueError(f"image data holds {len(raw) // width} values, header says {w} x {h} x {ch} = {n}")
        arr = np.frombuffer(raw, np.uint8 if width == 1 else ">u2").astype(dtype)
    else:
        text = re.sub(rb"#[^\r\n]*", b" ", data[off:])
        try:
            nums = np.array(text.split(), dtype=np.int64)
        except ValueError:
            raise ValueError("ASCII PNM data holds a non-integer") from None
        if nums.size != n:
            raise ValueError(f"image data holds {nums.size} values, header says {w} x {h} x {ch} = {n}")
        if (nums < 0).any():
            raise ValueError("ASCII PNM data holds a negative value")
        arr = nums
    if arr.size and int(arr.max()) > maxval:
        raise ValueError(f"pixel value {int(arr.max())} exceeds maxval {maxval}")
    shape = (h, w, 3) if ch == 3 else (h, w)
    return arr.astype(dtype).reshape(shape), maxval


def write_pgm(pixels: NDArray[Any], *, ascii: bool = False, maxval: int | None = None,
              comment: str = "") -> bytes:
    """Encode a 2-D uint8 / uint16 array (top row first) as PGM P5 (or P2 when ``ascii``)."""
    a = np.asarray(pixels)
    if a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_pgm takes a 2-D uint8 or uint16 array, got {a.dtype} {a.shape}")
    mv = int(maxval if maxval is not None else (255 if a.dtype == np.uint8 else 65535))
    if not 0 < mv < 65536 or (a.size and int(a.max()) > mv):
        raise ValueError(f"bad maxval {mv} for pixel values up to {int(a.max()) if a.size else 0}")
    head = b"P2\n" if ascii else b"P5\n"
    if comment:
        head += b"# " + " ".join(comment.split()).encode("ascii", "replace") + b"\n"
    head += f"{a.shape[1]} {a.shape[0]}\n{mv}\n".encode()
    if ascii:
        rows = (" ".join(map(str, r)) for r in a.tolist())
        return head + ("\n".join(rows) + "\n").encode()
    body = a.astype(np.uint8 if mv < 256 else ">u2").tobytes()
    return head + body


"""``remmerg eval``: output per CLI_CONTRACT, one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from remmerg.tools.cmd_eval import main

from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN


def _room(rows: int = 30, cols: int = 40) -> np.ndarray:
    s = np.full((rows, cols), UNKNOWN, np.int8)
    s[2:-2, 2:-2] = FREE
    s[2, 2:-2] = s[-3, 2:-2] = OCCUPIED
    s[2:-2, 2] = s[2:-2, -3] = OCCUPIED
    s[10:14, 20] = OCCUPIED  # a pillar breaks the symmetry
    return s


def test_json_output_follows_contract(tmp_map, capsys) -> None:
    a = tmp_map(_room(), name="a", resolution=0.1)
    # B is A's content with its origin moved by (+1.0, -0.5): placing B's frame at
    # x = 1.0, y = -0.5 in A's frame makes them coincide.
    b = tmp_map(_room(), name="b", resolution=0.1, origin=(-1.0, 0.5, 0.0))
    assert main([str(a), str(b), "--x", "1.0", "--y", "-0.5", "--yaw", "0", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    d = json.loads(out[0])
    assert {"score", "s_occ", "s_free", "overlap_cells"} <= set(d)
    assert d["score"] == 1.0 and d["s_occ"] == 1.0 and d["s_free"] == 1.0
    assert d["overlap_cells"] == int(np.count_nonzero(_room() != UNKNOWN))
    assert isinstance(d["overlap_cells"], int)


def test_readable_line_and_options(tmp_map, capsys) -> None:
    a = tmp_map(_room(), name="a", resolution=0.1)
    assert main([str(a), str(a), "--x", "0.1", "--y", "0", "--yaw", "0", "--dmax", "0",
                 "--wocc", "1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("score ") and "overlap" in out[0]
    score = float(out[0].split()[1])
    s_occ = float(out[0].split()[3])
    assert score == s_occ < 1.0  # w_occ 1: only the occupied similarity counts


def _bad_cases(tmp_path: Path, tmp_map) -> dict[str, Path]:
    good = tmp_map(_room(), name="good")
    cases = {}
    for name, text in {
        "no_resolution": "image: good.pgm\norigin: [0, 0, 0]\n",
        "missing_image": "image: gone.pgm\nresolution: 0.05\n",
        "not_yaml": "image: [good.pgm\n",
        "not_mapping": "just a string\n",
        "nan_origin": "image: good.pgm\nresolution: 0.05\norigin: [.nan, 0, 0]\n",
        "bad_size": "image: short.pgm\nresolution: 0.05\n",
        "empty": "image: empty.pgm\nresolution: 0.05\n",
    }.items():
        (tmp_path / f"{name}.yaml").write_text(text)
        cases[name] = tmp_path / f"{name}.yaml"
    (tmp_path / "short.pgm").write_bytes(b"P5\n10 10\n255\n" + bytes(50))
    (tmp_path / "empty.pgm").write_bytes(b"P5\n3 3\n255\n" + bytes([205] * 9))
    cases["absent"] = tmp_path / "absent.yaml"
    cases["good"] = good
    return cases


@pytest.mark.parametrize("case", ["no_resolution", "missing_image", "not_yaml", "not_mapping",
                                  "nan_origin", "bad_size", "empty", "absent"])
def test_bad_map_one_line_exit_2(tmp_path: Path, tmp_map, capsys, case: str) -> None:
    cases = _bad_cases(tmp_path, tmp_map)
    rc = main([str(cases["good"]), str(cases[case]), "--x", "0", "--y", "0", "--yaw", "0"])
    cap = capsys.readouterr()
    assert rc == 2 and cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("remmerg eval: error: ")
    assert str(cases[case]) in lines[0] and "Traceback" not in cap.err


@pytest.mark.parametrize("opt", [["--dmax", "-1"], ["--wocc", "1.5"], ["--x", "nan"]])
def test_bad_option_exit_2(tmp_map, capsys, opt: list[str]) -> None:
    a = str(tmp_map(_room()))
    args = [a, a, "--x", "0", "--y", "0", "--yaw", "0"] + opt
    assert main(args) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_console_entry_runs_eval(tmp_map) -> None:
    a = str(tmp_map(_room()))
    out = subprocess.run([sys.executable, "-m", "remmerg.tools.cli", "eval", a, a, "--x", "0",
                          "--y", "0", "--yaw", "0", "--json"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["score"] == 1.0
    bad = subprocess.run([sys.executable, "-m", "remmerg.tools.cli", "eval", a, a + ".nope",
                          "--x", "0", "--y", "0", "--yaw", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("damage", ["truncated", "crc"])
def test_corrupt_png_one_stderr_line(tmp_path: Path, tmp_map, damage: str) -> None:
    """OpenCV's and libpng's own messages never reach the user: one line, exit 2."""
    import cv2

    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (120, 160), np.uint8))
    data = bytearray(buf.tobytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    else:
        data[60:64] = b"\x00\x10\x00\x00"  # inside the image data: the chunk's CRC fails
    (tmp_path / "bad.png").write_bytes(bytes(data))
    (tmp_path / "bad.yaml").write_text("image: bad.png\nresolution: 0.05\norigin: [0, 0, 0]\n")
    a = str(tmp_map(_room()))
    out = subprocess.run([sys.executable, "-m", "remmerg.tools.cli", "eval", a,
                          str(tmp_path / "bad.yaml"), "--x", "0", "--y", "0", "--yaw", "0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("remmerg eval: error: ") and "bad.yaml" in lines[0]

"""``remmerg demo`` end to end: headless outputs are right; Ctrl-C stops every child."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from remmerg.maps.mapio import read_map
from remmerg.maps.transform import Rigid2D

from .conftest import wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_headless_demo_writes_a_correct_global_map(tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "remmerg.tools.cli", "demo", "--headless",
                        "--robots", "3", "--duration", "35", "--out", str(out)],
                       capture_output=True, text=True, timeout=100)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout == ""  # headless: no URL, nothing else on stdout
    tree = json.loads((out / "tree.json").read_text())
    truth = json.loads((out / "truth.json").read_text())
    assert set(truth["maps"]) == set(tree["maps"]) == {"robot00", "robot01", "robot02"}
    assert tree["largest"] >= 2 and tree["version"] > 0
    T = {k: Rigid2D(v["x"], v["y"], v["yaw"]) for k, v in truth["maps"].items()}
    for root in tree["roots"]:
        members = [m for m, p in tree["maps"].items() if p["root"] == root]
        first = next(m for m in members if all(abs(tree["maps"][m][k]) < 1e-9 for k in "xy"))
        for m in members:  # every merge agrees with the simulator's ground truth
            p = tree["maps"][m]
            true = T[first].inverse() @ T[m]
            assert math.hypot(p["x"] - true.x, p["y"] - true.y) < 0.5, (m, p, true)
            assert abs(math.remainder(p["yaw"] - true.yaw, 2 * math.pi)) < math.radians(5)
        g = read_map(out / f"{root}.yaml")
        assert g.known_count() > 0
        # A standard map_saver file, not the robots' own thresholds (was 0/128/254).
        meta = (out / f"{root}.yaml").read_text()
        assert "occupied_thresh: 0.65" in meta and "free_thresh: 0.196" in meta
        pgm = (out / f"{root}.pgm").read_bytes()
        pixels = np.frombuffer(pgm[pgm.index(b"255\n") + 4:], np.uint8)
        assert set(np.unique(pixels).tolist()) <= {0, 205, 254}


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to list child processes")
def test_interactive_demo_prints_url_first_and_ctrl_c_stops_every_child(tmp_path):
    err = open(tmp_path / "demo.err", "w")  # noqa: SIM115 - closed below
    with subprocess.Popen([sys.executable, "-m", "remmerg.tools.cli", "demo", "--robots", "2"],
                          stdout=subprocess.PIPE, stderr=err, text=True,
                          env=dict(os.environ, PYTHONUNBUFFERED="1")) as p:
        try:
            assert p.stdout is not None
            first = p.stdout.readline().strip()
            assert first.startswith("http://127.0.0.1:"), first
            kids = wait_for(lambda: (k := _children(p.pid)) and len(k) >= 4 and k, 30,
                            "merger, two robots and the viewer")
            p.send_signal(signal.SIGINT)
            assert p.wait(30) == 0, (tmp_path / "demo.err").read_text()[-2000:]
            wait_for(lambda: not any(_alive(k) for k in kids), 15, "every child to be gone")
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(5)
            err.close()

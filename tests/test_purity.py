"""The core library is pure: importing it loads neither zenoh nor serial."""

import subprocess
import sys


def test_import_remmerg_loads_no_io_libraries():
    code = (
        "import sys, remmerg, remmerg.maps.grid, remmerg.maps.transform, remmerg.local_merging.evalim, remmerg.local_merging.local_merger\n"
        "import remmerg.maps.mapio, remmerg.maps.pnm\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'serial'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""

"""remmerg: Reliable Map Merging (ReMMerg) for fleets of robots.

The package itself is the pure core (numpy + OpenCV), in sub-packages that follow
the method: :mod:`remmerg.maps` (grids, map files, transforms, rendering),
:mod:`remmerg.local_merging` (EvaLIM, the local mergers, the acceptance rule),
:mod:`remmerg.global_merging` (hypothesis tree and engine), :mod:`remmerg.robot_side`
(mapping, simulation, glyph localization) and :mod:`remmerg.codec` (wire and state
schemas). Long-running Zenoh processes live in :mod:`remmerg.node`, command-line
tools in :mod:`remmerg.tools`; importing :mod:`remmerg` loads neither.

The names most programs need are here::

    from remmerg import Engine, EngineParams, read_map, write_map, evalim, get_merger
"""

from .errors import MapFormatError, RemmergError, WireFormatError
from .global_merging.engine import Engine
from .global_merging.engine_params import EngineParams
from .global_merging.tree import HypothesisTree
from .local_merging.evalim import EvalResult, PairEvaluator, evalim
from .local_merging.local_merger import (
    LocalMerger,
    MergeOptions,
    MergeResult,
    available_mergers,
    get_merger,
)
from .maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_grid
from .maps.mapio import read_map, write_map
from .maps.render import render_global
from .maps.transform import Rigid2D

__version__ = "0.1.0"

__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "Engine",
    "EngineParams",
    "EvalResult",
    "HypothesisTree",
    "Lattice",
    "LocalMerger",
    "MapFormatError",
    "MergeOptions",
    "MergeResult",
    "OccupancyGrid",
    "PairEvaluator",
    "RemmergError",
    "Rigid2D",
    "WireFormatError",
    "available_mergers",
    "evalim",
    "get_merger",
    "read_map",
    "render_global",
    "warp_grid",
    "write_map",
    "__version__",
]

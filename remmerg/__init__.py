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

from typing import TYPE_CHECKING, Any

from .errors import MapFormatError, RemmergError, WireFormatError

# The names below load on first use (PEP 562): ``remmerg pair`` then imports only
# what it runs, not the engine and the renderer (about 0.15 s of a process's start).
_LAZY = {
    "Engine": "global_merging.engine", "EngineParams": "global_merging.engine_params",
    "HypothesisTree": "global_merging.tree", "EvalResult": "local_merging.evalim",
    "PairEvaluator": "local_merging.evalim", "evalim": "local_merging.evalim",
    "LocalMerger": "local_merging.local_merger", "MergeOptions": "local_merging.local_merger",
    "MergeResult": "local_merging.local_merger",
    "available_mergers": "local_merging.local_merger", "get_merger": "local_merging.local_merger",
    "FREE": "maps.grid", "OCCUPIED": "maps.grid", "UNKNOWN": "maps.grid", "Lattice": "maps.grid",
    "OccupancyGrid": "maps.grid", "warp_grid": "maps.grid", "read_map": "maps.mapio",
    "write_map": "maps.mapio", "render_global": "maps.render", "Rigid2D": "maps.transform",
}

if TYPE_CHECKING:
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


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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

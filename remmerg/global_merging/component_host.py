"""What component merging (:mod:`.components`) needs of the engine that runs it.

:class:`ComponentHost` is the part of :class:`~remmerg.global_merging.engine.Engine`
that :func:`~remmerg.global_merging.components.next_component` and
:func:`~remmerg.global_merging.components.attempt_component` use. It is stated here,
not imported from the engine, so that imports run one way: ``engine`` imports
``components``, and ``components`` knows the engine only through this protocol
(mypy checks that the engine satisfies it where it passes itself).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from ..local_merging.acceptance import Verdict
from ..local_merging.evalim import PairEvaluator
from ..local_merging.local_merger import LocalMerger
from ..maps.grid import OccupancyGrid
from ..maps.transform import Rigid2D
from .engine_params import EngineParams
from .events import Event
from .tree import HypothesisTree, MergeHistory

__all__ = ["ComponentHost"]


class ComponentHost(Protocol):
    """The engine's state and steps a component-merging attempt works with."""

    params: EngineParams
    merger: LocalMerger
    tree: HypothesisTree
    history: MergeHistory
    iteration: int

    def render(self, item: str) -> OccupancyGrid: ...

    def _top(self) -> list[str]: ...

    def _signature(self, *items: str) -> str: ...

    def _cell(self, item: str) -> float: ...

    def _evaluator(self, left: str, right: str) -> PairEvaluator: ...

    def _event(self, kind: str, **kw: Any) -> Event: ...

    def _propose(self, left: str, right: str, rejected: list[Rigid2D]) -> Any: ...

    def _usable_rejections(self, left: str, right: str,
                           emit: Callable[[Event], None]) -> list[Rigid2D]: ...

    def _tolerance(self, item: str) -> tuple[float, float]: ...

    def _decide(self, left: str, right: str, transform: Rigid2D, score: float, thr: float,
                merger: str, note: str, emit: Callable[[Event], None],
                verdict: Verdict | None = None) -> bool: ...

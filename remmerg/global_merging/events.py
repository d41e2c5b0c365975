"""The map-merging log (thesis 5.1): one structured event per decision.

Kinds, in the order an iteration makes them:

``map``       a new local map or map version was taken in
``evaluate``  an accepted hypothesis was re-evaluated on new map data and holds
``delete``    a hypothesis was deleted (its score fell, or a hypothesis it depends on fell)
``drop``      a rejected entry was dropped (a component was deleted, or the per-pair cap)
``release``   a rejected proposal passes on new map data and may be proposed again
``propose``   a merge attempt on a pair (its best candidate, if any)
``accept``    the attempt's best candidate became a hypothesis
``reject``    the attempt's best candidate went to the rejected list
``fail``      the attempt gave no usable candidate
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..maps.transform import Rigid2D

__all__ = ["EVENT_KINDS", "Event"]

EVENT_KINDS = ("map", "evaluate", "delete", "drop", "release", "propose", "accept", "reject", "fail")


@dataclass(frozen=True, slots=True)
class Event:
    """One entry of the merge log. ``left``/``right`` are the items concerned
    (``right`` empty for map events); ``transform`` places right in left's frame."""

    kind: str
    iteration: int
    left: str = ""
    right: str = ""
    hypothesis: str = ""
    transform: Rigid2D | None = None
    score: float | None = None
    threshold: float | None = None
    reason: str = ""
    merger: str = ""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {self.kind!r}")

    @property
    def items(self) -> tuple[str, ...]:
        return tuple(i for i in (self.left, self.right) if i)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (msgpack/JSON-able)."""
        return {"kind": self.kind, "iteration": self.iteration, "items": list(self.items),
                "hypothesis": self.hypothesis,
                "transform": None if self.transform is None else self.transform.as_dict(),
                "score": self.score, "threshold": self.threshold, "reason": self.reason,
                "merger": self.merger, "text": self.line()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Event:
        items = list(d.get("items", []))
        t = d.get("transform")
        return cls(str(d["kind"]), int(d["iteration"]),
                   str(items[0]) if items else "", str(items[1]) if len(items) > 1 else "",
                   str(d.get("hypothesis", "")),
                   None if t is None else Rigid2D(t["x"], t["y"], t["yaw"]),
                   None if d.get("score") is None else float(d["score"]),
                   None if d.get("threshold") is None else float(d["threshold"]),
                   str(d.get("reason", "")), str(d.get("merger", "")))

    def line(self) -> str:
        """One human-readable line, e.g.
        ``[  3] accept   r1 + r2 -> h-1a2b3c4d5e at (1.20, -0.35, 90.0 deg) score 0.971 >= 0.950``.
        """
        parts = [f"[{self.iteration:3d}] {self.kind:<8s}", " + ".join(self.items) or "-"]
        if self.hypothesis:
            parts.append(f"-> {self.hypothesis}")
        if self.transform is not None:
            t = self.transform
            parts.append(f"at ({t.x:.2f}, {t.y:.2f}, {math.degrees(t.yaw):.1f} deg)")
        if self.score is not None:
            s = f"score {self.score:.3f}"
            if self.threshold is not None:
                s += f" (threshold {self.threshold:.3f})"
            parts.append(s)
        if self.merger:
            parts.append(f"[{self.merger}]")
        if self.reason:
            parts.append(f": {self.reason}")
        return " ".join(parts)

    __str__ = line

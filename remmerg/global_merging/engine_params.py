"""Parameters of the ReMMerg engine and its merge count (thesis 3.2.3, 5.2-5.3).

Split from :mod:`remmerg.engine` (which re-exports both) to keep one concept a module.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from ..local_merging.acceptance import (
    DEFAULT_AMBIGUITY_RATIO,
    DEFAULT_DECISIVE_FLOOR,
    DEFAULT_MIN_SHARED_WALLS,
    AcceptRule,
)
from ..local_merging.constraint import DEFAULT_MIN_CONSTRAINT
from ..local_merging.evalim import (
    DEFAULT_D_MAX,
    DEFAULT_MIN_OVERLAP,
    DEFAULT_MIN_OVERLAP_FRACTION,
    DEFAULT_W_OCC,
)
from ..local_merging.local_merger import DEFAULT_HSET, DEFAULT_THRESHOLD, MergeOptions

__all__ = ["EngineParams", "merge_count"]


def merge_count(n: int, t_max: float | None, t_lok: float | None) -> int:
    """Merge attempts of one iteration (thesis eqs. 3.3-3.5).

    ``s = t_max / t_lok`` clamped to ``[n - 1, C(n, 2)]``; ``n - 1`` when there is
    no time budget or no measured local-merge time yet. 0 when ``n < 2``.
    """
    if n < 2:
        return 0
    lo, hi = n - 1, n * (n - 1) // 2
    if t_max is None or not t_lok or t_lok <= 0:
        return lo
    return int(min(max(math.floor(t_max / t_lok + 1e-9), lo), hi))


@dataclass(frozen=True, slots=True)
class EngineParams:
    """Parameters of the engine.

    ``hset``, ``d_max``, ``threshold`` (hval_min) and ``w_occ`` default to the
    thesis's chosen values. With ``adaptive`` (on: the thesis's own remedy, 5.3.3,
    recommended by docs/EXPERIMENTS.md; session 5) a merge of k local maps needs
    ``threshold - adaptive_step * (k - 2)`` (thesis table 5.6): a merge of
    components compares rendered composites whose parts each carry a little
    residual drift, so a right one scores a little lower than a merge of two maps. ``keep_margin`` lets
    an accepted hypothesis stay while its re-evaluation is within the margin below
    its threshold (0: the thesis's rule). ``component_merging`` tries, once every
    pair of top-level items has been attempted on its current data, a top-level item
    against the parts of another (thesis 5.3.3's proposal; off by default).
    ``part_merging`` (on; session 7) tries then a pair of local maps, one in each of
    two top-level items, never attempted on those maps' versions: if the rule
    accepts their merge as it would two lone maps', the items are merged by it
    (:mod:`.parts`). ``items_hold`` (on; session 9) keeps such a merge, when its
    pair no longer carries it, while the rule accepts it as a merge of its items;
    ``items_settle`` (on; session 10) settles a pair the rule refused there on the
    items: its placements, carried to the items, are judged on their renders and
    one that is decisive there is accepted.

    Three acceptance guards are not in the thesis (set all to 0 for its rule): a
    passing candidate is refused when a distinct placement (beyond ``rival_cells``
    cells or ``rival_degrees``) scores within ``ambiguity`` of it, when the maps
    share less than ``accept_overlap`` of the smaller map's known cells, or when
    the walls they share pin the placement in one direction only (the weaker
    direction's share below ``min_constraint``; :mod:`remmerg.constraint`). Refused is
    not rejected: the pair is tried again when its maps change. Besides the
    merger's own candidates, the ambiguity guard scores *probes* of the winning
    transform (``probe_rivals``: half-turn about the overlap, shifts by the left
    map's ``probe_periods`` strongest repeat vectors; :mod:`remmerg.rivals`) and
    the candidates of each of ``rival_mergers`` (a second opinion; ``hough`` by
    default, asked only when another merger produced the winner); those rivals count where they overlap at least ``rival_overlap`` of
    the smaller map. ``probe_rivals=False, rival_mergers=()`` is the round-1 guard.

    With ``recheck_refine`` a hypothesis that falls under its threshold is
    hill-climbed a few cells before it is deleted (False: the thesis's rule).
    With ``release_decayed`` (default on; not in the thesis) one deleted so while
    it still scores at least ``decisive_floor`` -- under the bar, but still
    fitting -- leaves a *proposal* entry: re-scored on newer maps and released once
    it passes again, like a failed proposal; under the floor, a *deleted* one
    (evidence against it), as in the thesis. With ``hold_decisive`` (default on) a
    hypothesis fallen under its threshold is first judged by the acceptance rule as
    a best under the threshold: if it is decisive (:mod:`remmerg.local_merging.acceptance`)
    it holds, with the floor as its threshold, as the same merge accepted now would.
    With ``recheck_guard`` > 0, a hypothesis that still passes is judged again by
    the acceptance rule -- against a fresh proposal of its merger and the probes --
    each time its two maps together have grown by that share of known cells since
    it was last judged; one now refused as ambiguous is deleted with a *proposal*
    entry (not believed, but not contradicted); default 0.05 (every 5 % of growth).
    0: never (the thesis's rule; round 2 of docs/bench/merge.md).

    With ``settle_cycles`` (default on; not in the thesis) the placements of pairs
    refused as ambiguous or thin are kept, and a loop of three items that exactly
    one combination of them closes (within ``cycle_cells`` cells and
    ``cycle_degrees``) is accepted (:mod:`remmerg.cycles`).
    """

    hset: int = DEFAULT_HSET
    d_max: int = DEFAULT_D_MAX
    threshold: float = DEFAULT_THRESHOLD
    adaptive: bool = True
    component_merging: bool = False
    part_merging: bool = True
    t_max: float | None = None
    merger: str = "hough"
    seed: int = 0
    w_occ: float = DEFAULT_W_OCC
    adaptive_step: float = 0.002
    keep_margin: float = 0.0
    recheck_rejected: bool = True
    recheck_refine: bool = True
    release_decayed: bool = True
    hold_decisive: bool = True
    items_hold: bool = True
    items_settle: bool = True
    recheck_guard: float = 0.05
    max_rejected_per_pair: int = 16
    ambiguity: float = 0.05
    rival_cells: float = 10.0
    rival_degrees: float = 10.0
    accept_overlap: float = 0.2
    probe_rivals: bool = True
    probe_periods: int = 2
    probe_fits: int = 0
    margin_overlap: float = 0.0
    min_constraint: float = DEFAULT_MIN_CONSTRAINT
    ambiguity_ratio: float = DEFAULT_AMBIGUITY_RATIO
    decisive_floor: float = DEFAULT_DECISIVE_FLOOR
    min_shared_walls: float = DEFAULT_MIN_SHARED_WALLS
    slide_search: bool = True
    #: Settle an ambiguous best part by part (acceptance.AcceptRule.flex_parts);
    #: off: tried in session 11, docs/bench/merge.md round 13.
    flex_parts: bool = False
    rival_mergers: tuple[str, ...] = ("hough",)
    rival_overlap: float = 0.2
    settle_cycles: bool = True
    cycle_cells: float = 6.0
    cycle_degrees: float = 6.0
    reject_cells: float = 1.5
    reject_degrees: float = 1.5
    min_overlap: int = DEFAULT_MIN_OVERLAP
    min_overlap_fraction: float = DEFAULT_MIN_OVERLAP_FRACTION
    log_size: int = 1000

    def __post_init__(self) -> None:
        # A state read back from msgpack gives a list: keep the field hashable.
        names = self.rival_mergers
        if isinstance(names, str):  # "hough" or "hough,features" from a flag, not letters
            names = tuple(n.strip() for n in names.split(",") if n.strip())
        object.__setattr__(self, "rival_mergers", tuple(names))
        if self.hset < 1 or self.d_max < 0 or self.log_size < 0 or self.max_rejected_per_pair < 1:
            raise ValueError("hset, max_rejected_per_pair >= 1 and d_max, log_size >= 0 required")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {self.threshold}")
        if self.t_max is not None and not self.t_max > 0:
            raise ValueError(f"t_max must be positive, got {self.t_max}")

    def threshold_for(self, k: int) -> float:
        """Confirmation threshold of a merge joining ``k`` local maps in all."""
        if not self.adaptive or k <= 2:
            return self.threshold
        return max(0.0, self.threshold - self.adaptive_step * (k - 2))

    def accept_rule(self, threshold: float) -> AcceptRule:
        """The acceptance rule (:mod:`remmerg.acceptance`) at ``threshold``."""
        return AcceptRule(threshold=threshold, ambiguity=self.ambiguity,
                          accept_overlap=self.accept_overlap, probe_rivals=self.probe_rivals,
                          probe_periods=self.probe_periods, probe_fits=self.probe_fits,
                          rival_cells=self.rival_cells, rival_mergers=self.rival_mergers,
                          margin_overlap=self.margin_overlap,
                          min_constraint=self.min_constraint,
                          ambiguity_ratio=self.ambiguity_ratio,
                          decisive_floor=self.decisive_floor,
                          min_shared_walls=self.min_shared_walls,
                          slide_search=self.slide_search, flex_parts=self.flex_parts,
                          rival_degrees=self.rival_degrees, rival_overlap=self.rival_overlap)

    def merge_options(self) -> MergeOptions:
        return MergeOptions(hset=self.hset, d_max=self.d_max, w_occ=self.w_occ,
                            threshold=self.threshold, min_overlap=self.min_overlap,
                            min_overlap_fraction=self.min_overlap_fraction,
                            reject_cells=self.reject_cells, reject_degrees=self.reject_degrees,
                            seed=self.seed)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EngineParams:
        """Parameters from a dict; unknown keys are ignored (newer writers)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

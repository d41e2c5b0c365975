"""Hough-spectrum local map merging (Carpin 2008, Autonomous Robots 25(3)).

The search behind :class:`HoughMerger` (registered as ``"hough"``); docs/pair.md
has the reasons and measurements behind each change to Carpin's method:

1. Both maps are put on the finer of their resolutions (or the coarser:
   :attr:`HoughParams.coarser_lattice`); their occupied cells
   become points in each map's world frame (so origins with yaw are handled
   once, here). Large maps are searched on a max-pooled copy whose longer side
   is at most :attr:`HoughParams.search_cells` cells.
2. Hough transform of the occupied points, ``theta`` in ``[0, pi)``; the Hough
   spectrum ``HS(theta) = sum_rho HT(rho, theta)^2`` (columns high-passed along
   rho first, so clutter does not bury the walls) is translation invariant and a
   rotation of the map shifts it circularly (period ``pi``). A flat spectrum
   (:func:`line_structure`) means no straight lines: a falsy result saying so.
3. The circular cross-correlation of the two spectra: its local maxima are the
   rotation candidates, each taken as ``alpha`` and ``alpha + pi``.
4. For each rotation, translations from Carpin's X/Y spectra (occupied points
   projected onto the dominant direction of ``a`` and its normal, projections
   cross-correlated) and from a 2-D FFT correlation of b's walls with a's wall
   field, which holds for partly overlapping maps. A rotation and its ``+ pi``
   twin share each correlation's forward DFT (the twin's is a convolution), and
   the turn search around each rotation climbs outwards from the spectrum's peak.
5. Every (rotation, translation) pair is ranked by a coarse EvaLIM on sampled
   cells, the best are refined to sub-cell / sub-degree precision by a pattern
   search on a chamfer score, scored by EvaLIM (one
   :class:`~remmerg.local_merging.evalim.PairEvaluator` per pair), and the best is polished by
   a one-cell / quarter-degree local search on EvaLIM itself.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..maps.grid import OCCUPIED, OccupancyGrid
from ..maps.transform import Rigid2D
from .evalim import PairEvaluator
from .hough_grids import (
    CellTable,
    WallField,
    agreement_tables,
    chamfer_table,
    dedup_poses,
    invert_poses,
    map_view,
    ratio,
    rotate_about,
    split_counts,
    subsample,
)
from .hough_spectra import (
    Projection,
    hough_spectrum,
    line_structure,
    projection_offsets,
    rotation_candidates,
)
from .local_merger import Candidate, LocalMerger, MergeOptions, MergeResult, register_merger

__all__ = [
    "HoughMerger",
    "HoughParams",
    "hough_spectrum",
    "line_structure",
    "rotation_candidates",
    "projection_offsets",
]

FloatArray = NDArray[np.float64]
#: One turn of the turn search: (correlation peak, yaw, correlation, raster origin).
_Turn = tuple[float, float, NDArray[np.float32], FloatArray]


@dataclass(frozen=True, slots=True)
class HoughParams:
    """Tuning of the Hough search. The defaults aim at generality across buildings."""

    #: Hough angle bins over [0, pi): 180 gives Carpin's 1-degree bins (peaks are
    #: interpolated, and the refinement goes below a degree).
    theta_bins: int = 180
    #: Longer side (cells) of the pooled copy the search runs on; larger maps are pooled.
    search_cells: int = 512
    #: Search two maps of different resolutions on the coarser one (the finer pooled
    #: to it) rather than on the finer (the coarser resampled, its walls then twice
    #: as thick as the other's). Off: on the dev mixed-sensor pairs that share >= 20 %
    #: it made the best candidate right for 31 instead of 28 of 49 mixed-resolution
    #: pairs (hough alone), but the fleets merged from their staged maps lost
    #: robots (hough 82.1 -> 78.3 %, auto 80.9 -> 76.5 % with quarter turns) and had
    #: more near misses (docs/bench/merge.md, round 6).
    coarser_lattice: bool = False
    #: Rotation peaks kept from the spectrum correlation (each also taken + pi).
    rotation_peaks: int = 6
    #: Each rotation peak is tried at these offsets (degrees). With bent walls (odometry
    #: drift) a peak can miss by 1-3 degrees; (-1.5, 0, 1.5) put the truth among the
    #: candidates in 95 % instead of 90 % of the dev pairs, but EvaLIM then preferred a
    #: wrong candidate more often (false accepts 8.7 % instead of 4.8 %), found no more.
    yaw_offsets_deg: tuple[float, ...] = (0.0,)
    #: Each rotation is also tried a quarter turn away (its + pi twin covers the
    #: other quarter), even where another rotation peak lies (near-duplicates gave
    #: the turn search more starting points: 65 against 63 right). In a building of
    #: right angles the spectra peak at both wall directions, and when two maps saw
    #: a corridor and the corridors crossing it in different proportions, the
    #: correlation's peak can name the wrong one: the best candidate is then 90
    #: degrees off (seen on the dev mixed-sensor pairs: 0.93 at -90.6 deg against
    #: 0.98 at the truth). Right bests 60 -> 65 of 88 dev pairs (hough alone).
    quarter_turns: bool = True
    #: Each rotation peak is moved to the best turn within +-this many degrees
    #: (``turn_search_steps`` per side) by the peak of the 2-D wall correlation;
    #: 0 keeps the spectrum's peak. With bent walls a spectrum peak can miss by
    #: 1.5-2.5 degrees; on the dev fleets this found 92 instead of 87 of 100 pairs
    #: and cut false accepts from 7 to 5 of 147, for 35 % more time. Each side is
    #: climbed from 0 and left once the peak stops rising (on the fleets of
    #: docs/bench/pair.md the same results as trying every step, ~18 % fewer DFTs).
    turn_search_deg: float = 2.0
    turn_search_steps: int = 2
    #: Only turns whose correlation peak at the spectrum's rotation reaches this
    #: fraction of the best turn's are searched (0: all). 0.5 and 0.6 gave the same
    #: results as 0 on the fleets of docs/bench/pair.md (seeds 0-2 and 100-101) with
    #: 40 % fewer DFTs; 0.7 one more false accept.
    turn_search_ratio: float = 0.5
    #: A rotation peak must reach this fraction of the best peak's correlation.
    rotation_peak_ratio: float = 0.3
    #: Translation peaks kept per projection axis.
    translation_peaks: int = 6
    #: Also search translations by a 2-D correlation of wall images at each rotation
    #: (the 1-D projections miss the offset of partly overlapping maps), on a grid
    #: of at most this many cells per side (FFT size), keeping this many peaks.
    #: (16 peaks: 131 of 143 dev + unseen-seed pairs found, 8 peaks: 129, 24: 132
    #: but one more false accept.)
    correlation_cells: int = 384
    correlation_peaks: int = 16
    #: Projections are high-passed over this width (metres) so walls, not the
    #: overall extent of the clutter, decide the offsets.
    highpass_m: float = 1.0
    #: Fewer occupied cells than this in a map: no search.
    min_occupied: int = 20
    #: Width (metres) of the rho high-pass of the Hough transform (0: Carpin's plain
    #: spectrum); it keeps dense clutter from masking the walls.
    spectrum_highpass_m: float = 0.5
    #: Occupied cells (at most) the Hough transform of each map is computed from (a
    #: fixed random subset). 2000 found the same pairs on the fleets of
    #: docs/bench/pair.md for half the cost (~4 ms at 1000^2), but one right merge
    #: scored 0.961 instead of 0.970 and lost to the acceptance rule's ambiguity guard.
    spectrum_points: int = 4000
    #: Below this :func:`line_structure` a map has no clear straight lines (with the
    #: high-pass: building maps 1-50, clutter, blobs and round rooms 0.1-0.5).
    min_line_structure: float = 0.6
    #: Candidates refined and scored by EvaLIM: max(this, hset + 4).
    evaluated: int = 20
    #: Refine on the chamfer score in both directions (a's walls on b's too); off:
    #: on the dev fleets it cost 30 % more time and found no more.
    symmetric_refine: bool = False
    #: Chamfer pattern-search iterations per candidate (0: no chamfer polish).
    refine_iterations: int = 18
    #: Best candidates polished by a local search on EvaLIM, and its rounds.
    evalim_polish: int = 1
    evalim_polish_rounds: int = 2
    #: Cells sampled per map and state for the coarse ranking, and occupied cells
    #: sampled for the refinement.
    rank_points: int = 600
    sample_points: int = 1200


class _Search:
    """The candidate search of one pair (see the module docstring for the steps)."""

    def __init__(self, a: OccupancyGrid, b: OccupancyGrid, params: HoughParams,
                 states: tuple[NDArray[np.int8], NDArray[np.int8]] | None = None) -> None:
        self.params = params
        self.res = max(a.resolution, b.resolution) if self.params.coarser_lattice \
            else min(a.resolution, b.resolution)
        k_a, k_b = a.resolution / self.res, b.resolution / self.res
        longest = max(max(a.shape) * k_a, max(b.shape) * k_b)
        self.pool = max(1, math.ceil(longest / params.search_cells))
        sa, sb = states if states is not None else (None, None)
        self.va = map_view(a, self.res, self.pool, sa)
        self.vb = map_view(b, self.res, self.pool, sb)
        self.sres = self.res * self.pool
        n = params.sample_points
        self.b_fine = self.vb.occ_sample(n)
        self.a_fine = self.va.occ_sample(n)
        self.centroid_b = self.vb.occ_centroid

    # -- 1-4: spectra, rotations, translations --------------------------------
    def spectra(self) -> tuple[FloatArray, FloatArray]:
        nb = self.params.theta_bins
        hp_m = self.params.spectrum_highpass_m
        hp = 0 if hp_m <= 0 else max(5, round(hp_m / self.sres)) | 1
        n = self.params.spectrum_points
        return (hough_spectrum(self.va.pocc_pts, self.sres, nb, highpass=hp, max_points=n),
                hough_spectrum(self.vb.pocc_pts, self.sres, nb, highpass=hp, max_points=n))

    def raw_candidates(self, hs_a: FloatArray, rotations: list[float]) -> FloatArray:
        """(C, 3) poses (x, y, yaw) from the projection correlations of each rotation.

        Each rotation is also taken + pi (its twin shares the correlation's DFT).
        """
        p = self.params
        phi = float(np.argmax(hs_a)) * math.pi / len(hs_a)
        u = np.array([math.cos(phi), math.sin(phi)])
        v = np.array([-u[1], u[0]])
        pa = self.va.pocc_pts
        hp = max(1, round(p.highpass_m / self.sres)) | 1
        proj_u = Projection(pa @ u, self.sres, highpass=hp)
        proj_v = Projection(pa @ v, self.sres, highpass=hp)
        field = WallField(self.va, self.vb.pocc_pts, p.correlation_cells)
        out = []
        centres = [self._turn_step(field, yaw0, (True, True)) for yaw0 in rotations]
        top = max((c[0] for cs in centres for c in cs if c is not None), default=0.0)
        for yaw0, centre in zip(rotations, centres, strict=True):
            climb = tuple(c is not None and c[0] >= p.turn_search_ratio * top for c in centre)
            for _, yaw, corr, lo_b in self._best_turns(field, yaw0, centre, climb):  # type: ignore[arg-type]
                pb = Rigid2D(0.0, 0.0, yaw).apply(self.vb.pocc_pts)
                tu = proj_u.offsets(pb @ u, peaks=p.translation_peaks)
                tv = proj_v.offsets(pb @ v, peaks=p.translation_peaks)
                for du in tu:
                    for dv in tv:
                        t = du * u + dv * v
                        out.append((t[0], t[1], yaw))
                for t in field.peak_offsets(corr, lo_b, p.correlation_peaks):
                    out.append((t[0], t[1], yaw))
        return np.array(out, np.float64).reshape(-1, 3)

    def _turn_step(self, field: WallField, yaw: float, want: tuple[bool, bool]) -> list[_Turn | None]:
        """(peak, yaw, correlation, raster origin) of ``yaw`` and ``yaw + pi`` where wanted."""
        pb = Rigid2D(0.0, 0.0, yaw).apply(self.vb.pocc_pts)
        return [None if got is None else (float(got[0].max()), yaw + k * math.pi, *got)
                for k, got in enumerate(field.correlate_twins(pb, want))]

    def _best_turns(self, field: WallField, yaw: float, centre: list[_Turn | None],
                    climb: tuple[bool, bool]) -> list[_Turn]:
        """For ``yaw`` and ``yaw + pi``: the rotation within ``turn_search_deg`` whose wall
        correlation peaks highest, from their correlations at ``yaw`` (``centre``).

        Each turn that may ``climb`` goes through the steps outwards from 0 on both
        sides and leaves a side once its peak stops rising; the two turns share each
        step's DFT.
        """
        n = self.params.turn_search_steps if self.params.turn_search_deg > 0 else 0
        delta = math.radians(self.params.turn_search_deg) / max(n, 1)
        best = list(centre)
        for side in (1, -1):
            last = [c if ok else None for c, ok in zip(centre, climb, strict=True)]
            i = 0
            while i + side in range(-n, n + 1):
                i += side
                want = (last[0] is not None, last[1] is not None)
                if not any(want):
                    break
                for k, got in enumerate(self._turn_step(field, yaw + i * delta, want)):
                    if got is None:
                        continue
                    prev, top = last[k], best[k]
                    assert prev is not None and top is not None
                    # A turn climbs on while its peak rises.
                    last[k] = got if got[0] > prev[0] else None
                    if got[0] > top[0]:
                        best[k] = got
        return [b for b in best if b is not None]

    # -- 5: ranking, refinement ------------------------------------------------
    def rank(self, poses: FloatArray, options: MergeOptions) -> FloatArray:
        """A coarse EvaLIM of each pose on the pooled grids, from sampled cells.

        Same form as the final score (symmetric occupied / free agreement, zero
        below the minimum overlap), so the ranking agrees with EvaLIM; a count of
        matching walls instead would favour long walls slid along each other.
        """
        va, vb, n = self.va, self.vb, self.params.rank_points
        inv = invert_poses(poses)
        parts = []
        for src, dst, pp in ((vb, va, poses), (va, vb, inv)):
            t_occ, t_free = agreement_tables(dst)
            parts.append(split_counts(t_occ.sums(subsample(src.pocc_pts, n), pp)))
            parts.append(split_counts(t_free.sums(subsample(src.pfree_pts, n), pp)))
        (so_b, ko_b), (sf_b, kf_b), (so_a, ko_a), (sf_a, kf_a) = parts
        w = options.w_occ
        s_occ = 0.5 * (ratio(so_b, ko_b) + ratio(so_a, ko_a))
        s_free = 0.5 * (ratio(sf_b, kf_b) + ratio(sf_a, kf_a))
        # Overlap: b's sampled known cells landing on a's known cells, scaled to cells.
        nb_occ, nb_free = len(vb.pocc_pts), len(vb.pfree_pts)
        frac_o = ko_b / max(1, min(n, nb_occ))
        frac_f = kf_b / max(1, min(n, nb_free))
        overlap = frac_o * nb_occ + frac_f * nb_free
        known_a, known_b = len(va.pocc_pts) + len(va.pfree_pts), nb_occ + nb_free
        need = options.min_overlap_fraction * min(known_a, known_b)
        score = w * s_occ + (1 - w) * s_free
        return np.where(overlap >= need, score, 0.0) + 1e-6 * overlap / max(known_b, 1)

    def _chamfer(self, poses: FloatArray, tables: tuple[CellTable, CellTable]) -> FloatArray:
        """Symmetric chamfer score: b's walls near a's and a's walls near b's."""
        score = tables[0].sums(self.b_fine, poses)
        if self.params.symmetric_refine:
            score += tables[1].sums(self.a_fine, invert_poses(poses))
        return score

    def refine(self, poses: FloatArray) -> FloatArray:
        """Pattern search of each pose on the chamfer score, down to 1/10 cell and 0.02 deg
        (the poses unchanged with ``refine_iterations`` 0)."""
        if len(poses) == 0 or self.params.refine_iterations <= 0:
            return poses
        ta = chamfer_table(self.va)
        tables = (ta, chamfer_table(self.vb) if self.params.symmetric_refine else ta)
        poses = poses.copy()
        best = self._chamfer(poses, tables)
        steps = np.tile([self.sres, self.sres, math.radians(0.5)], (len(poses), 1))
        done = np.array([0.1 * self.res, 0.1 * self.res, math.radians(0.02)])
        unit = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
        for _ in range(self.params.refine_iterations):
            # Only poses whose steps are still coarse take part in this round.
            live = np.flatnonzero((steps >= done).any(axis=1))
            if len(live) == 0:
                break
            cand = rotate_about(poses[live], unit[None] * steps[live, None, :], self.centroid_b)
            s = self._chamfer(cand.reshape(-1, 3), tables).reshape(len(live), len(unit))
            j = np.argmax(s, axis=1)
            top = s[np.arange(len(live)), j]
            gain = top > best[live]
            poses[live[gain]] = cand[gain, j[gain]]
            best[live[gain]] = top[gain]
            steps[live[~gain]] *= 0.5
        return poses


class HoughMerger(LocalMerger):
    """Carpin's Hough-spectrum local merger, candidates scored by EvaLIM.

    Parameters
    ----------
    params
        Search tuning (:class:`HoughParams`); defaults suit typical buildings.
    """

    name = "hough"

    def __init__(self, params: HoughParams | None = None) -> None:
        self.params = params or HoughParams()

    def proposal_key(self, options: MergeOptions) -> tuple[object, ...]:
        """The threshold plays no part in the search, and ``hset`` only through the
        number of poses scored, ``max(evaluated, hset + 4)``: hset 8 and 16 search
        alike (the base class then keeps the best ``hset``)."""
        return ("hough", self.params, max(self.params.evaluated, options.hset + 4),
                options.d_max, options.w_occ, options.min_overlap,
                options.min_overlap_fraction, options.seed, options.time_budget)

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid,
                 options: MergeOptions) -> list[Candidate] | MergeResult:
        start = time.perf_counter()
        laps: dict[str, float] = {}

        def lap(name: str) -> None:
            laps["t_" + name] = time.perf_counter() - start - sum(laps.values())

        p = self.params
        states = (a.states(), b.states())
        for label, s in zip("ab", states, strict=True):
            n_occ = int(np.count_nonzero(s == OCCUPIED))
            if n_occ < max(1, p.min_occupied):
                why = "no occupied cells" if n_occ == 0 else \
                    f"too few occupied cells ({n_occ} < {p.min_occupied})"
                return MergeResult((), f"map {label} has {why}", self.name)
        search = _Search(a, b, p, states)
        lap("prepare")
        hs_a, hs_b = search.spectra()
        stats = {"line_structure_a": line_structure(hs_a), "line_structure_b": line_structure(hs_b),
                 "pool": float(search.pool)}
        for label in ("a", "b"):
            ls = stats["line_structure_" + label]
            if ls < p.min_line_structure:
                return MergeResult((), f"map {label} has no clear straight-line structure "
                                       f"(Hough line structure {ls:.2f} < {p.min_line_structure})",
                                   self.name, stats)
        rots = rotation_candidates(hs_a, hs_b, peaks=p.rotation_peaks, ratio=p.rotation_peak_ratio)
        yaws = [r + math.radians(d) for r, _ in rots for d in p.yaw_offsets_deg]
        if p.quarter_turns:
            yaws += [y + 0.5 * math.pi for y in yaws]
        lap("spectra")
        raw = search.raw_candidates(hs_a, yaws)
        if len(raw) == 0:
            return MergeResult((), "no translation candidate found", self.name, stats)
        lap("translations")
        n_eval = max(p.evaluated, options.hset + 4)
        order = np.argsort(-search.rank(raw, options), kind="stable")
        top = dedup_poses(raw, order, 1.5 * search.sres, math.radians(1.0), n_eval)
        lap("rank")
        refined = search.refine(top)
        refined = dedup_poses(refined, np.arange(len(refined)), search.res, math.radians(0.5), n_eval)
        lap("refine")
        cands = self._score(a, b, refined, options, search, start)
        lap("evalim")
        stats.update(laps, rotations=float(2 * len(yaws)), raw_candidates=float(len(raw)),
                     evaluated=float(len(cands)), t_total=time.perf_counter() - start)
        return MergeResult(tuple(cands), "", self.name, stats)

    def _score(self, a: OccupancyGrid, b: OccupancyGrid, poses: FloatArray, options: MergeOptions,
               search: _Search, start: float) -> list[Candidate]:
        """EvaLIM of each pose (within the time budget), then a polish of the best."""
        ev = options.evaluator(a, b)
        deadline = None if options.time_budget is None else start + options.time_budget
        cands: list[Candidate] = []
        for x, y, yaw in poses:
            if deadline is not None and cands and time.perf_counter() > deadline:
                break
            t = Rigid2D(x, y, yaw)
            cands.append(Candidate.scored(t, ev.evaluate(t), self.name))
        cands.sort(key=lambda c: -c.score)
        for i in range(min(self.params.evalim_polish, len(cands))):
            if deadline is not None and time.perf_counter() > deadline:
                break
            cands[i] = self._polish(ev, cands[i], search)
        cands.sort(key=lambda c: -c.score)
        return cands

    def _polish(self, ev: PairEvaluator, cand: Candidate, search: _Search) -> Candidate:
        """One-cell / quarter-degree hill climbing on EvaLIM itself."""
        best = cand
        steps = np.array([[search.res, 0, 0], [-search.res, 0, 0], [0, search.res, 0],
                          [0, -search.res, 0], [0, 0, math.radians(0.25)], [0, 0, -math.radians(0.25)]])
        back = -1  # the step undoing the last move: it leads back to a pose scored lower
        for _ in range(self.params.evalim_polish_rounds):
            t = best.transform
            pose = np.array([[t.x, t.y, t.yaw]])
            moved = rotate_about(pose, steps[None], search.centroid_b)[0]
            improved = -1
            for i, (x, y, yaw) in enumerate(moved):
                if i == back:
                    continue
                tr = Rigid2D(x, y, yaw)
                r = ev.evaluate(tr)
                if r.score > best.score:
                    best, improved = Candidate.scored(tr, r, self.name), i
            if improved < 0:
                break
            back = improved ^ 1  # steps come in +/- pairs: 0/1, 2/3, 4/5
        return best


register_merger("hough", HoughMerger)

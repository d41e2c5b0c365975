"""The ReMMerg engine end to end, with a small exhaustive local merger.

``GridMerger`` searches the four 90-degree rotations and every integer cell
translation (FFT cross-correlation of the occupied/free masks), then scores the
best peaks with EvaLIM. It is exact on the synthetic fleets used here, so the
engine's logic is what is being tested, not a heuristic merger.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from remmerg.codec.state import pack_state, unpack_state
from remmerg.global_merging.engine import Engine, EngineParams, merge_count
from remmerg.global_merging.tree import DELETED
from remmerg.local_merging.local_merger import Candidate, LocalMerger, MergeOptions, MergeResult
from remmerg.maps.grid import FREE, OCCUPIED, UNKNOWN, Lattice, OccupancyGrid, warp_array
from remmerg.maps.render import render_roots
from remmerg.maps.transform import Rigid2D

RES = 0.1


class GridMerger(LocalMerger):
    """Exhaustive over 90-degree rotations and integer translations (same resolution)."""

    name = "grid"

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid, options: MergeOptions) -> list[Candidate]:
        sa = a.states()
        occ_a, free_a = (sa == OCCUPIED).astype(float), (sa == FREE).astype(float)
        evaluator = options.evaluator(a, b)
        out = []
        for k in range(4):
            rot = Rigid2D(0.0, 0.0, k * math.pi / 2)
            local = a.origin.inverse().apply(rot.apply(b.lattice.corners_world())) / a.resolution
            c0, r0 = np.round(local.min(axis=0)).astype(int)
            c1, r1 = np.round(local.max(axis=0)).astype(int)
            lat = a.lattice.sub(int(r0), int(c0), int(r1 - r0), int(c1 - c0))
            sb = warp_array(b.states(), b.lattice, lat, rot,
                            fill=UNKNOWN)
            occ_b, free_b = (sb == OCCUPIED).astype(float), (sb == FREE).astype(float)
            shape = (sa.shape[0] + sb.shape[0], sa.shape[1] + sb.shape[1])

            def xc(p: np.ndarray, q: np.ndarray, shape: tuple[int, int] = shape) -> np.ndarray:
                return np.real(np.fft.ifft2(np.fft.fft2(p, shape) * np.conj(np.fft.fft2(q, shape))))

            agree = xc(occ_a, occ_b) + xc(free_a, free_b) - 2 * (xc(occ_a, free_b) + xc(free_a, occ_b))
            overlap = xc(occ_a + free_a, occ_b + free_b)
            # Agreement per overlapping cell, so a small true overlap beats a big wrong one.
            corr = np.where(overlap >= options.min_overlap, agree / np.maximum(overlap, 1.0), -1.0)
            for sr, sc in peaks(corr, 2 * options.hset):
                sr = sr - shape[0] if sr >= sa.shape[0] else sr
                sc = sc - shape[1] if sc >= sa.shape[1] else sc
                dr, dc = int(sr) - int(r0), int(sc) - int(c0)
                v = Rigid2D(0.0, 0.0, a.origin.yaw).apply(np.array([dc, dr]) * a.resolution)
                t = Rigid2D(float(v[0]), float(v[1]), 0.0) @ rot
                out.append(Candidate.scored(t, evaluator.evaluate(t), self.name))
        return out


def peaks(corr: np.ndarray, n: int, sep: int = 3) -> list[tuple[int, int]]:
    """The ``n`` highest values of ``corr`` at least ``sep`` cells apart (circularly)."""
    chosen: list[tuple[int, int]] = []
    for idx in np.argsort(corr, axis=None)[::-1][: 200 * n]:
        r, c = (int(v) for v in np.unravel_index(idx, corr.shape))
        if all(min(abs(r - q), corr.shape[0] - abs(r - q)) > sep
               or min(abs(c - d), corr.shape[1] - abs(c - d)) > sep for q, d in chosen):
            chosen.append((r, c))
            if len(chosen) == n:
                break
    return chosen


# -- a world with two identical rooms --------------------------------------------
def room() -> np.ndarray:
    """An asymmetric 40 x 20 room with a door in its left wall."""
    p = np.full((40, 20), FREE, np.int8)
    p[0, :] = p[-1, :] = OCCUPIED
    p[:, 0] = OCCUPIED
    p[15:25, 0] = FREE
    p[28:36, 5] = OCCUPIED        # an L-shaped cupboard
    p[28, 5:14] = OCCUPIED
    p[6:10, 12:16] = OCCUPIED     # a table
    return p


def world() -> np.ndarray:
    """R1 at cols 0-19, region X, R2 (identical to R1) at cols 50-69, region Y."""
    w = np.full((40, 120), FREE, np.int8)
    w[0, :] = w[-1, :] = OCCUPIED
    w[:, -1] = OCCUPIED
    w[:, 0:20] = room()
    w[:, 50:70] = room()
    w[5:35, 28] = OCCUPIED          # X: two long walls and a pillar
    w[8:38, 42] = OCCUPIED
    w[18:22, 34:38] = OCCUPIED
    w[20, 74:84] = OCCUPIED         # Y: different walls and pillars
    w[3:25, 88] = OCCUPIED
    w[12:16, 100:106] = OCCUPIED
    w[26:37, 110] = OCCUPIED
    return w


TRUTH = {"A": Rigid2D.identity(), "B": Rigid2D(6.0, -2.0, math.pi / 2),
         "C": Rigid2D(3.0, 9.0, math.pi)}


def crop(name: str, c0: int, c1: int, w: np.ndarray | None = None) -> OccupancyGrid:
    """World columns [c0, c1) as robot ``name`` maps them, in its own frame."""
    w = world() if w is None else w
    src = Lattice((w.shape[0], c1 - c0), RES, Rigid2D(c0 * RES, 0.0, 0.0))
    to_robot = TRUTH[name].inverse()
    corners = to_robot.apply(src.corners_world())
    lo = np.round(corners.min(axis=0) / RES) * RES
    hi = np.round(corners.max(axis=0) / RES) * RES
    shape = (int(round((hi[1] - lo[1]) / RES)), int(round((hi[0] - lo[0]) / RES)))
    dst = Lattice(shape, RES, Rigid2D(float(lo[0]), float(lo[1]), 0.0))
    states = warp_array(np.ascontiguousarray(w[:, c0:c1]), src, dst, to_robot, fill=UNKNOWN)
    return OccupancyGrid.from_states(states, RES, dst.origin)


#: Stage k: world columns seen by A, B and C. At stage 0, A and B each see one of
#: the identical rooms and C sees R2 and Y, so A + B (and C with either) look right.
STAGES = [
    {"A": (0, 22), "B": (50, 72), "C": (60, 100)},
    {"A": (0, 60), "B": (40, 120), "C": (60, 110)},
    {"A": (0, 80), "B": (30, 120), "C": (55, 120)},
]


#: The thesis's acceptance rule: no ambiguity or overlap guard.
THESIS_RULE = {"ambiguity": 0.0, "accept_overlap": 0.0}


def staged_engine(**kw: object) -> Engine:
    return Engine(EngineParams(merger="grid", **kw), merger=GridMerger())  # type: ignore[arg-type]


def feed(engine: Engine, stage: int) -> None:
    for name, (c0, c1) in STAGES[stage].items():
        engine.update_map(name, crop(name, c0, c1), stage)


def true_rel(a: str, b: str) -> Rigid2D:
    """The true transform placing map b in map a's frame."""
    return TRUTH[a].inverse() @ TRUTH[b]


class ScriptedMerger(LocalMerger):
    """Proposes one fixed transform, scored by EvaLIM; counts its calls."""

    name = "scripted"

    def __init__(self, *transforms: Rigid2D | None) -> None:
        self.transforms = [t for t in transforms if t is not None]
        self.calls = 0

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid, options: MergeOptions):
        self.calls += 1
        if not self.transforms:
            return MergeResult((), "scripted to fail", self.name)
        ev = options.evaluator(a, b)
        return [Candidate.scored(t, ev.evaluate(t)) for t in self.transforms]


class SmallOnlyMerger(GridMerger):
    """GridMerger that gives up on maps with many known cells (as Hough does on
    large, cluttered maps): the deadlock component merging is for."""

    name = "small"

    def _propose(self, a, b, options):
        if max(a.known_count(), b.known_count()) > 2300:
            return MergeResult((), "map too large for this merger", self.name)
        return super()._propose(a, b, options)


def run_stages(engine: Engine, steps: int = 3) -> list[list]:
    """Feed every stage, ``steps`` iterations after each; per stage, the events
    and the tree's view of each accepted hypothesis (frames of its two sides)."""
    per_stage = []
    for stage in range(len(STAGES)):
        feed(engine, stage)
        events = []
        for _ in range(steps):
            for ev in engine.iterate():
                if ev.kind == "accept":
                    frames = (engine.tree.leftmost(ev.left), engine.tree.leftmost(ev.right))
                    events.append((ev, frames))
                else:
                    events.append((ev, None))
        per_stage.append(events)
    return per_stage


def is_true(transform: Rigid2D, frames: tuple[str, str]) -> bool:
    return transform.close_to(true_rel(*frames), dist=2.5 * RES, angle=math.radians(3))


def test_wrong_early_merge_is_rejected_kept_rejected_and_repaired():
    engine = staged_engine(**THESIS_RULE)
    stages = run_stages(engine)
    wrong = [ev for ev, fr in stages[0] if ev.kind == "accept" and not is_true(ev.transform, fr)]
    assert wrong, "stage 0 is ambiguous: some merge must be wrong there"
    deleted = [ev for stage in stages[1:] for ev, _ in stage if ev.kind == "delete"]
    assert {ev.hypothesis for ev in wrong} <= {ev.hypothesis for ev in deleted}
    # The lowest wrong hypotheses sit in the rejected list for good, as "deleted".
    kinds = {e.hyp.id: e.kind for e in engine.rejected}
    assert any(kinds.get(ev.hypothesis) == DELETED for ev in wrong)
    # Never re-proposed: no later acceptance near a deleted entry of the same pair.
    later = [ev for stage in stages[1:] for ev, _ in stage if ev.kind == "accept"]
    for entry in (e for e in engine.rejected if e.kind == DELETED):
        for ev in later:
            if {ev.left, ev.right} == {entry.hyp.left, entry.hyp.right}:
                t = ev.transform if ev.left == entry.hyp.left else ev.transform.inverse()
                assert not t.close_to(entry.hyp.transform, dist=2 * RES, angle=0.03)
    # The final tree is one correct global hypothesis over all three robots.
    summary = engine.summary()
    assert summary["largest"] == 3 and len(summary["roots"]) == 1
    for h in summary["hypotheses"]:
        frames = (engine.tree.leftmost(h["left"]), engine.tree.leftmost(h["right"]))
        assert is_true(Rigid2D(h["x"], h["y"], h["yaw"]), frames)
    assert_global_map_holds_every_local_map(engine, summary)


def assert_global_map_holds_every_local_map(engine: Engine, summary: dict) -> None:
    """Every known cell of every final local map is in the global map, same state."""
    (root,) = summary["roots"]
    glob = render_roots(summary, engine.grids)[root]
    g_states = glob.states()
    for name, grid in engine.grids.items():
        p = summary["maps"][name]
        placed = warp_array(grid.states(), grid.lattice, glob.lattice,
                            Rigid2D(p["x"], p["y"], p["yaw"]), fill=UNKNOWN)
        known = placed != UNKNOWN
        assert np.count_nonzero(known) == grid.known_count()
        assert np.array_equal(g_states[known], placed[known]), name


@pytest.mark.parametrize("ratio", [0.0, 3.0])
def test_the_guards_refuse_the_ambiguous_early_merges(ratio):
    engine = staged_engine(ambiguity_ratio=ratio)
    stages = run_stages(engine)
    refused = [ev for ev, _ in stages[0] if ev.kind == "fail" and "ambiguous" in ev.reason]
    assert refused and not any(ev.kind == "accept" for ev, _ in stages[0])
    summary = engine.summary()
    for h in summary["hypotheses"]:
        frames = (engine.tree.leftmost(h["left"]), engine.tree.leftmost(h["right"]))
        assert is_true(Rigid2D(h["x"], h["y"], h["yaw"]), frames)
    if ratio == 0:
        # The fixed margin drops B + C at stage 2 (a rival at 0.955), and the
        # merges made again from A + C join all three.
        assert summary["largest"] == 3
        assert_global_map_holds_every_local_map(engine, summary)
    else:
        # The ratio keeps B + C (the rival leaves 9x its disagreement), but A has
        # a distinct placement scoring 1.000 against B + C at this stage: refused.
        last = [ev for ev, _ in stages[-1] if ev.kind == "fail" and ev.right == "A"]
        assert last and "ambiguous: best distinct rival 1.000" in last[0].reason
        # A and one map of B + C alone are not ambiguous: that pair joins A to them.
        assert summary["largest"] == 3
        assert any(ev.kind == "accept" and "through" in ev.reason for ev, _ in stages[-1])
        assert_global_map_holds_every_local_map(engine, summary)
        without = staged_engine(ambiguity_ratio=ratio, part_merging=False)
        run_stages(without)
        assert without.summary()["largest"] == 2


def test_save_load_restores_an_identical_engine():
    first = staged_engine(**THESIS_RULE)
    feed(first, 0)
    for _ in range(3):
        first.iterate()
    blob = pack_state(first)
    second = unpack_state(blob, merger=GridMerger())
    assert second.missing_maps() == ["A", "B", "C"]
    feed(second, 0)  # the same versions: taken without re-evaluating anything
    assert second.summary() == first.summary()
    assert second.iterate() == first.iterate() == []
    for stage in (1, 2):
        feed(first, stage)
        feed(second, stage)
        for _ in range(2):
            assert [e.line() for e in second.iterate()] == [e.line() for e in first.iterate()]
    assert second.summary() == first.summary()
    a, b = first.to_state(), second.to_state()
    a.pop("t_lok"), b.pop("t_lok")  # wall-clock timings differ between runs
    assert a == b


def test_merge_count_is_clamped_to_n_minus_1_and_n_choose_2():
    assert merge_count(0, None, None) == merge_count(1, 5.0, 1.0) == 0
    assert merge_count(5, None, 0.1) == 4
    assert merge_count(5, 1.0, None) == 4
    assert merge_count(5, 1e-6, 0.1) == 4
    assert merge_count(5, 0.7, 0.1) == 7
    assert merge_count(5, 100.0, 0.1) == 10


@pytest.mark.parametrize("t_max, expected", [(None, 4), (1e-9, 4), (1e9, 10)])
def test_an_iteration_makes_s_attempts(t_max, expected):
    merger = ScriptedMerger(None)
    engine = Engine(EngineParams(merger="scripted", t_max=t_max, component_merging=False), merger)
    engine.t_lok = 0.01
    for i in range(5):
        engine.update_map(f"m{i}", crop("A", 10 * i, 10 * i + 12), 0)
    events = engine.iterate()
    assert sum(e.kind == "propose" for e in events) == expected == merger.calls


def test_a_finished_fleet_costs_nothing():
    merger = ScriptedMerger(None)
    engine = Engine(EngineParams(merger="scripted", t_max=1e9), merger)
    engine.t_lok = 0.01
    for i in range(4):
        engine.update_map(f"m{i}", crop("A", 10 * i, 10 * i + 12), 0)
    engine.iterate()
    assert merger.calls == 6  # every pair once
    assert engine.iterate() == [] and merger.calls == 6
    engine.update_map("m0", crop("A", 0, 14), 1)  # one map changes: only its pairs again
    engine.iterate()
    assert merger.calls == 9


def test_adaptive_threshold_follows_table_5_6():
    p = EngineParams(adaptive=True)
    expected = {2: 0.95, 3: 0.948, 4: 0.946, 5: 0.944, 6: 0.942, 7: 0.940, 8: 0.938, 9: 0.936}
    for k, v in expected.items():
        assert p.threshold_for(k) == pytest.approx(v)
    assert EngineParams(adaptive=False).threshold_for(9) == 0.95
    assert EngineParams().adaptive  # on by default (thesis 5.3.3, docs/EXPERIMENTS.md)


def corrupted_world() -> np.ndarray:
    w = world()
    w[6:34, 24] = OCCUPIED  # walls B's first map has where there are none
    w[6:34, 33] = OCCUPIED
    return w


@pytest.mark.parametrize("recheck", [True, False])
def test_a_rejected_proposal_is_released_when_new_data_supports_it(recheck):
    merger = ScriptedMerger(true_rel("A", "B"))
    # No second-opinion merger: Hough finds a true rival here (B's half of room R2 on
    # A's room R1 scores 1.0 on 25% overlap), and this test is about the release.
    engine = Engine(EngineParams(merger="scripted", recheck_rejected=recheck, rival_mergers=()),
                    merger)
    engine.update_map("A", crop("A", 0, 40), 0)
    engine.update_map("B", crop("B", 20, 60, corrupted_world()), 0)
    kinds = [e.kind for e in engine.iterate()]
    assert "reject" in kinds and len(engine.rejected) == 1
    engine.update_map("B", crop("B", 20, 60), 1)
    kinds = [e.kind for e in engine.iterate()]
    if recheck:
        assert kinds[-3:] == ["release", "propose", "accept"]
        assert engine.summary()["largest"] == 2 and len(engine.rejected) == 0
    else:
        assert kinds[-2:] == ["propose", "fail"]  # the merger skipped the rejected transform
        assert engine.summary()["largest"] == 1


def deadlocked(engine: Engine) -> Engine:
    """A + B merged, then C, which ``SmallOnlyMerger`` cannot place on A + B's render
    (too large) and which shares only horizontal walls with B."""
    engine.update_map("A", crop("A", 20, 65), 0)
    engine.update_map("B", crop("B", 40, 85), 0)
    engine.iterate()
    assert engine.summary()["largest"] == 2
    engine.update_map("C", crop("C", 65, 120), 0)
    return engine


def test_component_merging_escapes_a_deadlock():
    # C shares only horizontal walls with B (a degenerate overlap, refused by the
    # constraint guard: tests/test_constraint.py); here the escape itself is tested.
    engine = deadlocked(Engine(EngineParams(merger="small", min_overlap=700, component_merging=True,
                                            min_constraint=0.0), SmallOnlyMerger()))
    accepted = [e for _ in range(6) for e in engine.iterate() if e.kind == "accept"]
    summary = engine.summary()
    assert summary["largest"] == 3
    assert accepted and accepted[-1].merger.endswith("+component")
    pose = summary["maps"]["C"]
    root_frame = engine.tree.leftmost(summary["roots"][0])
    assert Rigid2D(pose["x"], pose["y"], pose["yaw"]).close_to(
        true_rel(root_frame, "C"), dist=RES, angle=1e-6)


def test_without_component_merging_the_deadlock_stays():
    engine = deadlocked(Engine(EngineParams(merger="small", component_merging=False,
                                            part_merging=False, min_overlap=700),
                               SmallOnlyMerger()))
    for _ in range(6):
        engine.iterate()
    assert engine.summary()["largest"] == 2


def test_a_pair_of_maps_merges_their_components_out_of_a_deadlock():
    # The merger gives up on A + B's render, so C cannot join it as an item; the
    # pair B, C alone is a merge the rule accepts, and it carries C to A + B.
    engine = deadlocked(Engine(EngineParams(merger="small", min_overlap=700, min_constraint=0.0),
                               SmallOnlyMerger()))
    events = [e for _ in range(6) for e in engine.iterate()]
    summary = engine.summary()
    assert summary["largest"] == 3
    accepted = [e for e in events if e.kind == "accept"]
    assert len(accepted) == 1 and "through" in accepted[0].reason
    root = summary["roots"][0]
    pose = summary["maps"]["C"]
    assert Rigid2D(pose["x"], pose["y"], pose["yaw"]).close_to(
        true_rel(engine.tree.leftmost(root), "C"), dist=RES, angle=1e-6)
    # Its evidence is the pair: re-judging judges B and C, at their placement.
    left, right, t = engine._judged_pair(engine.tree.get(root))
    assert {left, right} == {"B", "C"}
    assert (t if left == "B" else t.inverse()).close_to(true_rel("B", "C"), dist=RES, angle=1e-6)
    # ... and the pair is part of the persisted state.
    again = unpack_state(pack_state(engine), SmallOnlyMerger())
    assert again._through == engine._through and root in again._through
    # Every pair of maps was tried once on these versions: nothing more to attempt.
    assert [e for e in engine.iterate() if e.kind == "propose"] == []


def test_stale_versions_are_ignored():
    engine = Engine(EngineParams(merger="scripted"), ScriptedMerger(None))
    assert engine.update_map("A", crop("A", 0, 20), 3)
    assert not engine.update_map("A", crop("A", 0, 30), 2)
    assert not engine.update_map("A", crop("A", 0, 30), 3)
    assert engine.map_versions() == {"A": 3}
    assert engine.grids["A"].shape == (40, 20)


@pytest.mark.parametrize("ambiguity, accepted", [(0.0, True), (0.03, False)])
def test_an_ambiguous_best_candidate_is_not_accepted(ambiguity, accepted):
    # A sees room R1 only, B sees both identical rooms: A's room fits either of B's
    # (the other lies outside A), so the true placement and the wrong one both score 1.
    a, b = crop("A", 0, 22), crop("B", 0, 72)
    room_on_room = Rigid2D(-5.0, 0.0, 0.0) @ true_rel("A", "B")
    merger = ScriptedMerger(room_on_room, true_rel("A", "B"))
    engine = Engine(EngineParams(merger="scripted", ambiguity=ambiguity, accept_overlap=0.0),
                    merger)
    engine.update_map("A", a, 0)
    engine.update_map("B", b, 0)
    events = engine.iterate()
    assert (engine.summary()["largest"] == 2) == accepted
    if not accepted:
        assert events[-1].kind == "fail" and "ambiguous" in events[-1].reason
        assert len(engine.rejected) == 0  # not evidence against either placement


class FarMerger(LocalMerger):
    """Always proposes a transform that puts the maps far apart: EvaLIM scores 0."""

    name = "far"

    def _propose(self, a: OccupancyGrid, b: OccupancyGrid, options: MergeOptions) -> list[Candidate]:
        t = Rigid2D(1000.0, 0.0, 0.0)
        return [Candidate.scored(t, options.evaluator(a, b).evaluate(t), self.name)]


def test_a_candidate_without_overlap_is_a_failed_attempt_not_a_rejection():
    engine = Engine(EngineParams(merger="far"), merger=FarMerger())
    engine.update_map("A", crop("A", *STAGES[-1]["A"]), 0)
    engine.update_map("B", crop("B", *STAGES[-1]["B"]), 0)
    events = engine.iterate()
    assert len(engine.rejected) == 0
    fails = [e for e in events if e.kind == "fail"]
    assert fails and "score 0" in fails[0].reason
    assert engine.history.count("A", "B") == 1


def test_progress_is_reported_after_reevaluation_and_each_accepted_merge():
    engine = staged_engine()
    feed(engine, len(STAGES) - 1)
    calls: list[int] = []
    events = engine.iterate(progress=lambda evs: calls.append(len(engine.tree.hypotheses)))
    accepted = [e for e in events if e.kind == "accept"]
    assert accepted, "the staged fleet merges in its first iteration"
    # one call after re-evaluation (no hypothesis yet), then one per accepted merge
    assert calls == list(range(len(accepted) + 1))


def test_should_stop_ends_an_iteration_between_attempts():
    # Three lone maps need two attempts; a caller that asks to stop after the
    # first gets one attempt now and the rest in the next iteration.
    def room(k: int) -> OccupancyGrid:
        w = np.full((30, 30), FREE, np.int8)
        w[0, :] = w[-1, :] = w[:, 0] = w[:, -1] = OCCUPIED
        w[5:8 + k, 5:9] = OCCUPIED
        return OccupancyGrid.from_states(w, 0.1)

    calls: list[int] = []
    eng = Engine(EngineParams())
    for i in range(3):
        eng.update_map(f"m{i}", room(i), 0)

    def stop() -> bool:
        calls.append(1)
        return len(calls) > 1

    first = eng.iterate(should_stop=stop)
    assert sum(e.kind == "propose" for e in first) == 1
    assert sum(e.kind == "propose" for e in eng.iterate()) >= 1


def test_memory_is_flat_when_map_versions_change_but_not_their_size():
    """A merger runs for hours on maps that change every second: with the maps'
    sizes fixed, what the engine holds (maps, one render per live hypothesis, the
    bounded log) must not grow with the iterations (docs/bench/workers.md)."""
    import gc
    import tracemalloc

    engine = staged_engine(log_size=8, **THESIS_RULE)
    final = STAGES[-1]
    # two versions of each final map that differ in a few cells, alternated
    grids = [{n: crop(n, c0, c1) for n, (c0, c1) in final.items()} for _ in range(2)]
    for g in grids[1].values():
        g.logodds[0, 0] = -g.logodds[0, 0] if g.logodds[0, 0] else 1.0
    version = 0

    def one_round() -> None:
        nonlocal version
        version += 1
        for n, g in grids[version % 2].items():
            engine.update_map(n, g, version)
        engine.iterate()

    for _ in range(6):  # the tree forms
        one_round()
    assert len(engine.tree.hypotheses) == 2
    held = engine.held_bytes()
    assert held["maps"] == sum(g.logodds.nbytes for g in grids[0].values())
    assert held["renders"] > 0 and len(engine._renders) <= len(engine.tree.hypotheses)
    import os

    mine = [tracemalloc.Filter(True, os.path.join("*", "remmerg", "*"))]
    tracemalloc.start()
    try:
        traced = []
        for _ in range(3):  # warm-up (first-use caches), then two windows of 20
            for _ in range(10 if not traced else 20):
                one_round()
            gc.collect()  # garbage cycles waiting for the collector are not kept memory
            snap = tracemalloc.take_snapshot().filter_traces(mine)
            traced.append(sum(t.size for t in snap.traces))
    finally:
        tracemalloc.stop()
    assert engine.held_bytes() == held  # same maps, same renders
    assert len(engine.tree.hypotheses) == 2 and version == 56
    # what the package's code allocated and still holds; anything kept per
    # iteration (an event list: ~30 KB per window) grows both windows alike,
    # what only warms up does not grow the second one (numpy's own small caches
    # are not the package's and are left out)
    grown = traced[2] - traced[1]
    # (by hash seed, a dict of the package may resize once in the second window:
    # 0.02-2.1 KB measured over PYTHONHASHSEED 1-6 and a CI run, a one-off step)
    assert grown < 8192, f"{grown} bytes more over 20 iterations ({traced})"


@pytest.mark.parametrize("items_hold, items_accept, held", [
    (True, True, True), (True, False, False), (False, True, False)])
def test_a_merge_through_a_pair_holds_while_its_items_would_merge(items_hold, items_accept,
                                                                  held):
    # A merge made through a pair of maps is re-judged on that pair; when the pair
    # alone no longer carries it, the rule judging the items as any merge of theirs
    # keeps it (items_hold). The two judgements are faked here: the branching is
    # what is tested (the judgements are tests/test_acceptance.py's).
    from remmerg.local_merging.acceptance import Verdict

    engine = deadlocked(Engine(EngineParams(merger="small", min_overlap=700, min_constraint=0.0,
                                            items_hold=items_hold), SmallOnlyMerger()))
    for _ in range(6):
        engine.iterate()
    root = engine.summary()["roots"][0]
    h = engine.tree.get(root)
    assert root in engine._through
    asked = []

    def judged(hyp, left, right, t, r, a, b, rejected):
        asked.append({left, right})
        if (left, right) == (hyp.left, hyp.right):
            return ("", Verdict(True, r.score, 0.95)) if items_accept else \
                ("ambiguous: rival", Verdict(False, r.score, 0.95, refusal="ambiguous: rival"))
        return "no longer decisive", Verdict(False, r.score, 0.95)

    engine._judge_on = judged  # type: ignore[method-assign]
    refusal, _ = engine._judge_again(h, engine._evaluator(h.left, h.right).evaluate(h.transform))
    assert (refusal == "") == held
    assert asked[0] == {"B", "C"}  # the pair it was accepted through, first
    assert len(asked) == (2 if items_hold else 1)


@pytest.mark.parametrize("items_settle, items, merged", [
    (True, "real", True), (True, "refused", False), (True, "close rival", False),
    (True, "far rival", True), (False, "real", False)])
def test_a_refused_pair_of_maps_is_settled_on_their_items(items_settle, items, merged):
    # The pair B, C alone is refused here (faked: as in a periodic corridor, a rival
    # placement of the two maps within the margin); carried to the items, where A's
    # map is evidence too, its placement is judged by the whole rule on the renders
    # (items_settle), and must be decisive there: its best distinct rival must leave
    # 3x its disagreement. The items' judgement is the real one, or faked: refused,
    # or accepted with a rival that leaves 1.5x or 4x.
    from dataclasses import replace

    from remmerg.local_merging.acceptance import Verdict

    engine = deadlocked(Engine(EngineParams(merger="small", min_overlap=700, min_constraint=0.0,
                                            items_settle=items_settle), SmallOnlyMerger()))
    real_pair, real_items = engine._judge_pair, engine._judge_items
    refused, asked = [], []

    def pair(left, right, sig, emit, note=""):
        res, verdict, thr = real_pair(left, right, sig, emit, note)
        if note and verdict is not None and verdict.accepted:
            refused.append({left, right})
            verdict = Verdict(False, verdict.score, thr, refusal="ambiguous: faked rival")
        return res, verdict, thr

    def judged(left, right, carried, rule):
        asked.append({left, right})
        verdict, best = real_items(left, right, carried, rule)
        if items == "refused":
            verdict = Verdict(False, verdict.score, rule.threshold, refusal="ambiguous: faked")
        elif verdict.accepted and items != "real":
            lack = 1.5 if items == "close rival" else 4.0
            verdict = replace(verdict, rival=1.0 - lack * max(1.0 - best.score, 0.005))
        return verdict, best

    engine._judge_pair = pair  # type: ignore[method-assign]
    engine._judge_items = judged  # type: ignore[method-assign]
    events = [e for _ in range(6) for e in engine.iterate()]
    summary = engine.summary()
    assert refused and refused[0] == {"B", "C"}
    assert summary["largest"] == (3 if merged else 2)
    assert bool(asked) == items_settle  # refused pairs (B, C; A, C under the threshold)
    unsettled = [e.reason for e in events if e.kind == "fail" and "not settled" in e.reason]
    if items_settle and not merged:
        assert unsettled  # the log says why
    if items == "close rival" and items_settle:
        assert any("leaves 1.5x < 3x" in r for r in unsettled)
    if merged:
        root = summary["roots"][0]
        accepted = [e for e in events if e.kind == "accept"]
        assert len(accepted) == 1 and "settled on the items" in accepted[0].reason
        assert "B of" in accepted[0].reason  # the pair that placed it
        assert root not in engine._through  # an ordinary merge of the items: judged on them
        pose = summary["maps"]["C"]
        assert Rigid2D(pose["x"], pose["y"], pose["yaw"]).close_to(
            true_rel(engine.tree.leftmost(root), "C"), dist=RES, angle=1e-6)

"""Benchmark of a partition's heal: from the hand-over to the first tree over all maps.

``tools/bench partition [--robots 8,32] [--merge-seconds 15]`` builds, for each
fleet size, N overlapping map crops of one floor plan (the integration tests'
fleet: ``tests/integration/conftest.write_fleet_maps``), splits them between two
merge services (even robots on side A, odd on side B, as two halves of a cut
network; side B also holds robot r00's map from before the cut), lets each
side merge for ``--merge-seconds`` of engine iterations,
and then heals: side A takes side B's state hand-over (``MergeService.on_state``:
decode, EvaLIM of the contested hypotheses on the newest maps, state merge,
engine rebuilt, state persisted, tree message built). It reports the time from
the hand-over's arrival to that first tree, which holds every map of both
sides, and the time to the first tree of the next full iteration.

In-process (no Zenoh): the transport adds one query round trip on loopback
(milliseconds) to these numbers.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "run_size"]


def _side(name: str, maps: dict[str, Any], state: Path, seconds: float) -> Any:
    from remmerg.node.merge_service import MergeService

    from remmerg.codec.wire import encode_map

    m = MergeService("bench", name, state=state, t_max=0.5)
    m.activate()
    for robot, grid in maps.items():
        m.on_map(f"remmerg/bench/map/{robot}", encode_map(robot, 1, grid, fleet="bench", stamp=0.0))
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        k += 1
        m.step(k * 10.0)
    return m


def run_size(n: int, seconds: float, tmp: Path) -> dict[str, Any]:
    """One fleet of ``n`` robots split in two, merged apart, then healed."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    from integration.conftest import write_fleet_maps
    from remmerg.node.handover import engine_state

    from remmerg.codec.wire import decode_tree
    from remmerg.global_merging.state_merge import contested
    from remmerg.maps.mapio import read_map

    grids = {f"r{i:02d}": read_map(p) for i, p in enumerate(write_fleet_maps(tmp / f"maps{n}", n=n))}
    names = sorted(grids)
    a = _side("m-a", {r: grids[r] for r in names[0::2]}, tmp / f"a{n}.state", seconds)
    # side B also held r00's map from before the cut: both sides may merge it (contested)
    b = _side("m-b", {r: grids[r] for r in [names[0], *names[1::2]]}, tmp / f"b{n}.state", seconds)
    for r in names[1::2]:  # the healed network brings side B's maps to A
        from remmerg.codec.wire import encode_map

        a.on_map(f"remmerg/bench/map/{r}", encode_map(r, 1, grids[r], fleet="bench", stamp=0.0))
    n_contested = len(contested(engine_state(a.engine, "m-a", {}), engine_state(b.engine, "m-b", {})))
    hyps = (len(a.engine.tree.hypotheses), len(b.engine.tree.hypotheses))
    payload = b.store.snapshot
    t0 = time.perf_counter()
    tree = decode_tree(a.on_state("remmerg/bench/state/m-b", payload))
    t_heal = time.perf_counter() - t0
    t1 = time.perf_counter()
    a.step(1e9)
    t_iter = time.perf_counter() - t1
    return {"robots": n, "hyps_a": hyps[0], "hyps_b": hyps[1], "contested": n_contested,
            "maps_in_tree": len(tree.map_versions), "state_kb": len(payload) / 1024,
            "heal_s": t_heal, "next_iteration_s": t_iter,
            "largest_after": max(a.engine.tree.size(r) for r in a.engine.tree.top_level())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench partition", description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", default="8,32", help="fleet sizes, comma-separated (default 8,32)")
    p.add_argument("--merge-seconds", type=float, default=15.0,
                   help="engine time each side merges before the heal (default 15)")
    a = p.parse_args(argv)
    try:
        sizes = [int(x) for x in a.robots.split(",")]
        if not sizes or min(sizes) < 2 or not a.merge_seconds >= 0:
            raise ValueError
    except ValueError:
        print(f"tools/bench partition: --robots needs integers >= 2, got {a.robots!r}", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in sizes:
            rows.append(run_size(n, a.merge_seconds, Path(d)))
    print("| robots | hypotheses A / B | contested | maps in first tree | state KiB | "
          "heal -> first tree (s) | next iteration (s) | largest after |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['robots']} | {r['hyps_a']} / {r['hyps_b']} | {r['contested']} | "
              f"{r['maps_in_tree']} | {r['state_kb']:.1f} | {r['heal_s']:.3f} | "
              f"{r['next_iteration_s']:.2f} | {r['largest_after']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

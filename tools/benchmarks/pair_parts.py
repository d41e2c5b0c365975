"""Parts of a ``remmerg pair`` process, for ``tools/bench pair --process --breakdown``.

``python -m remmerg.tools.benchmarks.pair_parts startup A.yaml B.yaml``: what the
process does before its search (interpreter, imports, the command line with every
merger registered, both maps read), then exits.
``... no-second-opinion A.yaml B.yaml``: ``remmerg pair A B --json -q`` with a
rule that asks no merger for a second opinion (``rival_mergers=()``); not the
project's rule, only a measure of what the second opinion costs.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    from dataclasses import replace

    from remmerg.tools import cmd_pair

    what, rest = argv[0], [*argv[1:], "--json", "-q"]
    if what == "startup":
        import cv2

        from remmerg.maps.mapio import read_map

        cfg = cmd_pair.parse_config(rest)
        cv2.setNumThreads(1)
        read_map(cfg.map_a, require_known=True).freeze()
        read_map(cfg.map_b, require_known=True).freeze()
        return 0
    if what == "no-second-opinion":
        rule = cmd_pair.PairConfig.rule
        cmd_pair.PairConfig.rule = lambda self: replace(rule(self), rival_mergers=())  # type: ignore[method-assign]
        return int(cmd_pair.main(rest))
    raise SystemExit(f"pair_parts: unknown part {what!r}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Benchmarks of remmerg: ``tools/bench AREA [ARGS...]`` prints a table.

Each AREA is a module ``remmerg.tools.benchmarks.AREA`` with ``main(argv)``. Not
part of the test suite; record results (with the command) in BENCHMARKS.md. Also
runnable as ``python -m remmerg.tools.benchmarks AREA``.
"""

import importlib
import pkgutil
import sys


def _areas() -> list[str]:
    from remmerg.tools import benchmarks as pkg

    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))


def main(argv: list[str]) -> int:
    areas = _areas()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: tools/bench AREA [ARGS...]   (AREA --help for its options)")
        print("areas: " + ", ".join(areas))
        return 0
    if argv[0] not in areas:
        print(f"tools/bench: unknown area {argv[0]!r}; areas: {', '.join(areas)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"remmerg.tools.benchmarks.{argv[0]}")
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

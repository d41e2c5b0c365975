"""The benchmarks, one module per area (``tools/bench AREA``; see BENCHMARKS.md).

Each module has ``main(argv)`` and prints a table; :mod:`.__main__` dispatches.
"""

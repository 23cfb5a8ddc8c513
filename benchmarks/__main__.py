"""``python -m benchmarks [NAME ...]``: run the benchmarks (all by default)."""

import sys

import workbench  # noqa: F401  (dolfinx_solver first)

BENCHMARKS = {
    "sphere": "benchmarks.sphere",
    "actuator": "benchmarks.actuator",
    "cycle": "benchmarks.cycle",
    "sweep": "benchmarks.sweep",
    "thickness": "benchmarks.thickness",
    "factorisation": "benchmarks.factorisation",
}


def main(argv: list[str]) -> int:
    import importlib

    names = argv or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; known: {sorted(BENCHMARKS)}", file=sys.stderr)
        return 2
    for name in names:
        importlib.import_module(BENCHMARKS[name]).main()
    return 0


raise SystemExit(main(sys.argv[1:]))

"""Full-size benchmarks (``python -m benchmarks``); not part of ``make test``."""

import workbench  # noqa: F401  (dolfinx_solver before dolfinx/petsc4py, as in every entry point)

"""FEniCSx workbench for pneumatic snapping-shell actuators.

Units throughout: millimetre, megapascal (N/mm^2), second; hence volumes in mm^3, energies in
mJ (N mm), masses in tonnes, densities in t/mm^3. 1 mbar = 1e-4 MPa.

``dolfinx_solver`` must be imported before dolfinx, petsc4py or slepc4py (it points them at the
PETSc/SLEPc build inside the wheel); this is the one place that does it.
"""

import dolfinx_solver  # noqa: F401  (must come first)

MBAR = 1.0e-4
"""One millibar in MPa."""

__version__ = "0.1.0"

"""FEniCSx workbench for pneumatic snapping-shell actuators.

Units throughout: millimetre, megapascal (N/mm^2), second; hence volumes in mm^3, energies in
mJ (N mm), masses in tonnes, densities in t/mm^3. 1 mbar = 1e-4 MPa.

``dolfinx_solver`` must be imported before dolfinx, petsc4py or slepc4py (it points them at the
PETSc/SLEPc build inside the wheel); this is the one place that does it. Before it, freed
memory is kept in the heap (:mod:`workbench.heap`: MUMPS's factors are not faulted in afresh for
every factorisation).
"""

from workbench.heap import keep_freed_memory

keep_freed_memory()

import dolfinx_solver  # noqa: E402, F401  (before dolfinx, petsc4py and slepc4py)

# slepc4py registers a second exit-time cleanup of PETSc's garbage on COMM_WORLD (collective)
# when it is first imported: imported on some ranks only (a sweep's group that needs a mode,
# workbench.branching) it left those ranks duplicating COMM_WORLD at exit while the others
# were in MPI_Finalize, a hang. Imported here, every rank registers it.
from slepc4py import SLEPc  # noqa: E402, F401

MBAR = 1.0e-4
"""One millibar in MPa."""

__version__ = "0.1.0"

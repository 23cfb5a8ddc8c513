import pytest
from mpi4py import MPI

import workbench  # noqa: F401  (dolfinx_solver before dolfinx)


@pytest.fixture
def comm():
    return MPI.COMM_WORLD

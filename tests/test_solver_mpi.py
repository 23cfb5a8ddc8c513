"""1-rank against N-rank agreement (run under ``mpirun -n 2`` by ``make test``)."""

import numpy as np
import pytest
from mpi4py import MPI

from workbench.verify_sphere import SphereCase, run_sphere


@pytest.mark.mpi
@pytest.mark.parametrize("formulation", ["displacement", "mixed"])
def test_pressures_agree_between_one_rank_and_all_ranks(formulation):
    # The same case on COMM_WORLD (distributed) and on COMM_SELF (each rank alone) gives the same
    # pressures to 1e-8 relative: the assembly, the bordered system and the stepping do not depend
    # on the partition beyond round-off.
    case = SphereCase(size=0.3, formulation=formulation, kappa_over_mu=1e3, steps=6)
    parallel = run_sphere(MPI.COMM_WORLD, case, show_progress=False)
    serial = run_sphere(MPI.COMM_SELF, case, show_progress=False)
    assert parallel["ranks"] == MPI.COMM_WORLD.size
    assert parallel["dofs"] == serial["dofs"]
    p_par, p_ser = np.array(parallel["pressure"]), np.array(serial["pressure"])
    np.testing.assert_allclose(p_par[1:], p_ser[1:], rtol=1e-8)
    np.testing.assert_allclose(parallel["volume"], serial["volume"], rtol=1e-10)
    # Every rank holds the same (broadcast) result.
    gathered = MPI.COMM_WORLD.allgather(p_par[-1])
    assert max(gathered) == min(gathered)

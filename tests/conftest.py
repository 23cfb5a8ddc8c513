import pytest
from mpi4py import MPI

import workbench  # noqa: F401  (dolfinx_solver before dolfinx)


def pytest_configure(config):
    """Wait for another process's compile of the same form (pytest-xdist's workers).

    DOLFINx's JIT waits 10 s for a form another process is compiling, then fails; two workers
    that reach the same (uncached) form together would fail with the shell's forms.
    """
    import dolfinx.jit

    opts = dolfinx.jit.DOLFINX_DEFAULT_JIT_OPTIONS
    opts["timeout"] = (3600, opts["timeout"][1])


@pytest.fixture
def comm():
    return MPI.COMM_WORLD


@pytest.fixture
def mirror_map_check():
    """A check of the mirror follower's map between a half and a mirrored full model.

    ``check(half, full, state_tol, asymmetry_tol, min_move)`` (problems at the same state):
    the half state extended by the mirror is the full one and the full state restricted is
    the half one (mm, max norm), the full state has no antisymmetric part, and it is a real
    deformation (largest displacement above ``min_move``). Returns the map and the full state.
    """
    from workbench.mirror import MirrorMap

    def check(half, full, state_tol, asymmetry_tol, min_move):
        mirror_map = MirrorMap(MPI.COMM_WORLD, half, full)
        x_half, x_full = half.get_state(), full.get_state()
        assert full.max_displacement(x_full) > min_move
        assert full.max_displacement(mirror_map.extend(x_half) - x_full) < state_tol
        assert half.max_displacement(mirror_map.restrict(x_full) - x_half) < state_tol
        assert mirror_map.asymmetry(x_full) < asymmetry_tol
        return mirror_map, x_full

    return check

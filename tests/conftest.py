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


@pytest.fixture
def jacobian_assembly_check():
    """A check that a bordered system's K is DOLFINx's (workbench.assembly).

    ``check(system, rtol)``: K at the system's current state, with and without the Dirichlet
    conditions, by the positioned assembler the system uses and by DOLFINx's assembler (the
    system's fallback): the relative Frobenius norm of the difference is at most ``rtol``.
    """
    from dolfinx import fem

    def check(system, rtol):
        form = system.jacobian_form
        constants, coefficients = fem.pack_constants(form), fem.pack_coefficients(form)
        positioned = system._assembler
        assert positioned is not None  # the form is one the positioned assembler handles
        try:
            for apply_bcs in (True, False):
                matrices = []
                for assembler in (positioned, None):
                    system._assembler = assembler
                    A = system.A.duplicate()
                    A.zeroEntries()
                    system.assemble_field_block(A, constants, coefficients, apply_bcs)
                    A.assemble()
                    matrices.append(A)
                ours, dolfinx_k = matrices
                assert dolfinx_k.norm() > 0.0
                dolfinx_k.axpy(-1.0, ours)
                assert dolfinx_k.norm() <= rtol * ours.norm(), (apply_bcs, dolfinx_k.norm())
                for A in matrices:
                    A.destroy()
        finally:
            system._assembler = positioned

    return check

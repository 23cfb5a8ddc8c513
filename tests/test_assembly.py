"""The Jacobian's positioned assembly (workbench.assembly) against DOLFINx's assembler."""

import numpy as np
import pytest
import ufl
from dolfinx import fem
from petsc4py import PETSc

from workbench.assembly import PositionedAssembler
from workbench.verify_sphere import SphereCase, build_problem, run_sphere


def _deformed(problem, pressure: float, seed: int):
    """The problem at a generic state: a random displacement (and solid pressure) field."""
    rng = np.random.default_rng(seed + problem.comm.rank)
    state = problem.state
    state.x.array[:] = 1e-3 * rng.standard_normal(state.x.array.shape)
    state.x.scatter_forward()
    problem.pressure.value = pressure
    return problem


@pytest.mark.mpi
@pytest.mark.parametrize(
    "formulation, pressure_element",
    [("mixed", "P1"), ("mixed", "P0"), ("displacement", "P1")],
)
def test_the_positioned_jacobian_is_dolfinxs(comm, jacobian_assembly_check, formulation,
                                             pressure_element):  # fmt: skip
    # The sphere octant's K - p V'' (the volume integral and the wetted surface's facet
    # integral; the mixed element unblocked, 34 x 34 per cell, the displacement one blocked,
    # bs = 3), at a random state under a cavity pressure of 0.05 mu: the same matrix as
    # DOLFINx assembles, with and without the symmetry planes' conditions (measured: equal to
    # the last bit on 1 rank, 7e-16 relative on 2, where the ghost rows' sums are ordered by
    # PETSc's stash).
    case = SphereCase(size=0.3, formulation=formulation, pressure_element=pressure_element)
    problem, _ = build_problem(comm, case)
    jacobian_assembly_check(_deformed(problem, 0.05, seed=1).system, rtol=1e-13)


def test_forms_with_interior_facet_integrals_are_left_to_dolfinx(comm):
    # An interior facet integral needs both cells' data: not a form the positioned assembler
    # takes (the system then assembles with DOLFINx's), unlike the cell and exterior facet
    # integrals of the model's Jacobians.
    problem, _ = build_problem(comm, SphereCase(size=0.4))
    space = problem.space
    u, v = ufl.TrialFunction(space), ufl.TestFunction(space)
    jump = fem.form(ufl.inner(ufl.jump(u), ufl.jump(v)) * ufl.dS)
    volume = fem.form(ufl.inner(u, v) * ufl.dx + ufl.inner(u, v) * ufl.ds)
    assert not PositionedAssembler.handles(jump, space)
    assert PositionedAssembler.handles(volume, space)
    assert PositionedAssembler.handles(problem.system.jacobian_form, space)


@pytest.mark.mpi
def test_several_cell_and_facet_integrals_are_each_assembled_with_their_own_kernel(comm):
    # A form of two cell integrals over tagged halves of the octant (different integrands)
    # plus one over all cells and one exterior facet integral: each integral's kernel, cells
    # and coefficients are paired as DOLFINx pairs them (the same matrix to 1e-13).
    from dolfinx import mesh as dmesh
    from dolfinx.fem import petsc as fem_petsc

    problem, _ = build_problem(comm, SphereCase(size=0.4))
    space = problem.space
    domain = space.mesh
    tdim = domain.topology.dim
    n_cells = domain.topology.index_map(tdim).size_local
    midpoints = dmesh.compute_midpoints(domain, tdim, np.arange(n_cells, dtype=np.int32))
    cells = np.arange(n_cells, dtype=np.int32)
    tags = dmesh.meshtags(domain, tdim, cells, np.where(midpoints[:, 0] > 0.5, 2, 1))
    dx = ufl.Measure("dx", domain=domain, subdomain_data=tags)
    u, v = ufl.TrialFunction(space), ufl.TestFunction(space)
    state = _deformed(problem, 0.0, seed=2).state
    weight = 1.0 + ufl.inner(state, state)  # a coefficient, different per cell
    form = fem.form(
        ufl.inner(ufl.grad(u), ufl.grad(v)) * dx(1)
        + 3.0 * weight * ufl.inner(u, v) * dx(2)
        + ufl.inner(u, v) * ufl.dx
        + weight * ufl.inner(u, v) * ufl.ds
    )
    assert PositionedAssembler.handles(form, space)
    assembler = PositionedAssembler(form, space, [])
    values = assembler.tabulate(fem.pack_constants(form), fem.pack_coefficients(form), False)
    ours = fem_petsc.create_matrix(form)  # (local rows and columns through its LGMap)
    ours.setValuesLocalCSR(*assembler.local_csr, values, addv=PETSc.InsertMode.ADD_VALUES)
    ours.assemble()
    reference = fem_petsc.assemble_matrix(form)
    reference.assemble()
    assert reference.norm() > 0.0
    reference.axpy(-1.0, ours)
    assert reference.norm() <= 1e-13 * ours.norm()


def test_the_sphere_inflates_the_same_with_dolfinxs_assembler(comm, monkeypatch):
    # The system's other path (a form the positioned assembler does not take: DOLFINx's
    # assembler into a CSR-preallocated matrix) traces the same volume-controlled path: every
    # pressure to 1e-10 (the two matrices agree to round-off; measured: equal).
    case = SphereCase(size=0.4, steps=6)
    positioned = run_sphere(comm, case, show_progress=False)
    monkeypatch.setattr(PositionedAssembler, "handles", staticmethod(lambda form, space: False))
    fallback = run_sphere(comm, case, show_progress=False)
    assert positioned["status"] == fallback["status"] == "complete"
    assert len(positioned["pressure"]) == len(fallback["pressure"]) == 7
    np.testing.assert_allclose(fallback["pressure"], positioned["pressure"], rtol=1e-10)

"""The neo-Hookean energy's two splits on homogeneous deformations of one cube (exact numbers)."""

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

from workbench.materials import NeoHookean

MU, KAPPA = 0.68, 680.0


def energy_density(comm, split: str, F: np.ndarray) -> float:
    """W(F^T F) integrated over the unit cube (= W for a homogeneous F)."""
    cube = mesh.create_unit_cube(comm, 1, 1, 1)
    material = NeoHookean(mu=MU, kappa=KAPPA, split=split).on(cube)
    Fc = ufl.as_matrix(F.tolist())
    form = fem.form(material.strain_energy(Fc.T * Fc, ufl.det(Fc)) * ufl.dx(domain=cube))
    return comm.allreduce(fem.assemble_scalar(form))


@pytest.mark.parametrize("split", ["isochoric", "none"])
def test_small_strain_moduli_are_mu_and_kappa(comm, split):
    # Dilatation (1 + e) I: W = 9/2 kappa e^2 (1 + O(e)); simple shear g: W = mu/2 g^2 exactly
    # (det F = 1). Both splits, e = g = 1e-5: relative error O(e), tolerance 1e-4.
    e = 1e-5
    w = energy_density(comm, split, (1 + e) * np.eye(3))
    assert w == pytest.approx(4.5 * KAPPA * e**2, rel=1e-4)
    g = 1e-5
    shear = np.eye(3)
    shear[0, 1] = g
    assert energy_density(comm, split, shear) == pytest.approx(0.5 * MU * g**2, rel=1e-4)


def test_splits_agree_on_volume_preserving_deformations(comm):
    # det F = 1: J^(-2/3) = 1 and ln J = 0, so both are mu/2 (tr C - 3); to round-off.
    F = np.array([[1.3, 0.4, 0.0], [0.0, 1.0 / 1.3, 0.2], [0.0, 0.0, 1.0]])
    iso, none = (energy_density(comm, s, F) for s in ("isochoric", "none"))
    assert abs(np.linalg.det(F) - 1.0) < 1e-14
    assert none == pytest.approx(iso, rel=1e-12)
    assert iso == pytest.approx(0.5 * MU * (np.trace(F.T @ F) - 3.0), rel=1e-12)


def test_without_the_split_a_dilatation_of_a_sheared_state_costs_shear_energy(comm):
    # lambda F with det F = 1: the isochoric W_dev does not change (J^(-2/3) tr C is
    # invariant), the unsplit one grows by mu/2 ((l^2 - 1) tr C - 6 ln l) above the same
    # volumetric part. Checked against those closed forms (round-off).
    F = np.array([[1.5, 0.6, 0.0], [0.0, 1.0 / 1.5, 0.0], [0.0, 0.0, 1.0]])
    lam = 1.01
    J = lam**3
    tr_c = np.trace(F.T @ F)
    iso = energy_density(comm, "isochoric", lam * F)
    none = energy_density(comm, "none", lam * F)
    assert iso == pytest.approx(0.5 * MU * (tr_c - 3) + 0.5 * KAPPA * (J - 1) ** 2, rel=1e-12)
    k = KAPPA - 2 * MU / 3
    expected = 0.5 * MU * (lam**2 * tr_c - 3 - 2 * np.log(J)) + 0.5 * k * (J - 1) ** 2
    assert none == pytest.approx(expected, rel=1e-12)

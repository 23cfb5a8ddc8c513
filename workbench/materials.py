"""Hyperelastic materials as small dataclasses with a ``strain_energy``.

Parameters may be floats or ``dolfinx.fem.Constant``; :meth:`NeoHookean.on` turns them into
Constants on a mesh so that a sweep can change them without recompiling forms.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import ufl
from dolfinx import fem

from workbench.config import SettingsError, check_choice, check_keys, check_range, given_or_default

SPLITS = ("isochoric", "none")


@dataclass
class NeoHookean:
    """Compressible neo-Hookean solid, W(C) = W_dev(C) + U(J), J = sqrt(det C).

    Two ways to split it (``split``), equal in the incompressible limit and both with
    small-strain shear modulus mu and bulk modulus kappa:

    - ``"isochoric"`` (Flory): W = mu/2 (J^(-2/3) tr C - 3) + kappa/2 (J - 1)^2. W_dev does not
      resist a change of volume at all, so in the mixed formulation every volume change that
      the solid pressure's space does not see (J - 1 orthogonal to P1) costs nothing.
    - ``"none"``: W = mu/2 (tr C - 3 - 2 ln J) + (kappa - 2 mu/3)/2 (J - 1)^2. W_dev linearises
      to mu eps : eps, which carries 2 mu/3 of the bulk modulus pointwise, so those volume
      changes cost shear-modulus energy instead of none.

    Attributes:
        mu: Shear modulus (MPa); Smooth-Sil 950: mu = 2 C1 = 0.68 MPa.
        kappa: Bulk modulus (MPa). kappa/mu >= 1e3 is nearly incompressible (use the mixed
            formulation there, see :mod:`workbench.problem`).
        density: Mass density (t/mm^3), for dynamics and the mass report.
        split: ``"isochoric"`` or ``"none"`` (above).
    """

    mu: float | fem.Constant = 0.68
    kappa: float | fem.Constant = 680.0
    density: float = 1.24e-9
    split: str = "isochoric"

    @classmethod
    def from_dict(cls, d: dict, name: str = "material") -> NeoHookean:
        """Build from a settings table ``{mu, kappa | kappa_over_mu, density}``."""
        check_keys(name, d, ["model", "mu", "kappa", "kappa_over_mu", "density", "split"])
        if d.get("model", "neo_hookean") != "neo_hookean":
            raise SettingsError(f"{name}.model = {d['model']!r} is not one of ['neo_hookean']")
        mu = check_range(f"{name}.mu", given_or_default(d, cls, "mu"), 0.0, None, low_open=True)
        if "kappa" in d and "kappa_over_mu" in d:
            raise SettingsError(f"give {name}.kappa or {name}.kappa_over_mu, not both")
        if "kappa_over_mu" in d:
            ratio = check_range(
                f"{name}.kappa_over_mu", d["kappa_over_mu"], 0.0, None, low_open=True
            )
            kappa = ratio * mu
        else:
            kappa = check_range(
                f"{name}.kappa", d.get("kappa", 1000 * mu), 0.0, None, low_open=True
            )
        density = check_range(f"{name}.density", given_or_default(d, cls, "density"), 0.0, None)
        split = check_choice(f"{name}.split", given_or_default(d, cls, "split"), SPLITS)
        if split == "none" and kappa <= 2.0 * mu / 3.0:
            raise SettingsError(
                f"{name}.split = 'none' needs kappa > 2 mu / 3 = {2 * mu / 3:g} MPa (got {kappa:g})"
            )
        return cls(mu=mu, kappa=kappa, density=density, split=split)

    def on(self, mesh) -> NeoHookean:
        """A copy whose moduli are ``fem.Constant`` on ``mesh`` (idempotent)."""

        def const(value):
            return value if isinstance(value, fem.Constant) else fem.Constant(mesh, float(value))

        return replace(self, mu=const(self.mu), kappa=const(self.kappa))

    def deviatoric_energy(self, C, J=None):
        """W_dev: mu/2 (J^(-2/3) tr C - 3) or mu/2 (tr C - 3 - 2 ln J) (``split``).

        Pass J = det F to spare sqrt(det C).
        """
        J = ufl.sqrt(ufl.det(C)) if J is None else J
        if self.split == "none":
            return 0.5 * self.mu * (ufl.tr(C) - 3.0 - 2.0 * ufl.ln(J))
        return 0.5 * self.mu * (J ** (-2.0 / 3.0) * ufl.tr(C) - 3.0)

    @property
    def volumetric_modulus(self):
        """The modulus of U(J) = k/2 (J - 1)^2: kappa, or kappa - 2 mu/3 without the split."""
        return self.kappa - 2.0 * self.mu / 3.0 if self.split == "none" else self.kappa

    def volumetric_energy(self, J):
        """U(J) = k/2 (J - 1)^2 with k = :attr:`volumetric_modulus`."""
        return 0.5 * self.volumetric_modulus * (J - 1.0) ** 2

    def strain_energy(self, C, J=None):
        """Total strain energy density W(C) (MPa = mJ/mm^3); J = sqrt(det C) unless given."""
        J = ufl.sqrt(ufl.det(C)) if J is None else J
        return self.deviatoric_energy(C, J) + self.volumetric_energy(J)

    def mixed_energy(self, C, solid_pressure, J=None):
        """Perturbed-Lagrangian energy for a u-p formulation.

        W = W_dev(C) + p_s (J - 1) - p_s^2 / (2 k), k = :attr:`volumetric_modulus`;
        stationarity in p_s gives p_s = k (J - 1), and kappa -> inf gives exact
        incompressibility.
        """
        J = ufl.sqrt(ufl.det(C)) if J is None else J
        return (
            self.deviatoric_energy(C, J)
            + solid_pressure * (J - 1.0)
            - solid_pressure**2 / (2.0 * self.volumetric_modulus)
        )

"""Closed-form solutions used to verify the solver (see shared/REFERENCE.md).

All for an incompressible neo-Hookean solid of shear modulus ``mu`` (MPa); lengths in mm,
pressures in MPa.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar


def _f(stretch):
    r"""f(l) = 2/l + 1/(2 l^4), whose difference between the surfaces gives P/mu."""
    return 2.0 / stretch + 0.5 / stretch**4


def thick_sphere_stretches(inner_stretch, inner_radius: float, outer_radius: float):
    """Outer stretch l_b from the inner stretch l_a by incompressibility.

    b^3 - a^3 = B^3 - A^3 with a = l_a A, b = l_b B.
    """
    a = np.asarray(inner_stretch, dtype=float) * inner_radius
    b = np.cbrt(outer_radius**3 - inner_radius**3 + a**3)
    return b / outer_radius


def thick_sphere_pressure_from_stretch(
    inner_stretch, inner_radius: float, outer_radius: float, mu: float
):
    """Inflation pressure P (MPa) of a thick neo-Hookean sphere at inner stretch l_a = a/A.

    P/mu = f(l_b) - f(l_a), f(l) = 2/l + 1/(2 l^4).
    """
    la = np.asarray(inner_stretch, dtype=float)
    lb = thick_sphere_stretches(la, inner_radius, outer_radius)
    return mu * (_f(lb) - _f(la))


def thick_sphere_pressure(cavity_volume, inner_radius: float, outer_radius: float, mu: float):
    """Pressure P (MPa) at the (full-sphere) cavity volume V = 4/3 pi a^3 (mm^3)."""
    a = np.cbrt(3.0 * np.asarray(cavity_volume, dtype=float) / (4.0 * math.pi))
    return thick_sphere_pressure_from_stretch(a / inner_radius, inner_radius, outer_radius, mu)


def thick_sphere_pressure_maximum(inner_radius: float, outer_radius: float, mu: float):
    """The pressure maximum of the inflation curve.

    Returns:
        ``(inner_stretch, cavity_volume, pressure)`` at the maximum.
    """
    res = minimize_scalar(
        lambda la: -thick_sphere_pressure_from_stretch(la, inner_radius, outer_radius, mu),
        bounds=(1.0 + 1e-9, 10.0),
        method="bounded",
        options={"xatol": 1e-12},
    )
    la = float(res.x)
    volume = 4.0 / 3.0 * math.pi * (la * inner_radius) ** 3
    return la, volume, float(-res.fun)


def thick_sphere_strain_energy(inner_stretch, inner_radius: float, outer_radius: float, mu: float):
    """Stored energy (mJ) of the full thick sphere at inner stretch l_a, by radial quadrature.

    W = mu/2 (2 l^2 + l^-4 - 3) with the hoop stretch l(R) = r/R, integrated over the shell.
    """
    la = np.atleast_1d(np.asarray(inner_stretch, dtype=float))
    radii, weights = np.polynomial.legendre.leggauss(40)
    rr = 0.5 * (outer_radius - inner_radius) * radii + 0.5 * (outer_radius + inner_radius)
    ww = 0.5 * (outer_radius - inner_radius) * weights
    out = []
    for value in la:
        a3 = (value * inner_radius) ** 3
        hoop = np.cbrt(rr**3 - inner_radius**3 + a3) / rr
        density = 0.5 * mu * (2 * hoop**2 + hoop**-4 - 3)
        out.append(float(np.sum(ww * 4 * math.pi * rr**2 * density)))
    return np.array(out) if np.ndim(inner_stretch) else out[0]


def membrane_balloon_pressure(stretch, thickness: float, radius: float, mu: float):
    """Thin membrane balloon: P = 2 mu (H0/R0) (1/l - 1/l^7); maximum at l = 7^(1/6)."""
    lam = np.asarray(stretch, dtype=float)
    return 2.0 * mu * (thickness / radius) * (1.0 / lam - 1.0 / lam**7)


def spherical_shell_buckling_pressure(
    young: float, poisson: float, thickness: float, radius: float
):
    """Classical buckling pressure of a complete elastic sphere, 2E/sqrt(3(1-nu^2)) (t/R)^2."""
    return 2.0 * young / math.sqrt(3.0 * (1.0 - poisson**2)) * (thickness / radius) ** 2

r"""The air cavity: its volume as a function of the displacement, and the devices that load it.

Volume (Nanson's formula on the wetted surface, current configuration x = X + u):

    V_model(u) = -(1/3) \int_{\Gamma_w} x . J F^{-T} N dA + V_walls,

with N the solid's outward unit normal on the wetted surface (it points into the air) and
V_walls = (1/3) \int_{walls} X . n dA the constant contribution of rigid, unmeshed walls (n out of
the air region). Symmetry planes through the origin contribute nothing (x . n = 0 there). A model
that is 1/k of the device (octant: k = 8, half: k = 2) sees V_total = k V_model.

Devices (the cavity's equation, one scalar residual g(V_total, p) with p the gauge pressure):

- volume control:   g = -(V_total - V_target) / k     (p is the Lagrange multiplier)
- pressure control: g = p - p_target
- gas control:      g = p + p_atm - m / (V_total + V_dead), an isothermal ideal gas of amount
  m = n R T (mJ) in the cavity plus a dead volume (syringe, tubing), as Abaqus' pneumatic cavity.

The bordered Jacobian row is [dg/dV k V'^T, dg/dp]; volume control keeps the system symmetric.
"""

from __future__ import annotations

from dataclasses import dataclass

import ufl

P_ATM = 0.101325
"""Atmospheric pressure (MPa)."""


def cavity_volume_form(u, wetted_measure):
    """UFL functional of the (model part of the) cavity volume without the wall constant."""
    domain = wetted_measure.ufl_domain()
    X = ufl.SpatialCoordinate(domain)
    N = ufl.FacetNormal(domain)
    F = ufl.Identity(len(X)) + ufl.grad(u)
    J = ufl.det(F)
    # V = -(1/3) \int x . J F^{-T} N dA
    return -(1.0 / 3.0) * ufl.dot(X + u, J * ufl.inv(F).T * N) * wetted_measure


@dataclass
class VolumeControl:
    """Prescribed total cavity volume (mm^3); the pressure is the Lagrange multiplier."""

    target: float
    name: str = "volume"

    def residual(self, volume: float, pressure: float, factor: float) -> float:
        return -(volume - self.target) / factor

    def partials(self, volume: float, pressure: float, factor: float) -> tuple[float, float]:
        return -1.0 / factor, 0.0

    def value_at(self, volume: float, pressure: float) -> float:
        """The control parameter this device would read at a state."""
        return volume


@dataclass
class PressureControl:
    """Prescribed gauge pressure (MPa)."""

    target: float
    name: str = "pressure"

    def residual(self, volume: float, pressure: float, factor: float) -> float:
        return pressure - self.target

    def partials(self, volume: float, pressure: float, factor: float) -> tuple[float, float]:
        return 0.0, 1.0

    def value_at(self, volume: float, pressure: float) -> float:
        return pressure


@dataclass
class GasControl:
    """Prescribed amount of isothermal ideal gas m = n R T (mJ) in cavity + dead volume.

    Attributes:
        target: m = p_abs (V_total + V_dead) (MPa mm^3 = mJ).
        dead_volume: Rigid volume connected to the cavity (mm^3).
        p_atm: Atmospheric pressure (MPa); p is gauge, p_abs = p + p_atm.
    """

    target: float
    dead_volume: float
    p_atm: float = P_ATM
    name: str = "gas"

    def residual(self, volume: float, pressure: float, factor: float) -> float:
        return pressure + self.p_atm - self.target / (volume + self.dead_volume)

    def partials(self, volume: float, pressure: float, factor: float) -> tuple[float, float]:
        return self.target / (volume + self.dead_volume) ** 2, 1.0

    def value_at(self, volume: float, pressure: float) -> float:
        return (pressure + self.p_atm) * (volume + self.dead_volume)

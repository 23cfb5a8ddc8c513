"""The default p-V law of the eccentric dome actuator: a documented analytic model.

Units: mm, MPa, s (volumes mm^3, gauge pressures MPa, 1 mbar = 1e-4 MPa, energies mJ = MPa mm^3).

Until the FE scene's traced path (``results.nc``) is available, the network uses this law,
tabulated in ``studies/laws/dome_analytic.csv`` (regenerate with
``.venv/bin/python -m workbench.network.dome_law studies/laws/dome_analytic.csv``).

Model (all numbers from the paper's Table 1 unless marked *assumed*):

* Geometry: base radius a = D/2 = 5, dome height h = 3, support chamber depth 3.5 mm. The dome
  bulges into the chamber, so the rest cavity volume at zero pressure is the chamber cylinder
  minus the spherical-cap volume V_cap = pi h (3 a^2 + h^2) / 6 = 131.9 mm^3:
  V_r0 = pi a^2 3.5 - V_cap = 143.0 mm^3.
* Eversion (*assumed*): the everted dome is the mirror image of the rest dome, so at zero
  pressure the cavity grows by ``eversion_factor`` * V_cap = 2 V_cap = 263.9 mm^3
  (V_e0 = 406.8 mm^3). The eccentric tip and the flat tip disc are ignored.
* Branch compliance (*assumed*, membrane estimate): a spherical shell of radius
  R = (a^2 + h^2) / (2 h) = 5.67 mm under pressure moves normally by w = p R^2 (1 - nu)/(2 E t);
  with E = 3 mu = 2.04 MPa (mu = 0.68 MPa, nu = 0.5) and t = 0.2 mm, spread over the cap area
  pi (a^2 + h^2), C = 2.10e3 mm^3/MPa (an upper bound: the clamped edge does not move).
* Rest branch, fold normal form: V_r(p) = V_r0 + 2 C p_st (1 - sqrt(1 - p / p_st)) for p <= p_st
  (compliance C at p = 0, a square-root fold at the snap-through pressure p_st = 41 mbar, as in
  the paper's FE). For p < 0 the dome is sucked into its chamber until its tip touches the floor
  0.5 mm below: the volume loss saturates smoothly, V = V_r0 - dV_f tanh(-u / dV_f), u the fold
  form's (negative) change, dV_f = 0.5 pi a^2 / 3 = 13.1 mm^3 (*assumed* cone-like
  displacement profile).
* Everted branch: V_e(p) = V_e0 + 2 C sqrt(p_st (p - p_sb)) + C (p - p_sb) for p >= p_sb, a
  square-root fold of the same strength at the snap-back pressure p_sb = 0 mbar and the same
  membrane compliance at larger pressure. Membrane ballooning of the everted dome at several
  hundred mbar is NOT modelled (the law is linear there).
* Tabulated on [-0.1, 0.1] MPa, points clustered at the folds; linear extrapolation outside.

Check: the pressure-control loop area of this law is 1.12 mJ (MPa mm^3); the paper's FE loop
(W_in - W_out) is 1.171 mJ, which supports the eversion-volume assumption to about 4 %.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from workbench.network.law import PVLaw, write_law_csv


@dataclass(frozen=True)
class DomeLawParameters:
    """Parameters of the analytic dome law (mm, MPa)."""

    base_radius: float = 5.0
    height: float = 3.0
    chamber_depth: float = 3.5
    thickness: float = 0.2
    shear_modulus: float = 0.68
    poisson: float = 0.5
    snap_through: float = 41.0e-4
    snap_back: float = 0.0
    eversion_factor: float = 2.0
    floor_clearance: float = 0.5
    p_min: float = -0.1
    p_max: float = 0.1
    points: int = 240

    def derived(self) -> dict[str, float]:
        """Cap volume, rest/everted volumes, compliance and floor volume (mm^3, mm^3/MPa)."""
        a, h = self.base_radius, self.height
        v_cap = math.pi * h * (3 * a**2 + h**2) / 6
        v_chamber = math.pi * a**2 * self.chamber_depth
        radius = (a**2 + h**2) / (2 * h)
        young = 2 * self.shear_modulus * (1 + self.poisson)
        compliance = (
            math.pi * (a**2 + h**2) * radius**2 * (1 - self.poisson) / (2 * young * self.thickness)
        )
        return {
            "cap_volume": v_cap,
            "chamber_volume": v_chamber,
            "rest_volume_at_zero": v_chamber - v_cap,
            "everted_volume_at_snap_back": v_chamber - v_cap + self.eversion_factor * v_cap,
            "sphere_radius": radius,
            "compliance": compliance,
            "floor_volume": self.floor_clearance * math.pi * a**2 / 3,
        }


def rest_volume(p, prm: DomeLawParameters):
    """Rest-branch cavity volume (mm^3) at gauge pressure ``p`` <= snap-through (MPa)."""
    d = prm.derived()
    pst, c = prm.snap_through, d["compliance"]
    u = 2 * c * pst * (1 - np.sqrt(np.maximum(1 - np.asarray(p, dtype=float) / pst, 0.0)))
    floor = d["floor_volume"]
    return d["rest_volume_at_zero"] + np.where(u >= 0, u, -floor * np.tanh(-u / floor))


def everted_volume(p, prm: DomeLawParameters):
    """Everted-branch cavity volume (mm^3) at gauge pressure ``p`` >= snap-back (MPa)."""
    d = prm.derived()
    c = d["compliance"]
    x = np.maximum(np.asarray(p, dtype=float) - prm.snap_back, 0.0)
    return d["everted_volume_at_snap_back"] + 2 * c * np.sqrt(prm.snap_through * x) + c * x


def dome_analytic_law(prm: DomeLawParameters | None = None) -> PVLaw:
    """The two-branch analytic law, tabulated with points clustered at the folds."""
    prm = prm or DomeLawParameters()
    s = np.linspace(0.0, 1.0, prm.points)
    p_rest = prm.snap_through - (prm.snap_through - prm.p_min) * (1 - s) ** 2
    p_ev = prm.snap_back + (prm.p_max - prm.snap_back) * s**2
    return PVLaw(
        [
            ("rest", p_rest, rest_volume(p_rest, prm)),
            ("everted", p_ev, everted_volume(p_ev, prm)),
        ],
        source="dome_analytic",
    )


def loop_area(law: PVLaw) -> float:
    """Area (mJ) of the pressure-control loop of a two-branch law, by the shoelace formula."""
    v, p = law.main_loop(20001)
    return 0.5 * abs(float(np.dot(v, np.roll(p, -1)) - np.dot(p, np.roll(v, -1))))


def write_default(path: str | Path) -> PVLaw:
    """Write the default analytic law CSV with its parameters in the header comment."""
    prm = DomeLawParameters()
    law = dome_analytic_law(prm)
    d = prm.derived()
    lines = [
        "Analytic p-V law of the eccentric snapping dome (workbench.network.dome_law).",
        "Units: pressure = gauge chamber pressure in MPa (1 mbar = 1e-4 MPa);",
        "volume = cavity volume of ONE actuator in mm^3.",
        "Columns: branch (rest | everted, rows contiguous, pressure increasing), pressure, volume.",
        "Jump points: rest ends at the snap-through pressure, everted starts at the snap-back one.",
        "Parameters: " + ", ".join(f"{k}={v:g}" for k, v in asdict(prm).items()),
        "Derived: " + ", ".join(f"{k}={v:.4g}" for k, v in d.items()),
        f"Pressure-control loop area: {loop_area(law):.4f} mJ (paper FE: 1.171 mJ).",
        "See docs/network.md for the model and its assumptions.",
    ]
    write_law_csv(law, path, "\n".join(lines))
    return law


if __name__ == "__main__":  # pragma: no cover
    target = sys.argv[1] if len(sys.argv) > 1 else "studies/laws/dome_analytic.csv"
    written = write_default(target)
    print(f"wrote {target}: loop area {loop_area(written):.4f} mJ")

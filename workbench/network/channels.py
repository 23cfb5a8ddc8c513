"""Laminar channel resistances and the isothermal compressible flow law.

Units: mm, MPa, s, tonnes. Hydraulic resistance R_hyd in MPa s / mm^3 (pressure drop per
volume flow), viscosity in MPa s (air: 1.81e-5 Pa s = 1.81e-11 MPa s), mass flow in t/s.

* Circular tube (Hagen-Poiseuille): R = 128 mu L / (pi D^4).
* Rectangular duct w x h (h <= w), the standard Fourier series solution
  R = 12 mu L / (w h^3) / [1 - (192 h / (pi^5 w)) sum_{n odd} tanh(n pi w / (2 h)) / n^5]
  (e.g. Bruus, *Theoretical Microfluidics*, eq. 4.38; square duct: R = 28.45 mu L / h^4).
  The well-known approximation 12 mu L / (w h^3 (1 - 0.630 h / w)) is within 0.2 % of it for
  h <= w/2 (14 % too high for the square) and is available for comparison.
* Isothermal compressible laminar flow (long channel, ideal gas at temperature T):
  m_dot = (p1^2 - p2^2) / (2 R_air T R_hyd) with absolute pressures. Written in "pV units"
  F = m_dot R_air T (MPa mm^3/s): F = (p1^2 - p2^2) / (2 R_hyd).
* Optional quadratic loss (entrance/exit, K dimensionless; off by default):
  (p1^2 - p2^2) / 2 = R_hyd F + K F |F| / (2 R_air T A^2), solved for F in closed form.
"""

from __future__ import annotations

import math

from workbench.config import SettingsError


def circular_resistance(diameter: float, length: float, viscosity: float) -> float:
    """Hagen-Poiseuille resistance (MPa s/mm^3) of a circular tube (mm, mm, MPa s)."""
    return 128.0 * viscosity * length / (math.pi * diameter**4)


def rectangular_resistance(
    width: float, height: float, length: float, viscosity: float, terms: int = 200
) -> float:
    """Laminar resistance (MPa s/mm^3) of a w x h rectangular duct by the Fourier series."""
    w, h = max(width, height), min(width, height)
    s = sum(math.tanh(n * math.pi * w / (2 * h)) / n**5 for n in range(1, 2 * terms, 2))
    return 12.0 * viscosity * length / (w * h**3 * (1.0 - 192.0 * h / (math.pi**5 * w) * s))


def rectangular_resistance_approx(width: float, height: float, length: float, viscosity: float):
    """The approximation 12 mu L / (w h^3 (1 - 0.630 h/w)) (h <= w) of the series above."""
    w, h = max(width, height), min(width, height)
    return 12.0 * viscosity * length / (w * h**3 * (1.0 - 0.630 * h / w))


def channel_geometry(spec: dict, viscosity: float, name: str) -> dict:
    """Resistance, flow area and hydraulic diameter of a channel spec (validated).

    ``spec`` holds ``shape`` = "circular" (``diameter``) or "rectangular" (``width``,
    ``height``), and ``length``; or an explicit ``resistance`` (MPa s/mm^3) with an optional
    ``diameter`` for the Reynolds number.
    """
    from workbench.config import check_choice, check_range

    if "resistance" in spec:
        r = check_range(f"{name}.resistance", spec["resistance"], 0.0, low_open=True)
        d = spec.get("diameter")
        d = check_range(f"{name}.diameter", d, 0.0, low_open=True) if d is not None else None
        area = math.pi * d**2 / 4 if d else None
        return {"resistance": r, "area": area, "hydraulic_diameter": d, "shape": "given"}
    shape = check_choice(
        f"{name}.shape", spec.get("shape", "circular"), ["circular", "rectangular"]
    )
    if "length" not in spec:
        raise SettingsError(f"{name}: missing 'length' (mm) or an explicit 'resistance'")
    length = check_range(f"{name}.length", spec["length"], 0.0, low_open=True)
    if shape == "circular":
        if "diameter" not in spec:
            raise SettingsError(f"{name}: a circular channel needs 'diameter' (mm)")
        d = check_range(f"{name}.diameter", spec["diameter"], 0.0, low_open=True)
        return {
            "resistance": circular_resistance(d, length, viscosity),
            "area": math.pi * d**2 / 4,
            "hydraulic_diameter": d,
            "shape": shape,
        }
    for key in ("width", "height"):
        if key not in spec:
            raise SettingsError(f"{name}: a rectangular channel needs 'width' and 'height' (mm)")
    w = check_range(f"{name}.width", spec["width"], 0.0, low_open=True)
    h = check_range(f"{name}.height", spec["height"], 0.0, low_open=True)
    return {
        "resistance": rectangular_resistance(w, h, length, viscosity),
        "area": w * h,
        "hydraulic_diameter": 2 * w * h / (w + h),
        "shape": shape,
    }


def pv_flow(p1_abs: float, p2_abs: float, resistance: float, quad: float = 0.0) -> float:
    """Flow F = m_dot R_air T (MPa mm^3/s) from 1 to 2, isothermal compressible laminar law.

    Args:
        p1_abs: Absolute upstream pressure (MPa).
        p2_abs: Absolute downstream pressure (MPa).
        resistance: Incompressible hydraulic resistance R_hyd (MPa s/mm^3).
        quad: Quadratic-loss factor K / (2 R_air T A^2) (s^2/mm^6); 0 = purely laminar.
    """
    d = p1_abs * p1_abs - p2_abs * p2_abs
    if quad == 0.0:
        return d / (2.0 * resistance)
    a = abs(d)
    f = a / (resistance + math.sqrt(resistance * resistance + 2.0 * quad * a))
    return f if d >= 0 else -f

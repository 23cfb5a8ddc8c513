r"""Hysteresis of a conservative structure, from its traced equilibrium path and a loading device.

A hyperelastic path p(V) has no hysteresis by itself. The loop comes from the jumps the device
forces where the path loses stability for it. Each device has a control variable c(V, p) that it
increases monotonically on loading and decreases on unloading:

- pressure control: c = p (jumps at constant p, from a pressure maximum/minimum);
- volume control:   c = V (jumps at constant V, from a volume limit point);
- gas control:      c = m = (p + p_atm)(V + V_dead) (jumps at constant gas amount).

Loading walks the path forward while c rises; at a local maximum of c the state jumps to the first
later point of the path with the same c (linear interpolation in the segment) and goes on.
Unloading walks backward from the end while c falls. The work W = \int p dV is summed along the
device's path: along the equilibrium path by the trapezoidal rule, across a jump along the device's
own law (pressure: p dV at constant p; volume: 0; gas: the isothermal expansion
m ln((V2 + V_d)/(V1 + V_d)) - p_atm (V2 - V1)). H = (W_in - W_out) / W_in, the paper's ratio.

A jump releases E = W_jump - (U_to - U_from) (mJ), the device's work across it less the change of
the stored energy, which along an equilibrium path is dU = p dV: E = W_jump - \int p dV along the
path from the jump's start to its landing (through the unstable part). E is the loop's share of
the jump (the lobe between the path and the jump) and what the snap turns into motion. The
snap-through and snap-back pressures are those of each phase's main jump: the one that releases
the most energy (the dome's inversion, not a bump of a few um that changes p a lot).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from workbench.cavity import P_ATM
from workbench.config import check_choice


@dataclass
class Jump:
    """A snap the device cannot follow quasi-statically."""

    phase: str  # "loading" or "unloading"
    control: float
    from_volume: float
    from_pressure: float
    to_volume: float | None
    to_pressure: float | None
    path_position: float  # index along the traced path where the jump starts
    landing_position: float | None = None  # fractional index of the landing point
    energy_released: float | None = None  # mJ (module docstring); None if it did not land

    @property
    def volume_change(self) -> float:
        return 0.0 if self.to_volume is None else self.to_volume - self.from_volume


@dataclass
class DeviceCycle:
    """Loading and unloading under one device, its jumps, thresholds and work."""

    device: str
    loading_volume: np.ndarray
    loading_pressure: np.ndarray
    unloading_volume: np.ndarray
    unloading_pressure: np.ndarray
    loading_positions: np.ndarray = field(default_factory=lambda: np.zeros(0))
    unloading_positions: np.ndarray = field(default_factory=lambda: np.zeros(0))
    jumps: list[Jump] = field(default_factory=list)
    work_in: float = 0.0
    work_out: float = 0.0
    complete: bool = True
    message: str = ""
    # The trapezoidal rule on p dV between the states (the device method's check of work_in
    # and work_out, which it takes from the stored energies; None where not computed).
    work_in_trapezoid: float | None = None
    work_out_trapezoid: float | None = None
    # Unloading states taken from the loading's trace of the same branch (device method).
    retraced_states: int = 0

    @property
    def hysteresis_ratio(self) -> float:
        return (self.work_in - self.work_out) / self.work_in if self.work_in > 0 else 0.0

    def main_jump(self, phase: str) -> Jump | None:
        """The jump of a phase that releases the most energy (the snap, not a bump).

        Where no jump of the phase landed, its first one (the snap the cycle stopped at).
        """
        jumps = [j for j in self.jumps if j.phase == phase]
        landed = [j for j in jumps if j.energy_released is not None]
        if landed:
            return max(landed, key=lambda j: j.energy_released)
        return jumps[0] if jumps else None

    @property
    def snap_through_pressure(self) -> float | None:
        j = self.main_jump("loading")
        return None if j is None else j.from_pressure

    @property
    def snap_back_pressure(self) -> float | None:
        j = self.main_jump("unloading")
        return None if j is None else j.from_pressure

    def summary(self) -> dict:
        return {
            "device": self.device,
            "snap_through_pressure": self.snap_through_pressure,
            "snap_back_pressure": self.snap_back_pressure,
            "work_in": self.work_in,
            "work_out": self.work_out,
            "hysteresis_ratio": self.hysteresis_ratio,
            "complete": self.complete,
            "jumps": [asdict(j) for j in self.jumps],
        }


def control_variable(device: str, volume, pressure, dead_volume: float = 0.0, p_atm=P_ATM):
    """The device's control variable c(V, p) (mm^3, MPa or mJ)."""
    volume, pressure = np.asarray(volume, float), np.asarray(pressure, float)
    if device == "pressure":
        return pressure.copy()
    if device == "volume":
        return volume.copy()
    return (pressure + p_atm) * (volume + dead_volume)


def jump_work(device, v1, p1, v2, p2, m, dead_volume, p_atm) -> float:
    """The device's work (integral of p dV) across a jump from (v1, p1) to (v2, p2) (mJ)."""
    if device == "pressure":
        return p1 * (v2 - v1)
    if device == "volume":
        return 0.0
    return m * np.log((v2 + dead_volume) / (v1 + dead_volume)) - p_atm * (v2 - v1)


def _walk(volume, pressure, c, device, dead_volume, p_atm, phase):
    """Walk forward along arrays (already reversed for unloading) while c rises."""
    vs, ps, pos = [volume[0]], [pressure[0]], [0.0]
    # U_i - U_0 along the path (dU = p dV, trapezoidal), for the energy each jump releases
    dU = 0.5 * (pressure[1:] + pressure[:-1]) * np.diff(volume)
    stored = np.concatenate(([0.0], np.cumsum(dU)))
    jumps: list[Jump] = []
    work = 0.0
    i, n = 0, len(c)
    complete = True
    while i < n - 1:
        if c[i + 1] > c[i]:
            work += 0.5 * (pressure[i] + pressure[i + 1]) * (volume[i + 1] - volume[i])
            vs.append(volume[i + 1])
            ps.append(pressure[i + 1])
            pos.append(i + 1.0)
            i += 1
            continue
        c_star = c[i]
        later = np.nonzero((c[i + 1 : -1] < c_star) & (c[i + 2 :] >= c_star))[0]
        if len(later) == 0:
            jumps.append(Jump(phase, float(c_star), volume[i], pressure[i], None, None, i))
            complete = False
            break
        j = i + 1 + int(later[0])  # segment (j, j + 1) crosses c_star upwards
        t = (c_star - c[j]) / (c[j + 1] - c[j])
        v_to = volume[j] + t * (volume[j + 1] - volume[j])
        p_to = pressure[j] + t * (pressure[j + 1] - pressure[j])
        # U at the landing: along the path to it (the path's own pressure there: p_to is
        # replaced by the jump's for pressure control below)
        u_to = stored[j] + 0.5 * (pressure[j] + p_to) * (v_to - volume[j])
        if device == "pressure":
            p_to = pressure[i]  # a pressure jump keeps p (c_star is -p when unloading)
        m = (pressure[i] + p_atm) * (volume[i] + dead_volume)  # gas: c_star is -m unloading
        across = jump_work(device, volume[i], pressure[i], v_to, p_to, m, dead_volume, p_atm)
        jumps.append(
            Jump(
                phase,
                float(c_star),
                volume[i],
                pressure[i],
                float(v_to),
                float(p_to),
                i,
                j + t,
                float(across - (u_to - stored[i])),
            )
        )
        work += across
        vs.append(v_to)
        ps.append(p_to)
        pos.append(j + t)
        # Continue along the path from the landing point.
        work += 0.5 * (p_to + pressure[j + 1]) * (volume[j + 1] - v_to)
        vs.append(volume[j + 1])
        ps.append(pressure[j + 1])
        pos.append(j + 1.0)
        i = j + 1
    return np.array(vs), np.array(ps), np.array(pos), jumps, work, complete


def device_cycle(
    volume,
    pressure,
    device: str,
    dead_volume: float = 0.0,
    p_atm: float = P_ATM,
) -> DeviceCycle:
    """Load along the traced path (V_i, p_i) to its end, then unload back, under a device.

    Args:
        volume: Cavity volume along the path (mm^3), from rest to the end state.
        pressure: Gauge pressure along the path (MPa).
        device: ``"pressure"``, ``"volume"`` or ``"gas"``.
        dead_volume: Gas control: rigid volume connected to the cavity (mm^3).
        p_atm: Gas control: atmospheric pressure (MPa).
    """
    check_choice("device", device, ("pressure", "volume", "gas"))
    volume, pressure = np.asarray(volume, float), np.asarray(pressure, float)
    c = control_variable(device, volume, pressure, dead_volume, p_atm)
    lv, lp, lpos, jumps_in, w_in, ok_in = _walk(
        volume, pressure, c, device, dead_volume, p_atm, "loading"
    )
    rv, rp, rpos, jumps_out, w_back, ok_out = _walk(
        volume[::-1], pressure[::-1], -c[::-1], device, dead_volume, p_atm, "unloading"
    )
    n = len(c) - 1
    for j in jumps_out:  # positions and controls in the forward path's terms
        j.path_position = n - j.path_position
        j.landing_position = None if j.landing_position is None else n - j.landing_position
        j.control = -j.control
    return DeviceCycle(
        device=device,
        loading_volume=lv,
        loading_pressure=lp,
        unloading_volume=rv,
        unloading_pressure=rp,
        loading_positions=lpos,
        unloading_positions=n - rpos,
        jumps=jumps_in + jumps_out,
        work_in=float(w_in),
        work_out=float(-w_back),
        complete=ok_in and ok_out,
    )


def along_path(values, positions) -> np.ndarray:
    """Values of a per-point quantity at fractional path positions (linear interpolation)."""
    values = np.asarray(values, float)
    return np.interp(positions, np.arange(len(values)), values)


def loop_area(x, y) -> float:
    """Signed area enclosed by the closed polygon (x_i, y_i) (shoelace; counter-clockwise > 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))

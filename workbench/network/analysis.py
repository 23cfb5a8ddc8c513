"""Gait statistics of network runs and the front group's cut-off frequency.

Units: s, Hz, degrees, MPa (gauge; 1 mbar = 1e-4 MPa), mm^3, mJ (= MPa mm^3), t/s.

Per run (one frequency), over the analysed cycles (after ``drive.settle_cycles``), with the
cycles counted from the drive's period starts:

* ``snap_fraction``: the fraction of cycles in which the group completes a snap-through (every
  node of the group reaches the everted branch), ``snap_back_fraction`` likewise;
* ``delay_s``: time from the hind group's snap-through onset (its first member's pressure reaches
  the threshold) to the front group's next onset (first member), averaged over the analysed
  cycles in which both happen;
  ``delay_complete_s``: between the completions; ``snap_back_delay_s``: between snap-back onsets;
* ``phase_lag_deg`` = 360 f delay; ``pressure_phase_lag_deg``: phase of the front pressure's
  fundamental behind the hind pressure's (Fourier coefficient over the analysed cycles);
* peak pressures, largest branch position reached (0 rest ... 1 everted for two branches) and
  the stroke (largest minus smallest branch position within a cycle, averaged over cycles: 1 =
  full snap-through and snap-back, ~0 = the group hardly moves),
  the hysteresis work per cycle of one actuator (integral of p dV, mJ), largest Reynolds number
  per edge, the mass-balance defect.

The cut-off search (:func:`find_cutoff`) brackets and bisects (geometrically) the lowest
frequency above which the front group completes its snap in fewer than ``cutoff_fraction`` of
the cycles.
"""

from __future__ import annotations

import math

import numpy as np

from workbench.network.settings import Network
from workbench.network.simulate import RunResult, simulate


def _nan_stats(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std())


def run_statistics(net: Network, res: RunResult) -> dict:
    """Statistics of one run (see the module docstring); JSON-friendly (None for 'never')."""
    f = res.frequency
    period = 1.0 / f
    c0, c1 = net.drive.settle_cycles, net.drive.cycles
    t0, t1 = c0 * period, c1 * period
    n_cyc = c1 - c0
    groups = {"hind": net.outputs.hind, "front": net.outputs.front}
    ev = [e for e in res.events if t0 - 1e-12 * period <= e.time < t1 - 1e-12 * period]

    def times(kind: str, nodes: list[str]) -> list[float]:
        return sorted(e.time for e in ev if e.kind == kind and e.node in nodes)

    out: dict = {"frequency_hz": f, "analysed_cycles": n_cyc, "groups": {}}
    for g, members in groups.items():
        if not members:
            continue
        complete_cycles = 0
        back_cycles = 0
        for c in range(c0, c1):
            a, b = c * period, (c + 1) * period
            done = all(
                any(
                    e.node == m and e.kind == "snap-through complete" and a <= e.time < b
                    for e in ev
                )
                for m in members
            )
            back = all(
                any(e.node == m and e.kind == "snap-back complete" and a <= e.time < b for e in ev)
                for m in members
            )
            complete_cycles += done
            back_cycles += back
        idx = [res.node_names.index(m) for m in members]
        sel = (res.time >= t0) & (res.time <= t1)
        p = res.pressure[np.ix_(idx, sel)]
        pos = res.branch_position[np.ix_(idx, sel)]
        work = [float((res.work[i, sel][-1] - res.work[i, sel][0]) / n_cyc) for i in idx]
        cyc_max, cyc_stroke = [], []
        for c in range(c0, c1):
            s = (res.time >= c * period) & (res.time < (c + 1) * period)
            group_pos = res.branch_position[np.ix_(idx, s)].min(axis=0)
            cyc_max.append(float(group_pos.max()))
            cyc_stroke.append(float(group_pos.max() - group_pos.min()))
        out["groups"][g] = {
            "nodes": members,
            "snap_fraction": complete_cycles / n_cyc,
            "snap_back_fraction": back_cycles / n_cyc,
            "peak_pressure_MPa": float(p.max()),
            "min_pressure_MPa": float(p.min()),
            "max_branch_position": float(pos.max()),
            "mean_cycle_max_branch_position": float(np.mean(cyc_max)),
            "mean_cycle_stroke": float(np.mean(cyc_stroke)),
            "hysteresis_work_per_cycle_mJ": work,
            "snap_through_onsets": len(times("snap-through onset", members)),
        }

    def delays(kind: str) -> list[float]:
        """Per analysed cycle: the hind group's first event of ``kind`` to the front's next."""
        if not groups["hind"] or not groups["front"]:
            return []
        name = _kind(kind)
        hind_all = [e.time for e in res.events if e.node in groups["hind"] and e.kind == name]
        front_all = sorted(
            e.time for e in res.events if e.node in groups["front"] and e.kind == name
        )
        out_d = []
        for c in range(c0, c1):
            in_cycle = [t for t in hind_all if c * period <= t < (c + 1) * period]
            if not in_cycle:
                continue
            th = min(in_cycle)
            nxt = min((t for t in hind_all if t >= (c + 1) * period), default=th + period)
            later = [tf for tf in front_all if th <= tf < nxt]
            if later:
                out_d.append(later[0] - th)
        return out_d

    d_on, d_on_sd = _nan_stats(delays("onset"))
    d_co, _ = _nan_stats(delays("complete"))
    d_bk, _ = _nan_stats(delays("back"))
    out["delay_s"] = d_on
    out["delay_std_s"] = d_on_sd
    out["delay_complete_s"] = d_co
    out["snap_back_delay_s"] = d_bk
    out["phase_lag_deg"] = None if d_on is None else 360.0 * f * d_on
    out["pressure_phase_lag_deg"] = pressure_phase_lag(net, res)
    sel = (res.time >= t0) & (res.time <= t1)
    out["supply_peak_MPa"] = [float(res.supply[sel].min()), float(res.supply[sel].max())]
    out["max_reynolds"] = reynolds(net, res)
    q = res.stored.sum(axis=0)
    defect = (q - q[0]) - (res.inflow - res.outflow)
    scale = max(float(np.abs(res.inflow).max()), float(q.max()), 1e-300)
    out["mass_balance_relative_defect"] = float(np.abs(defect).max() / scale)
    out["min_absolute_pressure_MPa"] = float(res.pressure.min() + net.gas.p_atm)
    out["wall_s"] = res.stats.get("wall_s")
    out["steps"] = res.stats.get("steps")
    return out


def _kind(key: str) -> str:
    return {
        "onset": "snap-through onset",
        "complete": "snap-through complete",
        "back": "snap-back onset",
    }[key]


def pressure_phase_lag(net: Network, res: RunResult) -> float | None:
    """Phase (deg) of the front group's fundamental pressure component behind the hind's."""
    hind, front = net.outputs.hind, net.outputs.front
    if not hind or not front:
        return None
    f = res.frequency
    t0 = net.drive.settle_cycles / f
    sel = res.time >= t0 - 1e-12 / f
    t = res.time[sel][:-1]  # integer number of cycles, uniform samples, end point dropped
    w = np.exp(-2j * np.pi * f * t)
    ih = res.node_names.index(hind[0])
    jf = res.node_names.index(front[0])
    ch = np.sum(res.pressure[ih, sel][:-1] * w)
    cf = np.sum(res.pressure[jf, sel][:-1] * w)
    if abs(ch) == 0 or abs(cf) == 0:
        return None
    lag = math.degrees(np.angle(ch) - np.angle(cf))
    return float((lag + 180.0) % 360.0 - 180.0)


def reynolds(net: Network, res: RunResult) -> dict[str, float | None]:
    """Largest Reynolds number per edge, Re = |m_dot| D_h / (A mu)."""
    out = {}
    for k, e in enumerate(net.edges):
        if e.area is None or e.hydraulic_diameter is None:
            out[e.name] = None
            continue
        mdot = np.abs(res.mass_flow[k]).max()
        out[e.name] = float(mdot * e.hydraulic_diameter / (e.area * net.gas.viscosity))
    return out


def front_snap_fraction(net: Network, frequency: float, samples_per_cycle: int = 32) -> float:
    """Fraction of analysed cycles in which the front group completes its snap-through."""
    res = simulate(net, frequency, samples_per_cycle=samples_per_cycle)
    return run_statistics(net, res)["groups"]["front"]["snap_fraction"]


def find_cutoff(
    net: Network,
    start: float = 7.5,
    known: dict[float, float] | None = None,
    samples_per_cycle: int = 32,
) -> dict:
    """The frequency above which the front group snaps in < ``cutoff_fraction`` of the cycles.

    Args:
        net: The network (its ``outputs.cutoff_*`` settings are used).
        start: First frequency to try (Hz) if ``known`` does not bracket the cut-off.
        known: Already computed ``{frequency: front snap fraction}`` (e.g. from the sweep).
        samples_per_cycle: Output sampling of the search runs (events are exact anyway).

    Returns:
        ``{"cutoff_hz", "bracket_hz", "evaluations", "fractions", "criterion", "found"}``.
    """
    crit = net.outputs.cutoff_fraction
    fmax = net.outputs.cutoff_max_frequency
    rtol = net.outputs.cutoff_rtol
    fr: dict[float, float] = dict(known or {})
    n_eval = 0

    def frac(f: float) -> float:
        nonlocal n_eval
        if f not in fr:
            fr[f] = front_snap_fraction(net, f, samples_per_cycle)
            n_eval += 1
        return fr[f]

    def bracket() -> tuple[float | None, float | None]:
        ok = [f for f in sorted(fr) if fr[f] >= crit]
        bad = [f for f in sorted(fr) if fr[f] < crit]
        if not bad:
            return (max(ok) if ok else None), None
        hi = min(bad)
        below = [f for f in ok if f < hi]
        return (max(below) if below else None), hi

    if not fr:
        frac(start)
    lo, hi = bracket()
    while hi is None and lo is not None and lo < fmax:
        frac(min(2.0 * lo, fmax))
        lo, hi = bracket()
        if hi is None and lo >= fmax:
            break
    while lo is None and hi is not None and hi > 1e-3:
        frac(hi / 2.0)
        lo, hi = bracket()
    result = {
        "criterion": f"front group completes its snap-through in < {crit:g} of the cycles",
        "found": False,
        "cutoff_hz": None,
        "bracket_hz": [lo, hi],
    }
    if lo is None or hi is None:
        result["evaluations"] = n_eval
        result["fractions"] = {f"{k:.6g}": v for k, v in sorted(fr.items())}
        if hi is None:
            result["note"] = f"the front group still snaps at {fmax:g} Hz (search limit)"
        else:
            result["note"] = f"the front group does not snap even at {hi:g} Hz"
        return result
    while hi / lo - 1.0 > rtol:
        mid = math.sqrt(lo * hi)
        frac(mid)
        lo, hi = bracket()
    result.update(
        found=True,
        cutoff_hz=math.sqrt(lo * hi),
        bracket_hz=[lo, hi],
        evaluations=n_eval,
        fractions={f"{k:.6g}": v for k, v in sorted(fr.items())},
    )
    return result

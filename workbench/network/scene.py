"""The ``robot_network`` scene: frequency sweep, cut-off search, sensitivity, outputs.

Units: mm, MPa (gauge; 1 mbar = 1e-4 MPa), s, Hz, tonnes; volumes mm^3, mass flows t/s,
energies mJ (= MPa mm^3).

``workbench run studies/scenes/robot_network.toml --out DIR`` calls :func:`run_scene`, which

1. simulates the network at every ``drive.frequency`` (split across MPI ranks),
2. searches the front group's cut-off frequency (and, with ``outputs.sensitivity``, again for
   every ``[[outputs.variants]]``: e.g. bridge diameter +-25 %, dead volume x2),
3. on rank 0 writes ``DIR/results.nc`` (traces per frequency, events, the resolved scene as
   JSON in the attributes), ``DIR/summary.json`` (per frequency: delays, phase lags, snap
   fractions, peak pressures; the cut-off statement next to the paper's observation, the
   sensitivity table, timings) and the PNG plots, and prints the summary.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from workbench.network.analysis import find_cutoff, run_statistics
from workbench.network.settings import Network, apply_variant, parse_network
from workbench.network.simulate import RunResult, simulate

PAPER_OBSERVATION = (
    "Paper (Li et al.): at 7.5 Hz the gait turns into jumping, the hind legs dominate and the "
    "front group barely actuates (the network damps it); at 1-4 Hz both groups actuate "
    "(wave-like gait, hind first)."
)
PAPER_SPEEDS_MM_S = {1.0: 5.13, 2.0: 10.94, 3.0: 14.21, 4.0: 16.83, 7.5: 72.78}
SEARCH_METHOD, SEARCH_RTOL = "LSODA", 1.0e-7
"""Integrator of the many cut-off-search runs (same bracket as Radau 1e-8, ~5x faster)."""


class _Serial:
    """Stand-in for an MPI communicator when none is given."""

    rank = 0
    size = 1

    def bcast(self, obj, root=0):
        return obj

    def gather(self, obj, root=0):
        return [obj]

    def barrier(self):
        return None


def _say(comm, msg: str) -> None:
    if comm.rank != 0:
        return
    try:
        from workbench.log import _LOGGER, info

        if _LOGGER.handlers:
            info(comm, msg)
            return
    except Exception:  # pragma: no cover - logging is optional
        pass
    print(msg, flush=True)


def _distribute(comm, items: list, fn) -> list | None:
    """Evaluate ``fn(item)`` for items split round-robin over ranks; full list on rank 0."""
    mine = [(i, fn(it)) for i, it in enumerate(items) if i % comm.size == comm.rank]
    gathered = comm.gather(mine, root=0)
    if comm.rank != 0:
        return None
    flat = dict(pair for part in gathered for pair in part)
    return [flat[i] for i in range(len(items))]


def _search_net(net: Network) -> Network:
    solver = dataclasses.replace(
        net.solver, method=SEARCH_METHOD, rtol=max(net.solver.rtol, SEARCH_RTOL)
    )
    return dataclasses.replace(net, solver=solver)


def run_scene(scene: dict, out: Path, comm=None, progress: bool = True) -> int:
    """Run the robot-network scene (see the module docstring); returns 0."""
    comm = comm if comm is not None else _Serial()
    wall0 = time.perf_counter()
    net = parse_network(scene)  # every rank validates (errors are raised everywhere)
    out = Path(out)
    freqs = net.drive.frequencies
    _say(
        comm,
        f"robot_network: {len(net.nodes)} nodes, {len(net.edges)} edges, "
        f"frequencies {freqs} Hz on {comm.size} rank(s)",
    )
    for e in net.edges:
        _say(
            comm,
            f"  edge {e.name}: {e.a} -> {e.b}, R_hyd = {e.resistance:.4g} MPa s/mm^3, "
            f"K = {e.loss_coefficient:g}",
        )

    from workbench.log import progress as progress_bar

    bar = progress_bar(comm, len(freqs), "network sweep", enabled=progress)

    def one(f: float) -> tuple[RunResult, dict]:
        res = simulate(net, f)
        bar.update(1)
        return res, run_statistics(net, res)

    t_sweep = time.perf_counter()
    sweep = _distribute(comm, freqs, one)
    bar.close()
    t_sweep = time.perf_counter() - t_sweep
    known = comm.bcast(
        {r.frequency: s["groups"]["front"]["snap_fraction"] for r, s in sweep}
        if comm.rank == 0 and net.outputs.front
        else None,
        root=0,
    )

    cutoff_rows: list[dict] = []
    t_cut = time.perf_counter()
    if net.outputs.cutoff and net.outputs.front:
        jobs = [("baseline", scene, known)]
        if net.outputs.sensitivity:
            jobs += [
                (v.get("label", f"variant {i}"), apply_variant(scene, v), None)
                for i, v in enumerate(net.outputs.variants)
            ]

        def search(job):
            label, sc, kn = job
            vnet = _search_net(parse_network(sc))
            t = time.perf_counter()
            res = find_cutoff(vnet, start=max(freqs), known=kn)
            res["label"] = label
            res["wall_s"] = time.perf_counter() - t
            # delay and front snap fraction at the lowest and highest sweep frequency
            checks = {}
            for f in sorted({min(freqs), max(freqs)}):
                st = run_statistics(vnet, simulate(vnet, f, samples_per_cycle=64))
                checks[f"{f:g}"] = {
                    "delay_s": st["delay_s"],
                    "front_snap_fraction": st["groups"]["front"]["snap_fraction"],
                    "front_stroke": st["groups"]["front"]["mean_cycle_stroke"],
                }
            res["at_sweep_ends"] = checks
            return res

        cutoff_rows = _distribute(comm, jobs, search) or []
    t_cut = time.perf_counter() - t_cut

    if comm.rank != 0:
        return 0
    out.mkdir(parents=True, exist_ok=True)
    results = [r for r, _ in sweep]
    stats = [s for _, s in sweep]
    summary = build_summary(net, stats, cutoff_rows)
    for row, res in zip(summary["per_frequency"], results, strict=True):
        row["events_last_cycle"] = last_cycle_events(net, res)
    summary["timings_s"] = {
        "sweep": t_sweep,
        "per_frequency": {f"{s['frequency_hz']:g}": s["wall_s"] for s in stats},
        "cutoff_and_sensitivity": t_cut,
        "ranks": comm.size,
    }
    t_write = time.perf_counter()
    write_results(out / "results.nc", net, results, summary)
    if net.outputs.plots:
        from postprocess.network import plot_all

        summary["plots"] = [p.name for p in plot_all(out, net, results, summary)]
    summary["timings_s"]["write_and_plot"] = time.perf_counter() - t_write
    summary["timings_s"]["total"] = time.perf_counter() - wall0
    (out / "summary.json").write_text(json.dumps(_clean(summary), indent=2) + "\n")
    for res in results:
        _say(comm, f"events of the last cycle at {res.frequency:g} Hz (t in cycles):")
        for e in last_cycle_events(net, res):
            _say(
                comm,
                f"  t = {e['cycle']:.4f}  {e['node']:>6}  {e['kind']:<22} "
                f"{e['from']} -> {e['to']}  p = {1e4 * e['pressure_MPa']:.1f} mbar",
            )
    for line in summary_lines(summary):
        _say(comm, line)
    _say(comm, f"wrote {out / 'results.nc'}, {out / 'summary.json'}")
    return 0


def last_cycle_events(net: Network, res: RunResult) -> list[dict]:
    """The events of the last drive cycle (time, node, kind, branch change, pressure)."""
    t0 = (net.drive.cycles - 1) / res.frequency
    return [e.as_dict() | {"cycle": e.time * res.frequency} for e in res.events if e.time >= t0]


def build_summary(net: Network, stats: list[dict], cutoff_rows: list[dict]) -> dict:
    """The summary dict: per-frequency table, cut-off statement, sensitivity table."""
    law = net.nodes[0].law if net.nodes[0].law else None
    rows = []
    for s in stats:
        g = s["groups"]
        rows.append(
            {
                "frequency_hz": s["frequency_hz"],
                "delay_s": s["delay_s"],
                "delay_complete_s": s["delay_complete_s"],
                "snap_back_delay_s": s["snap_back_delay_s"],
                "phase_lag_deg": s["phase_lag_deg"],
                "pressure_phase_lag_deg": s["pressure_phase_lag_deg"],
                "snap_fraction": {k: v["snap_fraction"] for k, v in g.items()},
                "snap_back_fraction": {k: v["snap_back_fraction"] for k, v in g.items()},
                "peak_pressure_MPa": {k: v["peak_pressure_MPa"] for k, v in g.items()},
                "min_pressure_MPa": {k: v["min_pressure_MPa"] for k, v in g.items()},
                "mean_cycle_max_branch_position": {
                    k: v["mean_cycle_max_branch_position"] for k, v in g.items()
                },
                "mean_cycle_stroke": {k: v["mean_cycle_stroke"] for k, v in g.items()},
                "hysteresis_work_per_cycle_mJ": {
                    k: v["hysteresis_work_per_cycle_mJ"] for k, v in g.items()
                },
                "max_reynolds": s["max_reynolds"],
                "mass_balance_relative_defect": s["mass_balance_relative_defect"],
                "paper_speed_mm_s": PAPER_SPEEDS_MM_S.get(s["frequency_hz"]),
            }
        )
    base = next((r for r in cutoff_rows if r.get("label") == "baseline"), None)
    sens = [r for r in cutoff_rows if r.get("label") != "baseline"]
    statement = cutoff_statement(net, rows, base, sens)
    return {
        "units": "mm, MPa (gauge), s, Hz, t; 1 mbar = 1e-4 MPa; volumes mm^3; energy mJ",
        "law": law.to_dict() if law else None,
        "edges": {
            e.name: {
                "from": e.a,
                "to": e.b,
                "resistance_MPa_s_per_mm3": e.resistance,
                "loss_coefficient": e.loss_coefficient,
            }
            for e in net.edges
        },
        "per_frequency": rows,
        "cutoff": base,
        "sensitivity": sens,
        "paper_observation": PAPER_OBSERVATION,
        "statement": statement,
    }


def cutoff_statement(net: Network, rows: list[dict], base: dict | None, sens: list[dict]) -> str:
    """One paragraph: the model's cut-off next to the paper's observation, with sensitivity."""
    parts = []
    if base is None:
        parts.append("Cut-off search not run (outputs.cutoff = false).")
    elif base.get("found"):
        parts.append(
            f"Model: the front group stops snapping (completes its snap-through in fewer than "
            f"{net.outputs.cutoff_fraction:.0%} of the cycles) above {base['cutoff_hz']:.3g} Hz "
            f"(bracket {base['bracket_hz'][0]:.4g}-{base['bracket_hz'][1]:.4g} Hz)."
        )
    else:
        parts.append(f"Model: no cut-off found ({base.get('note')}).")
    r75 = next((r for r in rows if abs(r["frequency_hz"] - 7.5) < 1e-9), None)
    if r75 and "front" in r75["snap_fraction"]:
        d = r75["delay_s"]
        parts.append(
            f"At 7.5 Hz the model's front group snaps in {r75['snap_fraction']['front']:.0%} of "
            f"the cycles" + (f", {1e3 * d:.1f} ms after the hind group." if d else ".")
        )
    parts.append(PAPER_OBSERVATION)
    for s in sens:
        if s.get("found"):
            parts.append(f"{s['label']}: cut-off {s['cutoff_hz']:.3g} Hz.")
        else:
            parts.append(f"{s['label']}: {s.get('note')}.")
    re_bridge = max((r["max_reynolds"].get("bridge") or 0.0) for r in rows) if rows else 0.0
    if re_bridge > 2300:
        parts.append(
            f"Caveat: the peak Reynolds number in the bridge is {re_bridge:.3g} (> 2300): the "
            "laminar resistance underestimates the channel's resistance at the peak flows, so "
            "the laminar cut-off is an upper bound; the quadratic-loss variant shows the effect."
        )
    return " ".join(parts)


def summary_lines(summary: dict) -> list[str]:
    """Human-readable table and statement."""
    lines = [
        "",
        "f (Hz) | delay (ms) | phase (deg) | hind snaps | front snaps | "
        "p_hind max (mbar) | p_front max (mbar)",
    ]
    for r in summary["per_frequency"]:
        d = "-" if r["delay_s"] is None else f"{1e3 * r['delay_s']:.2f}"
        ph = "-" if r["phase_lag_deg"] is None else f"{r['phase_lag_deg']:.1f}"
        sf = r["snap_fraction"]
        pk = r["peak_pressure_MPa"]
        lines.append(
            f"{r['frequency_hz']:6g} | {d:>10} | {ph:>11} | {sf.get('hind', math.nan):10.2f} | "
            f"{sf.get('front', math.nan):11.2f} | {1e4 * pk.get('hind', math.nan):17.1f} | "
            f"{1e4 * pk.get('front', math.nan):18.1f}"
        )
    if summary.get("sensitivity") or summary.get("cutoff"):
        lines.append("")
        lines.append("variant | front cut-off (Hz)")
        for r in [summary.get("cutoff")] + list(summary.get("sensitivity") or []):
            if r:
                c = f"{r['cutoff_hz']:.3g}" if r.get("found") else str(r.get("note"))
                lines.append(f"{r['label']} | {c}")
    lines += ["", summary["statement"], ""]
    return lines


def write_results(path: Path, net: Network, results: list[RunResult], summary: dict) -> None:
    """Write the traces of every frequency and the event table to ``results.nc``."""
    import xarray as xr

    f = np.array([r.frequency for r in results])
    n_s = min(len(r.time) for r in results)
    cyc = results[0].time[:n_s] * results[0].frequency

    def stack(attr, n=n_s):
        return np.stack([getattr(r, attr)[..., :n] for r in results])

    ev_rows = [(r.frequency, e) for r in results for e in r.events]
    ds = xr.Dataset(
        {
            "time": (("frequency", "sample"), stack("time"), {"units": "s"}),
            "supply_pressure": (
                ("frequency", "sample"),
                stack("supply"),
                {"units": "MPa", "long_name": "supply gauge pressure"},
            ),
            "pressure": (
                ("frequency", "node", "sample"),
                stack("pressure"),
                {"units": "MPa", "long_name": "chamber gauge pressure"},
            ),
            "volume": (
                ("frequency", "node", "sample"),
                stack("volume"),
                {"units": "mm^3", "long_name": "cavity volume of one actuator"},
            ),
            "gas_volume": (
                ("frequency", "node", "sample"),
                stack("gas_volume"),
                {"units": "mm^3", "long_name": "n_actuators * volume + dead volume"},
            ),
            "stored_mass": (
                ("frequency", "node", "sample"),
                np.stack([r.stored_mass[:, :n_s] for r in results]),
                {"units": "t", "long_name": "air mass in the node"},
            ),
            "mass_flow": (
                ("frequency", "edge", "sample"),
                np.stack([r.mass_flow[:, :n_s] for r in results]),
                {"units": "t/s", "long_name": "edge mass flow, from -> to positive"},
            ),
            "branch_position": (
                ("frequency", "node", "sample"),
                stack("branch_position"),
                {"long_name": "0 = rest ... n_branches-1 = everted, fractional while snapping"},
            ),
            "snap_mode": (
                ("frequency", "node", "sample"),
                stack("snap_mode"),
                {"long_name": "0 on a branch, +1 snapping through, -1 snapping back"},
            ),
            "supply_mass_cumulative": (
                ("frequency", "sample"),
                np.stack([r.inflow[:n_s] / r.rt for r in results]),
                {"units": "t"},
            ),
            "outlet_mass_cumulative": (
                ("frequency", "sample"),
                np.stack([r.outflow[:n_s] / r.rt for r in results]),
                {"units": "t"},
            ),
            "hysteresis_work": (
                ("frequency", "node", "sample"),
                stack("work"),
                {"units": "mJ", "long_name": "cumulative integral of p dV, one actuator"},
            ),
            "event_frequency": (
                ("event",),
                np.array([fr for fr, _ in ev_rows], dtype=float),
                {"units": "Hz"},
            ),
            "event_time": (
                ("event",),
                np.array([e.time for _, e in ev_rows], dtype=float),
                {"units": "s"},
            ),
            "event_node": (("event",), np.array([e.node for _, e in ev_rows], dtype=object)),
            "event_kind": (("event",), np.array([e.kind for _, e in ev_rows], dtype=object)),
            "event_from": (("event",), np.array([e.branch_from for _, e in ev_rows], dtype=object)),
            "event_to": (("event",), np.array([e.branch_to for _, e in ev_rows], dtype=object)),
            "event_pressure": (
                ("event",),
                np.array([e.pressure for _, e in ev_rows], dtype=float),
                {"units": "MPa"},
            ),
            "event_volume": (
                ("event",),
                np.array([e.volume for _, e in ev_rows], dtype=float),
                {"units": "mm^3"},
            ),
            "event_detected_state": (
                ("event",),
                np.array([e.detected for _, e in ev_rows], dtype=float),
                {
                    "long_name": "integrator state at detection: pressure "
                    "(MPa) for onsets, volume (mm^3) otherwise"
                },
            ),
        },
        coords={
            "frequency": ("frequency", f, {"units": "Hz"}),
            "node": ("node", np.array(results[0].node_names, dtype=object)),
            "edge": ("edge", np.array(results[0].edge_names, dtype=object)),
            "cycle": ("sample", cyc, {"long_name": "time * frequency (drive cycles)"}),
        },
        attrs={
            "title": "robot_network: lumped pneumatic network with snapping actuators",
            "units": "mm, MPa (gauge), s, t; 1 mbar = 1e-4 MPa",
            "scene": json.dumps(_clean(net.resolved)),
            "law": json.dumps(_clean(summary.get("law"))),
            "summary": json.dumps(_clean({k: v for k, v in summary.items() if k != "law"})),
        },
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.to_netcdf(path, engine="h5netcdf")


def _clean(obj):
    """JSON-safe copy (NaN/inf -> None, numpy scalars -> Python)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj

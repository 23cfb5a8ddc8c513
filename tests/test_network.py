"""Tests of the lumped pneumatic network (workbench.network). Units: mm, MPa, s, t.

Exact linear checks use ``gas.linearised = true`` with a linear p-V law, which makes the model
the exact linear RC network C dp/dt = sum (p_a - p_b)/R with C = n C_s + (n v0 + V_d)/p_atm;
the full compressible model is checked against the same theory at small amplitude (1 mbar),
where its relative deviation is O(amplitude / p_atm) = 1e-3 at most.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import brentq

from workbench.config import SettingsError, load_toml
from workbench.network.channels import (
    circular_resistance,
    rectangular_resistance,
    rectangular_resistance_approx,
)
from workbench.network.dome_law import dome_analytic_law, loop_area
from workbench.network.law import (
    LawError,
    law_from_path,
    read_law,
    read_law_netcdf,
    stable_branches_from_path,
)
from workbench.network.settings import parse_network
from workbench.network.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "studies" / "scenes" / "robot_network.toml"
P_ATM = 0.101325

V0, CS, VD = 100.0, 1000.0, 50.0  # linear law: v0 (mm^3), compliance (mm^3/MPa), dead volume
R1 = 1.0e-5  # MPa s/mm^3


def linear_scene(nodes: dict, edges: dict, drive: dict, linearised: bool = True) -> dict:
    return {
        "scene": {"kind": "robot_network"},
        "gas": {"linearised": linearised},
        "law": {"kind": "linear", "v0": V0, "compliance": CS},
        "nodes": nodes,
        "edges": edges,
        "drive": drive,
        "solver": {"rtol": 1e-10, "atol_pressure": 1e-13},
        "outputs": {"plots": False, "cutoff": False, "hind": [], "front": []},
    }


def capacitance(n_act: int = 1, vd: float = VD) -> float:
    return n_act * CS + (n_act * V0 + vd) / P_ATM


# -- exact linear RC ------------------------------------------------------------------------


def test_single_rc_step_response_is_exponential():
    amp = 0.01
    sc = linear_scene(
        {"a": {"actuators": 1, "dead_volume": VD}},
        {"in": {"from": "supply", "to": "a", "resistance": R1}},
        {"waveform": "step", "amplitude": amp, "frequency": 4.0, "cycles": 2, "settle_cycles": 0},
    )
    res = simulate(parse_network(sc), 4.0, samples_per_cycle=500)
    tau = R1 * capacitance()
    exact = amp * (1.0 - np.exp(-res.time / tau))
    assert np.max(np.abs(res.pressure[0] - exact)) / amp < 1e-4
    assert res.time[-1] / tau > 15  # the run covers the whole response


@pytest.mark.parametrize("wtau", [0.3, 1.0, 3.0])
def test_single_rc_frequency_response_amplitude_and_phase(wtau):
    amp = 0.01
    tau = R1 * capacitance()
    f = wtau / (2 * math.pi * tau)
    cycles = 3
    sc = linear_scene(
        {"a": {"actuators": 1, "dead_volume": VD}},
        {"in": {"from": "supply", "to": "a", "resistance": R1}},
        {
            "waveform": "sine",
            "amplitude": amp,
            "frequency": f,
            "cycles": cycles,
            "settle_cycles": cycles - 1,
        },
    )
    res = simulate(parse_network(sc), f, samples_per_cycle=300)
    w = 2 * math.pi * f
    t = res.time
    transient = amp * w * tau / (1 + (w * tau) ** 2) * np.exp(-t / tau)
    exact = amp / (1 + (w * tau) ** 2) * (np.sin(w * t) - w * tau * np.cos(w * t)) + transient
    assert np.max(np.abs(res.pressure[0] - exact)) / amp < 1e-4
    # gain and phase of the steady part (the exact transient removed) by least squares, last cycle
    sel = t >= (cycles - 1) / f - 1e-12
    m = np.column_stack([np.sin(w * t[sel]), np.cos(w * t[sel])])
    (a, b), *_ = np.linalg.lstsq(m, res.pressure[0, sel] - transient[sel], rcond=None)
    gain, phase = math.hypot(a, b) / amp, math.atan2(b, a)
    assert gain == pytest.approx(1 / math.sqrt(1 + (w * tau) ** 2), abs=1e-4)
    assert phase == pytest.approx(-math.atan(w * tau), abs=1e-4)


def _two_node_delay_exact(rb: float) -> float:
    """t50(node 2) - t50(node 1) of the exact linear 2-node RC step response."""
    c = capacitance()
    g = np.array([[-(1 / R1 + 1 / rb), 1 / rb], [1 / rb, -1 / rb]]) / c
    b = np.array([1 / (R1 * c), 0.0])
    # p(t) = (I - e^{G t}) (-G^{-1} b) for a unit step; steady state = 1 for both nodes
    pss = -np.linalg.solve(g, b)

    def p(t, i):
        return float(((np.eye(2) - expm(g * t)) @ pss)[i])

    t_end = 50 * (R1 + rb) * c
    t1 = brentq(lambda t: p(t, 0) - 0.5, 0.0, t_end, xtol=1e-14)
    t2 = brentq(lambda t: p(t, 1) - 0.5, 0.0, t_end, xtol=1e-14)
    return t2 - t1


def _t50(t, p, level):
    i = int(np.argmax(p >= level))
    return t[i - 1] + (level - p[i - 1]) * (t[i] - t[i - 1]) / (p[i] - p[i - 1])


@pytest.mark.parametrize(("linearised", "amp", "tol"), [(True, 0.01, 1e-4), (False, 1e-4, 2e-3)])
def test_two_node_delay_grows_with_bridge_resistance_as_linear_theory(linearised, amp, tol):
    delays, exact = [], []
    for ratio in (0.5, 2.0, 8.0):
        rb = ratio * R1
        t_scale = (R1 + 2 * rb) * capacitance() * 2
        f = 1.0 / (12 * t_scale)
        sc = linear_scene(
            {"n1": {"actuators": 1, "dead_volume": VD}, "n2": {"actuators": 1, "dead_volume": VD}},
            {
                "in": {"from": "supply", "to": "n1", "resistance": R1},
                "bridge": {"from": "n1", "to": "n2", "resistance": rb},
            },
            {
                "waveform": "step",
                "amplitude": amp,
                "frequency": f,
                "cycles": 1,
                "settle_cycles": 0,
            },
            linearised=linearised,
        )
        res = simulate(parse_network(sc), f, samples_per_cycle=10000)
        d = _t50(res.time, res.pressure[1], 0.5 * amp) - _t50(res.time, res.pressure[0], 0.5 * amp)
        delays.append(d)
        exact.append(_two_node_delay_exact(rb))
    assert np.all(np.diff(delays) > 0)
    np.testing.assert_allclose(delays, exact, rtol=tol)


# -- the robot network: mass balance, positivity ----------------------------------------------


def robot_scene(**overrides) -> dict:
    sc = load_toml(SCENE)
    sc["outputs"]["plots"] = False
    sc["outputs"]["cutoff"] = False
    for dotted, value in overrides.items():
        node = sc
        *parts, last = dotted.split(".")
        for p in parts:
            node = node[p]
        node[last] = value
    return sc


def test_mass_conservation_over_a_cycle_and_positive_absolute_pressure():
    sc = robot_scene(**{"drive.amplitude": 0.095, "drive.cycles": 2, "drive.settle_cycles": 1})
    net = parse_network(sc)
    res = simulate(net, 5.0, samples_per_cycle=200)
    q = res.stored_mass.sum(axis=0)  # from the sampled pressures and volumes (ideal gas)
    through = (res.inflow - res.outflow) / res.rt
    i0 = int(np.argmin(np.abs(res.time - 1 / 5.0)))  # one full cycle: [T, 2T]
    stored_change = q[-1] - q[i0]
    net_in = through[-1] - through[i0]
    turnover = np.abs(np.diff(res.inflow / res.rt)).sum()
    assert abs(stored_change - net_in) < 1e-6 * turnover
    assert np.max(np.abs((q - q[0]) - through)) < 1e-6 * max(turnover, q.max())
    # supply down to -950 mbar: absolute pressures stay positive
    assert (res.pressure + P_ATM).min() > 0
    assert res.pressure.min() < -0.08


# -- snapping node: thresholds and hysteresis energy ----------------------------------------


def test_snapping_node_switches_at_thresholds_and_dissipates_the_loop_area():
    sc = robot_scene()
    sc["nodes"] = {"a": {"actuators": 1, "dead_volume": 20.0}}
    sc["edges"] = {"in": {"from": "supply", "to": "a", "diameter": 1.0, "length": 12.7}}
    sc["drive"].update(waveform="sine", amplitude=0.02, frequency=2.0, cycles=2, settle_cycles=1)
    sc["outputs"].update(hind=["a"], front=[])
    sc["solver"]["rtol"] = 1e-10
    net = parse_network(sc)
    law = net.nodes[0].law
    res = simulate(net, 2.0, samples_per_cycle=400)
    p_st, p_sb = law.p_hi[0], law.p_lo[1]
    onsets = [e for e in res.events if e.kind.endswith("onset")]
    assert len(onsets) == 4  # one snap-through and one snap-back per cycle
    for e in onsets:
        expected = p_st if e.kind == "snap-through onset" else p_sb
        assert abs(e.detected - expected) < 1e-10  # the integrator's p at the switch
        assert e.pressure == expected
    completes = [e for e in res.events if e.kind.endswith("complete")]
    assert [e.branch_to for e in completes] == ["everted", "rest"] * 2
    # the state never leaves its branch's range (switching happened exactly at the threshold)
    rest = (res.snap_mode[0] == 0) & (res.branch_position[0] == 0)
    ev = (res.snap_mode[0] == 0) & (res.branch_position[0] == 1)
    assert res.pressure[0, rest].max() <= p_st + 1e-10
    assert res.pressure[0, ev].min() >= p_sb - 1e-10
    # hysteresis energy of each cycle vs the law's loop area by the shoelace formula (the state at
    # the cycle starts is the same up to the supply lag ~ 1e-5 MPa, where p dV ~ 0)
    f = 2.0
    w = np.interp([0.0, 1 / f, 2 / f], res.time, res.work[0])
    p = np.linspace(p_sb, p_st, 20001)
    vv = np.concatenate([law.volume_array(0, p), law.volume_array(1, p[::-1])])
    pp = np.concatenate([p, p[::-1]])
    shoelace = 0.5 * abs(np.dot(vv, np.roll(pp, -1)) - np.dot(pp, np.roll(vv, -1)))
    assert w[1] - w[0] == pytest.approx(shoelace, rel=1e-5)
    assert w[2] - w[1] == pytest.approx(shoelace, rel=1e-5)
    assert shoelace == pytest.approx(1.123, abs=2e-3)  # mJ; paper FE loop: 1.171 mJ


# -- the law: files, traced paths --------------------------------------------------------------


def test_default_law_file_matches_the_analytic_model():
    law = read_law(REPO / "studies" / "laws" / "dome_analytic.csv")
    ref = dome_analytic_law()
    assert law.names == ["rest", "everted"]
    assert law.p_hi[0] == pytest.approx(41e-4, abs=1e-12)  # snap-through 41 mbar
    assert law.p_lo[1] == pytest.approx(0.0, abs=1e-12)  # snap-back 0 mbar
    for k in range(2):
        np.testing.assert_allclose(law.branches[k].volume, ref.branches[k].volume, rtol=1e-9)
    v_cap = math.pi * 3 * (3 * 25 + 9) / 6
    assert law.volume(1, 0.0) - law.volume(0, 0.0) == pytest.approx(2 * v_cap, rel=1e-6)
    assert loop_area(law) == pytest.approx(loop_area(ref), rel=1e-8)


def s_path(n: int = 501, bump: bool = False):
    x = np.linspace(-2.5, 2.5, n)  # includes x = +-1 (the folds) exactly
    p = 0.002 + 0.003 * (x**3 / 3 - x)
    if bump:
        p = p + 0.0012 * np.exp(-(((x + 1.8) / 0.1) ** 2))
    return p, 300.0 + 100.0 * x


def test_stable_branches_of_an_s_shaped_path():
    p, v = s_path()
    pieces = stable_branches_from_path(p, v)
    assert len(pieces) == 2
    (p0, v0), (p1, v1) = pieces
    assert p0.max() == pytest.approx(0.004, abs=1e-15)  # pressure maximum at x = -1
    assert p1.min() == pytest.approx(0.0, abs=1e-15)  # pressure minimum at x = +1
    assert v0.max() == pytest.approx(200.0) and v1.min() == pytest.approx(400.0)
    law = law_from_path(p, v)
    assert law.names == ["rest", "everted"]
    assert law.up_target[0] == 1 and law.down_target[1] == 0
    assert law.thresholds()["rest"]["snap_through"] == pytest.approx(0.004, abs=1e-15)
    # a path traced from the loaded end gives the same branches
    law_rev = law_from_path(p[::-1], v[::-1])
    assert law_rev.thresholds() == law.thresholds()


def test_path_with_volume_folds_keeps_only_the_pressure_stable_pieces():
    # rest (p, V up), fold, p down & V up, volume fold, p down & V DOWN (still unstable under
    # pressure control), volume fold, p down & V up, fold, everted (p, V up)
    seg = [
        (np.linspace(0.0, 0.004, 50), np.linspace(100, 120, 50)),
        (np.linspace(0.004, 0.003, 20), np.linspace(120, 140, 20)),
        (np.linspace(0.003, 0.002, 20), np.linspace(140, 130, 20)),
        (np.linspace(0.002, 0.0005, 20), np.linspace(130, 380, 20)),
        (np.linspace(0.0005, 0.0, 20), np.linspace(380, 390, 20)),
        (np.linspace(0.0, 0.01, 50), np.linspace(390, 420, 50)),
    ]
    p = np.concatenate([a[1:] if i else a for i, (a, _) in enumerate(seg)])
    v = np.concatenate([b[1:] if i else b for i, (_, b) in enumerate(seg)])
    law = law_from_path(p, v)
    assert law.names == ["rest", "everted"]
    assert law.p_hi[0] == pytest.approx(0.004) and law.p_lo[1] == pytest.approx(0.0)
    assert law.volume(0, 0.004) == pytest.approx(120) and law.volume(1, 0.0) == pytest.approx(390)


def test_path_with_a_bump_gives_an_intermediate_branch_and_chained_jumps():
    p, v = s_path(2001, bump=True)
    law = law_from_path(p, v)
    assert law.names == ["rest", "b1", "everted"]
    assert law.up_target[0] in (1, 2) and law.up_target[1] == 2
    assert law.down_target[2] in (0, 1)


def test_path_from_netcdf_and_csv(tmp_path):
    import xarray as xr

    p, v = s_path()
    xr.Dataset({"pressure": ("step", p), "cavity_volume": ("step", v)}).to_netcdf(
        tmp_path / "results.nc", engine="h5netcdf"
    )
    law = read_law_netcdf(tmp_path / "results.nc")
    assert law.thresholds()["everted"]["snap_back"] == pytest.approx(0.0, abs=1e-15)
    csv = tmp_path / "path.csv"
    csv.write_text(
        "# traced path\npressure,volume\n"
        + "".join(f"{a},{b}\n" for a, b in zip(p, v, strict=True))
    )
    assert read_law(csv).n_branches == 2


def test_law_with_non_monotonic_branch_is_rejected(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text(
        "branch,pressure,volume\nrest,0.0,100\nrest,0.001,110\nrest,0.002,105\n"
        "everted,0.0,300\neverted,0.01,320\n"
    )
    with pytest.raises(LawError, match=r"bad\.csv.*'rest'.*increase monotonically.*point 2"):
        read_law(bad)
    sc = robot_scene(**{"law.file": str(bad)})
    with pytest.raises(SettingsError, match=r"bad\.csv.*'rest'"):
        parse_network(sc)


def test_law_with_misordered_branches_is_rejected(tmp_path):
    bad = tmp_path / "swap.csv"
    bad.write_text(
        "branch,pressure,volume\nrest,0,300\nrest,0.004,310\neverted,0,100\neverted,0.01,120\n"
    )
    with pytest.raises(LawError, match="ordered by increasing volume"):
        read_law(bad)


# -- bad network input ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        ("edges.bridge.to", "middle", r"edges\.bridge.*'middle' is not a node"),
        ("edges.bridge.diameter", -0.4, r"edges\.bridge\.diameter = -0\.4 is outside"),
        ("edges.outlet.length", 0.0, r"edges\.outlet\.length = 0\.0 is outside"),
        ("nodes.front.dead_volume", -5.0, r"nodes\.front\.dead_volume = -5\.0"),
        ("nodes.hind.actuators", -1, r"nodes\.hind\.actuators must be an integer >= 0"),
        ("drive.frequency", [1.0, -2.0], r"drive\.frequency\[1\] = -2\.0"),
        ("drive.waveform", "triangle", r"drive\.waveform = 'triangle' is not one of"),
        ("law.file", "studies/laws/missing.csv", r"law file not found.*missing\.csv"),
        ("nodes.hind.initial_branch", "flipped", r"nodes\.hind\.initial_branch = 'flipped'"),
        ("edges.inlet.loss_coefficient", -1.0, r"edges\.inlet\.loss_coefficient"),
        ("outputs.front", ["fore"], r"outputs\.front: 'fore' is not a node"),
    ],
)
def test_bad_input_names_the_offending_item(path, value, match):
    with pytest.raises(SettingsError, match=match):
        parse_network(robot_scene(**{path: value}))


def test_structural_errors_name_the_item():
    sc = robot_scene()
    sc["edges"]["tube"] = {"from": "hind", "to": "hind", "diameter": 0.4, "length": 1.0}
    with pytest.raises(SettingsError, match=r"edges\.tube.*itself"):
        parse_network(sc)
    sc = robot_scene()
    sc["edges"]["leak"] = {"from": "front", "to": "atmosphere", "resistance": -1e-7}
    with pytest.raises(SettingsError, match=r"edges\.leak\.resistance = -1e-07"):
        parse_network(sc)
    sc = robot_scene()
    sc["nodes"]["spare"] = {"actuators": 1}
    with pytest.raises(SettingsError, match="node 'spare' is not connected"):
        parse_network(sc)
    sc = robot_scene()
    del sc["edges"]["bridge"]["from"]
    with pytest.raises(SettingsError, match=r"edges\.bridge.*missing 'from'"):
        parse_network(sc)
    sc = robot_scene()
    sc["nodes"] = {}
    with pytest.raises(SettingsError, match="no nodes"):
        parse_network(sc)
    sc = robot_scene()
    sc["edges"]["bridge"]["diamter"] = 0.4
    with pytest.raises(SettingsError, match=r"unknown key\(s\) \['diamter'\] in \[edges\.bridge\]"):
        parse_network(sc)


# -- channel resistances -----------------------------------------------------------------------


def test_channel_resistances():
    mu = 1.81e-11
    assert circular_resistance(0.4, 9.0, mu) == pytest.approx(128 * mu * 9 / (math.pi * 0.4**4))
    # square duct: R = 28.45 mu L / h^4 (series); the approximation: 14 % off for the square,
    # within 0.2 % for h <= w/2
    assert rectangular_resistance(0.4, 0.4, 9.0, mu) * 0.4**4 / (mu * 9) == pytest.approx(
        28.45, rel=1e-3
    )
    for ratio, tol in ((1.0, 0.15), (2.0, 2e-3), (5.0, 2e-3), (20.0, 2e-3)):
        exact = rectangular_resistance(0.4 * ratio, 0.4, 9.0, mu)
        assert rectangular_resistance_approx(0.4 * ratio, 0.4, 9.0, mu) == pytest.approx(
            exact, rel=tol
        )
    # wide slit limit 12 mu L / (w h^3) (1 - 0.630 h/w)^-1 -> 12 mu L / (w h^3)
    assert rectangular_resistance(400.0, 0.4, 9.0, mu) == pytest.approx(
        12 * mu * 9 / (400 * 0.4**3), rel=2e-3
    )


# -- the scene end to end ----------------------------------------------------------------------


@pytest.mark.mpi
def test_run_scene_writes_results_and_summary(tmp_path):
    import xarray as xr
    from mpi4py import MPI

    from workbench.network.scene import run_scene

    comm = MPI.COMM_WORLD
    sc = robot_scene(**{"drive.frequency": [2.0, 7.5], "drive.cycles": 2, "drive.settle_cycles": 1})
    sc["outputs"]["samples_per_cycle"] = 100
    sc["outputs"]["plots"] = True
    out = Path(comm.bcast(str(tmp_path) if comm.rank == 0 else None, root=0)) / "net"
    assert run_scene(copy.deepcopy(sc), out, comm, progress=False) == 0
    if comm.rank != 0:
        return
    summary = json.loads((out / "summary.json").read_text())
    rows = {r["frequency_hz"]: r for r in summary["per_frequency"]}
    assert set(rows) == {2.0, 7.5}
    for r in rows.values():
        assert r["snap_fraction"]["hind"] == 1.0
        assert 0 < r["delay_s"] < 0.1
        assert r["mass_balance_relative_defect"] < 1e-6
    assert rows[7.5]["delay_s"] < rows[2.0]["delay_s"]
    assert "statement" in summary and "7.5 Hz" in summary["statement"]
    with xr.open_dataset(out / "results.nc", engine="h5netcdf") as ds:
        assert ds["pressure"].dims == ("frequency", "node", "sample")
        assert list(ds["node"].values) == ["hind", "front"]
        assert ds.sizes["event"] > 0
        scene = json.loads(ds.attrs["scene"])
        assert scene["edges"]["bridge"]["diameter"] == 0.4
    for name in summary["plots"]:
        assert (out / name).stat().st_size > 10_000

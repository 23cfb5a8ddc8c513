"""Implicit dynamics (workbench.dynamics) on the thick sphere and a small dome.

The sphere (octant, A = 1, B = 1.1 mm, mu = 1 MPa, kappa/mu = 1e4, mixed P2-P1, h = 0.4) has
one radial mode: for the incompressible shell, kinetic energy 2 pi rho a^4 (1/a - 1/b) adot^2
and stiffness 4 pi A^2 dP/da give omega^2 = 4 mu (1 - (A/B)^3) / (rho A^2 (1 - A/B)).
Densities are chosen per test to keep the number of steps small.
"""

import json
import math

import numpy as np
import pytest
from mpi4py import MPI

from workbench import exact
from workbench.config import SettingsError
from workbench.dynamics import (
    DynamicSettings,
    FluxHistory,
    InertiaTerms,
    free_oscillation,
    run_flux_history,
)
from workbench.verify_sphere import SphereCase, build_problem

A, B, MU = 1.0, 1.1, 1.0
CASE = SphereCase(inner_radius=A, outer_radius=B, mu=MU, size=0.4, kappa_over_mu=1e4)


def radial_period(rho: float) -> float:
    omega2 = 4.0 * MU * (1.0 - (A / B) ** 3) / (rho * A**2 * (1.0 - A / B))
    return 2.0 * math.pi / math.sqrt(omega2)


def sphere(comm, settings: DynamicSettings, rho: float):
    terms = InertiaTerms(settings, rho)
    problem, _ = build_problem(comm, CASE, extra_residual=terms)
    terms.compile(problem)
    return problem, terms


def test_free_radial_oscillation_period_and_undamped_energy(comm):
    # Newmark average acceleration (rho_inf = 1), no damping, 40 steps per period: released
    # from a static state at V = 1.01 V0 under p = 0, the volume crosses V0 at T/4 and 5T/4.
    # Measured: period +0.21 % (Newmark's period elongation (omega dt)^2/12 = 0.21 %), energy
    # U + K constant within 8e-5 E0, |A| = 8e-5 E0 at t = 1.5 T (3e-9 E0 after 2 T: an O(dt^2)
    # exchange within the period, no drift).
    rho = 1e-6
    period = radial_period(rho)
    dt = period / 40
    s = DynamicSettings(rayleigh_alpha=0.0, rayleigh_beta=0.0, rho_inf=1.0, dt_min=dt, dt_max=dt)
    pb, terms = sphere(comm, s, rho)
    res, crossings = free_oscillation(comm, pb, terms, s, 1.5 * period)
    assert res["status"] == "complete"
    a = res["arrays"]
    assert len(crossings) == 2
    assert crossings[0] == pytest.approx(0.25 * period, rel=0.01)
    assert crossings[1] - crossings[0] == pytest.approx(period, rel=0.005)
    energy = a["strain_energy"] + a["kinetic_energy"]
    assert np.ptp(energy) < 1e-3 * energy[0]
    assert np.max(np.abs(a["algorithmic_dissipation"])) < 5e-4 * energy[0]


def test_slow_flux_ramp_reproduces_the_quasi_static_curve(comm):
    # Ramp from V0 to 2 V0 in T_in = 0.01 s, about 50 radial periods (rho = 1e-8), light
    # stiffness damping: the dynamic p(V) is the static one. Measured max |p - p_exact| / P_max
    # = 2.1e-4 in 60 steps (the static mesh error at h = 0.4 is 1.8e-4); tolerance 1e-3.
    rho = 1e-8
    v0 = CASE.reference_volume
    s = DynamicSettings(
        rayleigh_alpha=1e-4,
        rayleigh_beta=1e-6,
        flux_peak=2.0 * v0 / 0.01,
        inflation_time=0.01,
        deflation_time=0.0,
        dt_min=1e-5,
        dt_max=2e-4,
    )
    assert radial_period(rho) < 0.01 / 40
    pb, terms = sphere(comm, s, rho)
    res = run_flux_history(comm, pb, terms, s, show_progress=False)
    assert res["status"] == "complete"
    a = res["arrays"]
    assert a["volume"][-1] == pytest.approx(res["rest_volume"] + v0, rel=1e-8)
    p_max = exact.thick_sphere_pressure_maximum(A, B, MU)[2]
    p_exact = exact.thick_sphere_pressure(a["volume"], A, B, MU)
    assert np.max(np.abs(a["pressure"] - p_exact)) / p_max < 1e-3


def test_energy_balance_with_rayleigh_damping(comm):
    # A fast ramp from V0 to 2 V0 in 5 radial periods with alpha = beta = 1e-4 (damping ratio
    # beta omega / 2 = 0.17): pressure work = strain + kinetic + damping dissipation. Newmark
    # average acceleration, adaptive dt <= T / 19. Measured: D = 2.0 % and max K = 0.37 % of W,
    # max |A| = 4e-5 W; tolerance 1e-3 W. (With rho_inf = 1 the volume constraint rings after a
    # flux kink, such as the ramp's reversal at T_in: the scene's default is rho_inf = 0.9.)
    rho = 1e-6
    period = radial_period(rho)
    v0 = CASE.reference_volume
    t_in = 5 * period
    s = DynamicSettings(
        rho_inf=1.0,
        flux_peak=2.0 * v0 / t_in,
        inflation_time=t_in,
        deflation_time=0.0,
        dt_min=1e-6,
        dt_max=1e-4,
    )
    pb, terms = sphere(comm, s, rho)
    res = run_flux_history(comm, pb, terms, s, show_progress=False)
    assert res["status"] == "complete"
    a = res["arrays"]
    w = a["pressure_work"][-1]
    assert a["damping_dissipation"][-1] > 0.01 * w
    assert np.all(np.diff(a["damping_dissipation"]) >= 0)
    assert np.max(a["kinetic_energy"]) > 1e-3 * w
    assert np.max(np.abs(a["algorithmic_dissipation"])) < 1e-3 * w


def test_flux_history_volumes():
    s = DynamicSettings(flux_peak=400.0, inflation_time=1.0, deflation_time=1.0)
    h = FluxHistory(s)
    assert h.volume_in == pytest.approx(200.0)
    assert h.volume_change(1.0) == pytest.approx(200.0)
    assert h.volume_change(2.0) == pytest.approx(0.0)
    assert h.flux(1.0) == pytest.approx(400.0) and h.flux(2.0) == pytest.approx(-400.0)
    fast = FluxHistory(DynamicSettings(time_scale=0.01))
    assert fast.end_time == pytest.approx(0.02) and fast.volume_in == pytest.approx(200.0)
    const = FluxHistory(DynamicSettings(flux_shape="constant", deflation_time=2.0))
    assert const.volume_in == pytest.approx(400.0) and const.volume_change(3.0) == 0.0


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"rho_inf": 1.5}, "dynamics.rho_inf"),
        ({"dt_min": 1e-4, "dt_max": 1e-5}, "dynamics.dt_max"),
        ({"dt_min": 0.0}, "dynamics.dt_min"),
        ({"rayleigh_beta": -1e-4}, "dynamics.rayleigh_beta"),
        ({"flux_shape": "sine"}, "dynamics.flux_shape"),
        ({"flux_peak": 0.0}, "dynamics.flux_peak"),
        ({"enabled": "yes"}, "dynamics.enabled"),
        ({"dt_initial": 1.0}, "dynamics.dt_initial"),
        ({"easy_iterations": 2.5}, "dynamics.easy_iterations"),
        ({"flux": 0.4}, "flux"),
    ],
)
def test_bad_settings_are_named(values, message):
    with pytest.raises(SettingsError, match=message.replace(".", r"\.")):
        DynamicSettings.from_dict(values)


def test_scene_dynamics_table_is_validated():
    from workbench.actuator import ActuatorSettings
    from workbench.commands.run import load_scene

    scene = "studies/scenes/eccentric_dome.toml"
    assert ActuatorSettings.from_scene(load_scene(scene)).dynamics.enabled is False
    with pytest.raises(SettingsError, match=r"dynamics\.dt_max"):
        ActuatorSettings.from_scene(load_scene(scene, ["dynamics.dt_max=2.0"]))


def test_small_dome_dynamic_run_writes_its_outputs(tmp_path):
    # The wiring on the small concentric dome of test_actuator (t = 0.4, mesh 1.0): a short,
    # fast flux cycle (6 mm^3 in and out in 2 x 5 ms), no quasi-static comparison.
    from workbench.actuator import ActuatorSettings
    from workbench.commands.run import load_scene
    from workbench.dynamics import run_dynamic

    settings = ActuatorSettings.from_scene(
        load_scene(
            "studies/scenes/eccentric_dome.toml",
            [
                "geometry.s=0.0",
                "geometry.t=0.4",
                "geometry.chamber_clearance=0.5",
                "mesh.size=1.0",
                "dynamics.flux_peak=2400.0",
                "dynamics.inflation_time=0.005",
                "dynamics.deflation_time=0.005",
                "dynamics.dt_max=5e-4",
            ],
        )
    )
    res = run_dynamic(MPI.COMM_WORLD, settings, tmp_path, show_progress=False)
    assert res["status"] == "complete"
    a = res["arrays"]
    assert np.max(a["volume"] - res["rest_volume"]) == pytest.approx(6.0, rel=1e-6)
    assert np.max(a["pressure"]) > 0
    assert abs(a["algorithmic_dissipation"][-1]) < 0.05 * np.max(a["pressure_work"])
    if MPI.COMM_WORLD.rank == 0:
        for name in ("dynamic.nc", "dynamic.json", "dynamic_pv.png"):
            assert (tmp_path / name).stat().st_size > 0
        summary = json.loads((tmp_path / "dynamic.json").read_text())
        assert summary["steps"] == res["steps"]

"""Device jumps and work from a traced path: synthetic S-curves with known answers."""

import numpy as np
import pytest

from workbench.hysteresis import device_cycle, loop_area


def s_curve(n=4001):
    # p(V) = V^3 - 3V + 3 on V in [-2, 2.2]: pressure max at V = -1 (p = 5), min at V = 1 (p = 1).
    v = np.linspace(-2.0, 2.2, n)
    return v, v**3 - 3 * v + 3


def test_loop_area_of_known_polygons():
    assert loop_area([0, 2, 2, 0], [0, 0, 1, 1]) == pytest.approx(2.0)
    assert loop_area([0, 0, 2, 2], [0, 1, 1, 0]) == pytest.approx(-2.0)
    t = np.linspace(0, 2 * np.pi, 20001)[:-1]
    assert loop_area(3 * np.cos(t), 2 * np.sin(t)) == pytest.approx(6 * np.pi, rel=1e-7)


def test_no_jumps_no_hysteresis():
    v = np.linspace(0, 1, 101)
    cycle = device_cycle(v, 1 + v**2, "pressure")
    assert cycle.jumps == []
    assert cycle.hysteresis_ratio == pytest.approx(0.0, abs=1e-12)
    assert cycle.work_in == pytest.approx(1 + 1 / 3, rel=1e-4)


def test_pressure_control_jumps_at_pressure_extrema():
    v, p = s_curve()
    cycle = device_cycle(v, p, "pressure")
    up, down = cycle.main_jump("loading"), cycle.main_jump("unloading")
    assert cycle.snap_through_pressure == pytest.approx(5.0, abs=1e-5)
    assert cycle.snap_back_pressure == pytest.approx(1.0, abs=1e-5)
    # Landing points: V^3 - 3V + 3 = 5 -> V = 2; = 1 -> V = -2.
    assert up.from_volume == pytest.approx(-1.0, abs=2e-3)
    assert up.to_volume == pytest.approx(2.0, abs=1e-5)
    assert down.to_volume == pytest.approx(-2.0, abs=1e-5)
    assert up.to_pressure == pytest.approx(up.from_pressure)
    assert down.to_pressure == pytest.approx(down.from_pressure)
    assert down.to_pressure == pytest.approx(1.0, abs=1e-5)
    # W_in - W_out = loop area between the two horizontal jumps:
    # \int_{-1}^{2} (5 - p) dV + \int_{-2}^{1} (p - 1) dV = 27/4 + 27/4.
    assert cycle.work_in - cycle.work_out == pytest.approx(13.5, rel=1e-5)
    assert 0 < cycle.hysteresis_ratio < 1


def test_volume_control_has_no_jump_on_a_curve_without_volume_folds():
    v, p = s_curve()
    cycle = device_cycle(v, p, "volume")
    assert cycle.jumps == []
    assert cycle.hysteresis_ratio == pytest.approx(0.0, abs=1e-9)


def test_volume_control_jumps_at_volume_limit_points():
    # A path that folds back in V: V = q^3 - 3q, p = 3 - q for q from -2.2 to 2.2. V has a
    # maximum 2 at q = -1 (p = 4) and a minimum -2 at q = 1 (p = 2); jumps at constant V land at
    # q = 2 (p = 1) and q = -2 (p = 5).
    q = np.linspace(-2.2, 2.2, 4001)
    v, p = q**3 - 3 * q, 3.0 - q
    cycle = device_cycle(v, p, "volume")
    up, down = cycle.main_jump("loading"), cycle.main_jump("unloading")
    assert up.from_volume == pytest.approx(2.0, abs=1e-5)
    assert up.from_pressure == pytest.approx(4.0, abs=2e-3)
    assert up.to_pressure == pytest.approx(1.0, abs=1e-4)
    assert down.from_pressure == pytest.approx(2.0, abs=2e-3)
    assert down.to_pressure == pytest.approx(5.0, abs=1e-4)
    # Loop area: the region between the branches cut by the vertical jumps (27/4 + 27/4).
    assert cycle.work_in - cycle.work_out == pytest.approx(13.5, rel=1e-4)


def test_gas_control_interpolates_between_volume_and_pressure_control():
    v, p = s_curve()
    v = v + 3.0  # positive volumes
    small = device_cycle(v, p, "gas", dead_volume=1e-6, p_atm=1e3)
    large = device_cycle(v, p, "gas", dead_volume=1e6, p_atm=0.0)
    # Stiff gas (tiny dead volume, high p_atm) behaves like volume control (no fold), a huge dead
    # volume like pressure control.
    assert small.jumps == []
    assert large.snap_through_pressure == pytest.approx(5.0, abs=1e-3)
    assert large.snap_back_pressure == pytest.approx(1.0, abs=1e-3)
    # Along a gas jump the gas amount is the same at both ends.
    up = large.main_jump("loading")
    m0 = up.from_pressure * (up.from_volume + 1e6)
    m1 = up.to_pressure * (up.to_volume + 1e6)
    assert m1 == pytest.approx(m0, rel=1e-9)


def test_walk_positions_reproduce_the_device_paths():
    from workbench.hysteresis import along_path

    v, p = s_curve()
    cycle = device_cycle(v, p, "pressure")
    np.testing.assert_allclose(along_path(v, cycle.loading_positions), cycle.loading_volume)
    np.testing.assert_allclose(along_path(v, cycle.unloading_positions), cycle.unloading_volume)
    up = cycle.main_jump("loading")
    assert along_path(v, [up.landing_position])[0] == pytest.approx(up.to_volume)


def test_the_kick_at_a_limit_point_is_the_last_secant_scaled_to_fold_kick():
    # The runner's kick at a limit point (DeviceCycleRunner._secant_kick) on a stub problem:
    # the last secant's field part (the multiplier, entry n_owned, dropped), scaled so that its
    # largest displacement is snap.fold_kick (not snap.perturbation, the bifurcation's kick).
    from types import SimpleNamespace

    from workbench.device_cycle import CycleSettings, DeviceCycleRunner
    from workbench.relaxation import RelaxationSettings

    n = 4  # field entries; the last entry of a state is the multiplier
    problem = SimpleNamespace(
        system=SimpleNamespace(n_owned=n),
        max_displacement_change=lambda a, b: float(np.max(np.abs(a[:n] - b[:n]))),
    )
    runner = DeviceCycleRunner.__new__(DeviceCycleRunner)
    runner.problem = problem
    runner.settings = CycleSettings(relaxation=RelaxationSettings(fold_kick=0.1, perturbation=0.02))
    x_before = np.array([0.0, 1.0, 2.0, 3.0, 5.0])
    x_fold = np.array([0.4, 1.0, 1.8, 3.1, 7.0])
    kick = runner._secant_kick(x_fold, x_before)
    assert kick.shape == (n,)
    assert np.allclose(kick, (x_fold - x_before)[:n] * (0.1 / 0.4), rtol=1e-14)
    assert runner._secant_kick(x_fold, x_fold) is None

"""The actuator scene on a small mesh: snap, devices, stability, outputs, half vs full.

A thick (t = 0.4 mm) concentric dome on a coarse P2 mesh keeps this affordable; the reference
(t = 0.2 mm) runs in the benchmark.
"""

import json

import numpy as np
import pytest
from mpi4py import MPI

from workbench.actuator import ActuatorSettings, run_scene, trace
from workbench.cavity import PressureControl
from workbench.commands.run import load_scene

# These tests were measured with the isochoric split (material.split), which is accurate on
# this coarse cap (mesh 1.0 = 2.5 t): its path bifurcates at 139.2 mbar (mesh 0.6: 139.3).
# Without the split the same mesh is too stiff, 149.7 mbar (mesh 0.6: 139.6), and under volume
# control the cap tilts smoothly instead of snapping at its fold.
# The path method's arc-length corrections need the backtracking line search (with full steps
# they turn onto other solutions of the hyperplane: "turn of 69 deg > 60" on this cap) and the
# fail-fast limit it was measured with (8 fresh Jacobians; at the scene's 5 the arc length
# loses the path of this cap at V = 205.0 mm^3: "turn of 88 deg > 60" down to the minimum step).
SMALL = [
    "loading.method=path",
    "solver.petsc.snes_linesearch_type=bt",
    "solver.max_jacobians=8",
    "loading.devices=['pressure', 'volume', 'gas']",
    "material.split=isochoric",
    "fidelity.error_estimate=false",
    "geometry.s=0.0",
    "geometry.t=0.4",
    "geometry.chamber_clearance=0.5",
    "mesh.size=1.0",
    "loading.volume_change=29.0",
    "outputs.fields=false",
]
# The fundamental (axisymmetric) path: bifurcations are detected, not followed.
FUNDAMENTAL = [*SMALL, "branching.enabled=false"]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dome")
    scene = load_scene("studies/scenes/eccentric_dome.toml", FUNDAMENTAL)
    code = run_scene(scene, out, MPI.COMM_WORLD, progress=False)
    summary = json.loads((out / "summary.json").read_text())
    import xarray as xr

    ds = xr.load_dataset(out / "results.nc", engine="h5netcdf")
    return code, out, summary, ds


def test_concentric_dome_has_a_pressure_limit_point_and_drop(small_run):
    code, _, summary, ds = small_run
    assert code == 0 and summary["status"] == "complete"
    p = ds["pressure_mbar"].values
    i_max = int(np.argmax(p))
    assert 0 < i_max < len(p) - 1
    # The pressure drops by >= 4 % after the maximum (the snap under pressure control).
    assert p[i_max:].min() < 0.96 * p[i_max]
    # The pressure device's first jump starts at that maximum.
    jumps = summary["devices"]["pressure"]["jumps"]
    assert jumps[0]["phase"] == "loading"
    assert jumps[0]["from_pressure"] / 1e-4 == pytest.approx(p[i_max], rel=1e-12)
    # Stability (inertia): stable at low pressure under every device; volume control is never
    # less stable than pressure control; and a non-axisymmetric bifurcation comes before the
    # axisymmetric pressure maximum, as for a deep clamped cap (measured counts of unstable
    # modes under pressure control: 0 up to ~110 mbar, then 2, 6, 7).
    unstable_p = ds["unstable_modes_pressure"].values
    unstable_v = ds["unstable_modes_volume"].values
    assert np.all(unstable_p[:4] == 0) and np.all(unstable_v[:4] == 0)
    assert np.all(unstable_v <= unstable_p)
    pressure_points = [e for e in summary["critical_points"] if e["device"] == "pressure"]
    assert any(
        e["type"] == "bifurcation" and e["between_states"][1] <= i_max for e in pressure_points
    )


def test_mirror_symmetry_check_finds_the_sin_partners_of_the_cos_modes(small_run):
    # A concentric cap's non-axisymmetric modes come in cos(n theta) / sin(n theta) pairs: the
    # half model sees the cos modes (symmetric about y = 0), the antisymmetric probe the sin
    # modes, so both families lose stability at the same state (measured: state 7, 2 modes
    # each) and the check says the half model's mirror symmetry is lost there.
    _, _, summary, ds = small_run
    anti = ds["unstable_antisymmetric_modes"].values
    unstable_v = ds["unstable_modes_volume"].values
    assert anti[0] == 0 and np.any(anti > 0)
    assert abs(int(np.argmax(anti > 0)) - int(np.argmax(unstable_v > 0))) <= 1
    assert summary["mirror_symmetry"]["holds"] is False
    assert "full model" in summary["mirror_symmetry"]["message"]


def test_outputs_are_complete(small_run):
    _, out, summary, ds = small_run
    for name in ("results.nc", "summary.json", "fields.nc", "pv.png", "trajectory.png"):
        assert (out / name).stat().st_size > 0
    for key in ("snap_through_pressure_mbar", "hysteresis_ratio", "swept_area_mm2", "dofs"):
        assert key in summary
    assert summary["wall_time_s"] > 0
    assert json.loads(ds.attrs["scene"])["geometry"]["t"] == 0.4
    # Concentric dome: the pillar stays (nearly) upright.
    assert np.max(np.abs(ds["tilt_deg"].values)) < 5.0


def test_pressure_control_reproduces_the_traced_stable_branch():
    # Pressure-controlled solves at pressures of the traced path (before its maximum) land on
    # the traced volumes to solver tolerance: the arc-length path is the equilibrium path.
    settings = ActuatorSettings.from_scene(
        load_scene("studies/scenes/eccentric_dome.toml", [*SMALL, "loading.volume_change=8"])
    )
    settings.frames = False
    settings.stability = False
    result = trace(MPI.COMM_WORLD, settings, show_progress=False)
    a = result["arrays"]
    pb = result["model"].problem
    pb.control = PressureControl(target=0.0)
    for k in (2, 4):
        pb.control.target = a["pressure"][k]
        assert pb.solve().converged
        assert pb.cavity_volume() == pytest.approx(a["cavity_volume"][k], rel=1e-8)


@pytest.fixture(scope="module")
def switched_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dome_switched")
    scene = load_scene("studies/scenes/eccentric_dome.toml", [*SMALL, "outputs.frames=false"])
    assert run_scene(scene, out, MPI.COMM_WORLD, progress=False) == 0
    import xarray as xr

    summary = json.loads((out / "summary.json").read_text())
    return summary, xr.load_dataset(out / "results.nc", engine="h5netcdf")


def test_branch_switching_follows_the_tilting_mode_of_the_concentric_dome(small_run, switched_run):
    # On the axisymmetric path the cap loses stability under volume control to a
    # non-axisymmetric mode at ~139 mbar, well before its axisymmetric pressure maximum
    # (~180 mbar). With branch switching the follower locates that bifurcation, steps along the
    # critical mode and follows the new branch: the pillar tilts (a cos(theta) mode, which the
    # half model admits) and the pressure falls, so the snap under volume control starts at the
    # bifurcation. Measured: switch at 139.2 mbar (1 rank, 7.9k dofs), tilt > 15 deg by
    # V - V0 = 15 mm^3, volume-control snap-through 139.2 mbar (none on the fundamental path).
    _, _, fundamental, ds_f = small_run
    summary, ds = switched_run
    events = [e for e in summary["branch_events"] if e["switched"]]
    assert len(events) >= 1
    first = events[0]
    p_max_fundamental = ds_f["pressure_mbar"].values.max()
    assert first["pressure"] / 1e-4 < 0.9 * p_max_fundamental
    # The switching step is an equilibrium next to the critical state (same volume to 1 %).
    assert first["branch_volume"] == pytest.approx(first["volume"], rel=1e-2)
    # The new branch breaks the axial symmetry (tilt) and carries the pressure down.
    assert np.max(np.abs(ds["tilt_deg"].values)) > 5.0
    assert np.max(np.abs(ds_f["tilt_deg"].values)) < 5.0
    assert summary["snap_through_pressure_mbar"] == pytest.approx(
        first["pressure"] / 1e-4, rel=1e-9
    )
    # On the fundamental path the volume-controlled dome snaps (if at all before 29 mm^3: a
    # narrow volume fold near 27.5 mm^3, which the step sampling may or may not resolve) far
    # above the bifurcation.
    st_fundamental = fundamental["snap_through_pressure_mbar"]
    assert st_fundamental is None or st_fundamental > 1.2 * summary["snap_through_pressure_mbar"]


# The device method: the volume-controlled cycle stepped under volume control, snaps relaxed.
DEVICE = [
    *[
        o
        for o in SMALL
        if not o.startswith(
            ("loading.method", "loading.devices", "solver.petsc.snes_linesearch", "solver.max_jac")
        )
    ],
    "loading.method=device",
    "loading.devices=['volume']",
    "stability.mirror=false",
    "outputs.frames=false",
]


@pytest.fixture(scope="module")
def device_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dome_device")
    scene = load_scene("studies/scenes/eccentric_dome.toml", DEVICE)
    code = run_scene(scene, out, MPI.COMM_WORLD, progress=False)
    import xarray as xr

    summary = json.loads((out / "summary.json").read_text())
    return code, summary, xr.load_dataset(out / "results.nc", engine="h5netcdf")


def test_volume_control_cycle_returns_to_rest_through_stable_states(device_run):
    # Measured (1 rank, 7.9k dofs, 41 s): the axisymmetric branch folds at V - V0 = 11.32 mm^3
    # (p = 129.6 mbar); the snap there lands on a slightly tilted branch (119.9 mbar), which
    # the cycle follows to 29 mm^3 and back; unloading snaps back onto the axisymmetric branch
    # at 11.28 mm^3 with almost nothing released, so H ~ 1e-4 (an earlier variant, which
    # kicked along the critical mode of a state past the fold, landed on a more tilted branch
    # and gave H = 3.7 %: see the README).
    code, summary, ds = device_run
    assert code == 0 and summary["status"] == "complete"
    q = summary["devices"]["volume"]
    assert len(q["jumps"]) >= 1
    first = q["jumps"][0]
    assert first["phase"] == "loading"
    # Volume control: a snap keeps V (to the located limit point) and drops the pressure.
    assert first["to_volume"] == pytest.approx(first["from_volume"], abs=1e-2)
    assert first["to_pressure"] < first["from_pressure"]
    # Every state of the cycle is stable under volume control, the landings included.
    pos = np.concatenate(
        [ds["volume_loading_position"].values, ds["volume_unloading_position"].values]
    ).astype(int)
    assert np.all(ds["unstable_modes_volume"].values[pos] <= 0)
    # The cycle comes back to the rest state (the same V, p = 0 to solver tolerance).
    assert ds["volume_unloading_volume"].values[-1] == pytest.approx(
        ds["volume_loading_volume"].values[0], rel=1e-10
    )
    assert abs(ds["volume_unloading_pressure"].values[-1]) < 1e-9


def test_volume_control_loop_equals_the_energy_the_snaps_release(device_run):
    # Energy balance of a conservative structure under a device: along an equilibrium branch
    # dU = p dV, so the loop W_in - W_out equals the energy the snaps release,
    # sum (U_before - U_after) at fixed V. Tolerance 1e-3 W_in: the trapezoidal rule on the
    # branches (measured 5e-4 W_in, nearly all of it from the coarse step across the kink where
    # the tilted branch rejoins the axisymmetric one on unloading); it fails if a state is not
    # an equilibrium or a snap goes unrecorded (the 4-snap variant released 2.6 % of W_in).
    # W_in and W_out themselves come from the stored energies (W_in = U_end - U_rest + the
    # energy released on loading, ...), so their loop is the released energy plus
    # U(back at rest) - U(rest): zero to solver tolerance (1e-8 W_in) on a complete cycle; the
    # two ways to W_in agree to the trapezoidal rule's error (2e-3).
    _, summary, _ = device_run
    q = summary["devices"]["volume"]
    released = sum(e["energy_released_mJ"] for e in summary["snap_events"] if e["landed"])
    loop = q["W_in_trapezoid_mJ"] - q["W_out_trapezoid_mJ"]
    assert abs(loop - released) < 1e-3 * q["W_in_mJ"]
    assert abs(q["W_in_mJ"] - q["W_out_mJ"] - released) < 1e-8 * q["W_in_mJ"]
    assert q["W_in_mJ"] == pytest.approx(q["W_in_trapezoid_mJ"], rel=2e-3)
    # Every snap releases energy (a landing above its fold under the device is not reached by
    # a snap: flowed again from the fold), and the reported thresholds are those of each
    # leg's snap that releases the most.
    landed = [e for e in summary["snap_events"] if e["landed"] and e["device"] == "volume"]
    assert all(e["energy_released_mJ"] > 0 for e in landed)
    for phase, key in (("loading", "snap_through"), ("unloading", "snap_back")):
        main = max(
            (e for e in landed if e["phase"] == phase), key=lambda e: e["energy_released_mJ"]
        )
        assert q[f"{key}_pressure_mbar"] == pytest.approx(main["pressure"] / 1e-4, rel=1e-12)


def test_a_snap_relaxed_past_its_fold_lands_where_the_snap_at_the_fold_does(device_run, tmp_path):
    # snap.fold_overshoot (default 0.1): a limit point's flow starts 0.1 x the leg's largest
    # step past the fold, where it leaves the fold's neighbourhood sooner, and goes on at the
    # snap's own setting (2 min_step past the fold) once it has moved by max_move: the landing
    # is the one at the snap's setting (fold_overshoot = 0: the whole flow there). Measured on
    # this dome: the same jumps, their landing pressures to 2.2e-9 relative, W_in and W_out to
    # 1e-12 (its weak loading snap takes 29 LUs against 20); tolerance 1e-6 relative (the
    # landings' Newton tolerance). (The reference dome: the same QoIs to 5 digits with fewer
    # LUs, README "Speed: the actuator scene".)
    _, summary, _ = device_run
    scene = load_scene("studies/scenes/eccentric_dome.toml", [*DEVICE, "snap.fold_overshoot=0"])
    assert run_scene(scene, tmp_path, MPI.COMM_WORLD, progress=False) == 0
    at_fold = json.loads((tmp_path / "summary.json").read_text())
    past, near = summary["devices"]["volume"], at_fold["devices"]["volume"]
    assert len(past["jumps"]) == len(near["jumps"]) >= 2
    for a, b in zip(past["jumps"], near["jumps"], strict=True):
        assert a["phase"] == b["phase"]
        for key in ("control", "from_volume", "from_pressure", "to_volume", "to_pressure"):
            assert a[key] == pytest.approx(b[key], rel=1e-6), key
    for key in ("W_in_mJ", "W_out_mJ"):
        assert past[key] == pytest.approx(near[key], rel=1e-6), key
    # The relaxations ran past the recorded control: 0.1 - 2e-3 of the leg's largest step
    # (its range / cycle.steps, 29 / 24 mm^3) in the leg's direction; without the overshoot
    # at it.
    largest = scene["loading"]["volume_change"] / scene["cycle"]["steps"]
    folds = [e for e in summary["snap_events"] if e["type"] == "limit point"]
    assert len(folds) >= 2
    for event in folds:
        sign = 1.0 if event["phase"] == "loading" else -1.0
        assert event["relaxed_at"] - event["control"] == pytest.approx(
            sign * (0.1 - 2e-3) * largest, rel=1e-6
        )
    assert all(e["relaxed_at"] == e["control"] for e in at_fold["snap_events"])


def _lands_uphill(problem):
    """A stub flow's "landing": the state with its displacement x 1.5 (E < 0 at a fold)."""
    from workbench.relaxation import RelaxResult

    x = problem.get_state()
    x[: problem.system.n_owned] *= 1.5
    problem.set_state(x)
    return RelaxResult(True, 1, 0, 0.0, travel=problem.max_displacement(x) / 3.0)


def test_a_landing_above_its_fold_is_thrown_away_and_the_flow_run_again_from_the_fold(
    device_run, tmp_path, monkeypatch
):
    # A flow started past its fold (snap.fold_overshoot) can be carried into a basin that the
    # snap's own setting does not lead to; its "landing" then holds more of the device's
    # energy than the fold did (E = U_from - U_to + the device's work across < 0), which no
    # snap can reach. Forced here: the first flow of each limit-point snap (the one given a
    # release) "lands" on its start with the displacement scaled by 1.5 (measured: E = -0.013
    # and -0.009 mJ, against the 2e-5 and 1e-5 mJ the two real snaps release). The runner must
    # discard it and flow again from the fold at the snap's own setting, without the kick along
    # the secant (whose energy can lift a flow over a ridge: map point (0, 0.15)): a descent
    # from the fold's own state, which lands where the default run does, so the jumps and W
    # agree with the default run to 1e-6 (the landings' Newton tolerance), and each snap
    # records two flows.
    import workbench.device_cycle as device_cycle

    relax = device_cycle.relax
    uphill = []
    flows = []  # (given a release: a limit point's first flow, kicked) of every flow

    def first_flow_lands_uphill(problem, *args, release=None, **kwargs):
        flows.append((release is not None, kwargs.get("kick") is not None))
        if release is None:
            return relax(problem, *args, release=release, **kwargs)
        result = _lands_uphill(problem)
        uphill.append(result.travel)
        return result

    monkeypatch.setattr(device_cycle, "relax", first_flow_lands_uphill)
    _, summary, _ = device_run
    scene = load_scene("studies/scenes/eccentric_dome.toml", DEVICE)
    assert run_scene(scene, tmp_path, MPI.COMM_WORLD, progress=False) == 0
    retried = json.loads((tmp_path / "summary.json").read_text())
    folds = [e for e in retried["snap_events"] if e["type"] == "limit point"]
    assert len(folds) >= 2 and len(uphill) == len(folds)
    retries = [flows[i + 1] for i, (first, _) in enumerate(flows) if first]
    assert len(retries) == len(folds)
    assert all(kicked for first, kicked in flows if first)
    assert all(not first and not kicked for first, kicked in retries)
    for event in folds:
        assert event["landed"] and event["relaxation_flows"] == 2
        assert event["relaxed_at"] == event["control"]  # the second flow at the snap's setting
        assert event["energy_released_mJ"] > 0
    default, again = summary["devices"]["volume"], retried["devices"]["volume"]
    assert len(default["jumps"]) == len(again["jumps"])
    for a, b in zip(default["jumps"], again["jumps"], strict=True):
        for key in ("control", "from_volume", "from_pressure", "to_volume", "to_pressure"):
            assert a[key] == pytest.approx(b[key], rel=1e-6), key
    for key in ("W_in_mJ", "W_out_mJ"):
        assert default[key] == pytest.approx(again[key], rel=1e-6), key


def test_a_snap_whose_unkicked_flow_from_the_fold_lands_above_it_too_stops_the_cycle(
    tmp_path, monkeypatch
):
    # Where the flow from the fold without a kick lands above the fold as well, no flow found
    # a state the snap can reach: the cycle stops there with that reason (a point of a sweep
    # is then recorded as failed, "did not land", and refined where the study says so), rather
    # than going on from a landing that releases negative energy (session 24: map points
    # (0, 0.15) and (0, 0.3) reported E = -2.9e-4 and -9.4e-3 mJ). Forced: every flow "lands"
    # on its start scaled by 1.5; the cycle's first snap is the fold at V - V0 = 11.3 mm^3.
    import workbench.device_cycle as device_cycle

    flows = []  # kicked, given a release

    def every_flow_lands_uphill(problem, *args, release=None, kick=None, **kwargs):
        flows.append((kick is not None, release is not None))
        return _lands_uphill(problem)

    monkeypatch.setattr(device_cycle, "relax", every_flow_lands_uphill)
    scene = load_scene("studies/scenes/eccentric_dome.toml", DEVICE)
    run_scene(scene, tmp_path, MPI.COMM_WORLD, progress=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "stopped"
    assert "did not land (it landed" in summary["message"]
    assert "above its fold under the device, from the fold without a kick too" in summary["message"]
    assert flows == [(True, True), (False, False)]  # from past the fold, kicked; then neither
    (event,) = summary["snap_events"]
    assert event["type"] == "limit point" and not event["landed"]
    assert event["relaxation_flows"] == 2


def test_the_unloading_takes_the_loadings_states_where_it_runs_back_along_its_branch(
    device_run, tmp_path
):
    # cycle.retrace (default true): the unloading runs back from the top along the branch the
    # loading reached it on (to that branch's landing), and after the snap back it lands on
    # the branch the loading left rest on; stepping to the nearest loading state there shows
    # (to 1e-6 mm) that it is the same branch, and the rest of the way is the loading's
    # states, not solved again. Measured on this dome: 79 -> 49 states (35 taken), the same
    # loading snap, the unloading's fold located within min_step (1.2e-3 mm^3) of the one
    # found by stepping (its pressure then to 4e-4: p ~ sqrt(V_fold - V) next to a fold),
    # W_in equal, W_out to 3e-7, the trapezoidal W_out to 8e-4 (each way's own sampling).
    _, summary, ds = device_run
    scene = load_scene("studies/scenes/eccentric_dome.toml", [*DEVICE, "cycle.retrace=false"])
    assert run_scene(scene, tmp_path, MPI.COMM_WORLD, progress=False) == 0
    stepped = json.loads((tmp_path / "summary.json").read_text())
    taken, solved = summary["devices"]["volume"], stepped["devices"]["volume"]
    assert solved["retraced_states"] == 0 and taken["retraced_states"] >= 20
    assert summary["steps"] <= stepped["steps"] - taken["retraced_states"] + 5
    assert len(taken["jumps"]) == len(solved["jumps"]) >= 2
    # Each way locates a fold to 2 min_step of the control (min_step x the largest step).
    located = 2 * scene["cycle"]["min_step"] * scene["loading"]["volume_change"]
    located /= scene["cycle"]["steps"]
    for a, b in zip(taken["jumps"], solved["jumps"], strict=True):
        assert a["phase"] == b["phase"]
        assert a["control"] == pytest.approx(b["control"], abs=located)
        assert a["from_pressure"] == pytest.approx(b["from_pressure"], rel=2e-3)
        assert a["to_pressure"] == pytest.approx(b["to_pressure"], rel=2e-3)
    # W from the stored energies: the end states and the snaps' releases (1e-6); the
    # trapezoidal rule also sees every unloading state: a state taken from another branch,
    # skipped or out of order moves it by far more than its error (2e-3, as for W_in above).
    for key in ("W_in_mJ", "W_out_mJ"):
        assert taken[key] == pytest.approx(solved[key], rel=1e-6), key
    assert taken["W_out_trapezoid_mJ"] == pytest.approx(solved["W_out_trapezoid_mJ"], rel=2e-3)
    # Volume control: the unloading's volume never rises (a snap keeps it).
    assert np.all(np.diff(ds["volume_unloading_volume"].values) <= 1e-9)
    # The states taken are the loading's own records, in the loading's order reversed, each
    # run contiguous (a run after a landing starts one state past the one stepped to); the
    # unloading ends at the rest record.
    loading = ds["volume_loading_position"].values.astype(int)
    unloading = ds["volume_unloading_position"].values.astype(int)
    order = {int(p): k for k, p in enumerate(loading)}
    runs = np.diff([order[int(p)] for p in unloading if int(p) in order])
    assert np.all(runs < 0)
    assert np.count_nonzero(runs == -1) >= taken["retraced_states"] - 2
    assert unloading[-1] == loading[0] == 0


def _inflate(variant: str, mirror: bool, volumes) -> dict:
    """The eccentric thick dome of SMALL (s = 2) inflated under volume control to ``volumes``."""
    from workbench.actuator import ActuatorModel
    from workbench.cavity import VolumeControl

    overrides = [
        *DEVICE,
        "geometry.s=2.0",
        f"model.variant={variant}",
        f"mesh.mirror={str(mirror).lower()}",
    ]
    settings = ActuatorSettings.from_scene(
        load_scene("studies/scenes/eccentric_dome.toml", overrides)
    )
    model = ActuatorModel(MPI.COMM_WORLD, settings)
    pb = model.problem
    v0 = model.rest_volume
    pressure, tip = [], []
    for dv in volumes:
        pb.control = VolumeControl(target=v0 + dv)
        assert pb.solve().converged
        pressure.append(pb.cavity_pressure())
        tip.append(model.pillar()[0])
    return {"v0": v0, "pressure": np.array(pressure), "tip": np.array(tip), "model": model}


def test_half_model_equals_the_mirrored_full_model_on_the_symmetric_branch():
    # The full model meshed as the half mesh plus its mirror image (mesh.mirror) is the half
    # model's discretisation doubled: on a branch that keeps the mirror symmetry both give the
    # same cavity pressure to solver tolerance and the same pillar tip, which stays in the
    # mirror plane, for the eccentric dome (s = 2). Measured (8.2k / 15.9k dofs): pressures
    # equal to 6e-13 relative, tips to 2e-14 mm, tip |y| 5e-15 mm; tolerances 1e-9. The freely
    # meshed full model (mesh.mirror = false, 14.6k dofs) agrees only to its discretisation
    # error (measured 0.09-0.26 %, bound 1 %) and its tip leaves the plane (2e-5 mm, bound
    # > 1e-6): the unsymmetric mesh is an imperfection.
    volumes = [1.0, 2.0, 4.0, 6.0]
    half = _inflate("half", True, volumes)
    mirrored = _inflate("full", True, volumes)
    free = _inflate("full", False, volumes)
    assert mirrored["v0"] == pytest.approx(half["v0"], rel=1e-12)
    assert np.all(half["pressure"] > 0) and np.all(np.diff(half["pressure"]) > 0)
    np.testing.assert_allclose(mirrored["pressure"], half["pressure"], rtol=1e-9)
    np.testing.assert_allclose(mirrored["tip"], half["tip"], atol=1e-9)
    assert np.max(np.abs(mirrored["tip"][:, 1])) < 1e-9
    np.testing.assert_allclose(free["pressure"], half["pressure"], rtol=1e-2)
    assert np.max(np.abs(free["tip"][:, 1])) > 1e-6


@pytest.mark.mpi
def test_mirror_map_carries_states_between_the_half_and_the_full_model(mirror_map_check):
    # The mirror follower's map (workbench.mirror), on 1 rank and under mpirun -n 2 (the two
    # models partitioned independently): the half state extended by the mirror is the full
    # model's solution, the full state restricted to y >= 0 is the half model's, and the
    # symmetric state has no antisymmetric part, all to solver tolerance (measured 6e-14 mm;
    # bound 1e-10 mm, the largest displacement is 0.2 mm); a bump of 1e-3 mm on y < 0 is an
    # antisymmetric part of 0.5e-3 mm, to round-off.
    from workbench.mirror import owned_dof_coordinates

    half, mirrored = _inflate("half", True, [4.0]), _inflate("full", True, [4.0])
    pb_half, pb_full = half["model"].problem, mirrored["model"].problem
    mirror_map, x_full = mirror_map_check(pb_half, pb_full, 1e-10, 1e-10, 0.1)
    n = pb_full.system.n_owned
    coords, kind = owned_dof_coordinates(pb_full)
    bump = np.zeros_like(x_full)
    bump[:n][(coords[:, 1] < -1e-6) & (kind < 3)] = 1e-3  # displacement entries on y < 0
    assert mirror_map.asymmetry(x_full + bump) == pytest.approx(0.5e-3, rel=1e-12)
    # The stuck relaxation's diagnosis (workbench.relaxation): a 1e-2 mm move of the
    # displacement entries within 0.3 mm of the dome's outermost node is found there, with
    # the number of entries that moved.
    from workbench.relaxation import _localisation

    comm = MPI.COMM_WORLD
    disp = kind < 3
    local = coords[np.argmax(np.where(disp, coords[:, 0], -np.inf))] if n else None
    where = max((c for c in comm.allgather(local) if c is not None), key=lambda c: c[0])
    near = disp & (np.linalg.norm(coords - where, axis=1) < 0.3)
    move = np.zeros_like(x_full)
    move[:n][near] = 1e-2
    text = _localisation(pb_full, x_full, x_full + move)
    found = np.array([float(v) for v in text.split(" at (")[1].split(")")[0].split(",")])
    assert np.linalg.norm(found - where) < 0.3 + 0.01  # coordinates printed to 0.01 mm
    assert "move 0.01 mm at" in text and "(localised:" in text
    assert f" {comm.allreduce(int(near.sum()))} of {comm.allreduce(int(disp.sum()))} " in text


def test_mirror_follower_hands_the_cycle_to_the_full_model_and_back(monkeypatch):
    # The hand-over mechanics of stability.mirror = "follow" on the thick eccentric dome
    # (s = 2) along its smooth, mirror-symmetric branch, with the loss of symmetry forced at
    # V - V0 >= 2 mm^3 of 4 (a real one is dearer: the reference dome's, README): the half state is
    # extended to the mirrored full model, which steps the rest of the loading; the unloading
    # starts on a symmetric state, so it goes back to the half model. On a symmetric branch
    # both models are one discretisation, so the cycle must be the half model's own: W_in from
    # the stored energies equal to solver tolerance (1e-8 relative; the full model's energy
    # is the whole dome's, the half's twice its half), the full model's states stable in the
    # half model's count (its negative pivots shifted to the half's offset), back at rest.
    from workbench.mirror import MirrorFollower

    overrides = [*DEVICE, "geometry.s=2.0", "loading.volume_change=4.0"]
    scene = load_scene("studies/scenes/eccentric_dome.toml", overrides)
    half_only = trace(MPI.COMM_WORLD, ActuatorSettings.from_scene(scene), show_progress=False)

    def forced(self, index):
        v = self.records[index]["cavity_volume"] - self.records[0]["cavity_volume"]
        return v >= 2.0 and not self.handovers

    monkeypatch.setattr(MirrorFollower, "breaks_at", forced)
    scene = load_scene(
        "studies/scenes/eccentric_dome.toml", [*overrides, "stability.mirror=follow"]
    )
    followed = trace(MPI.COMM_WORLD, ActuatorSettings.from_scene(scene), show_progress=False)
    assert half_only["status"] == followed["status"] == "complete"
    a = followed["arrays"]
    verdict = followed["mirror_symmetry"]
    assert [h["to"] for h in verdict["handovers"]] == ["full", "half"]
    full_states = np.nonzero(a["full_model"])[0]
    assert len(full_states) >= 2 and verdict["full_model_states"] == len(full_states)
    # the full model takes over from the last state before the forced loss (V - V0 < 2)
    handover = verdict["handovers"][0]["state"]
    assert a["cavity_volume"][handover] - a["cavity_volume"][0] < 2.0
    assert full_states[0] == handover + 2  # the state that "broke" is recorded, then left
    assert followed["dofs_full_model"] > 1.9 * followed["dofs"]
    cycle, reference = followed["cycles"]["volume"], half_only["cycles"]["volume"]
    assert len(cycle.jumps) == len(reference.jumps) == 0
    assert cycle.work_in == pytest.approx(reference.work_in, rel=1e-8)
    assert cycle.work_out == pytest.approx(reference.work_out, rel=1e-8)
    positions = np.concatenate([cycle.loading_positions, cycle.unloading_positions]).astype(int)
    assert np.all(followed["stability"]["unstable"]["volume"][positions] == 0)
    assert cycle.unloading_volume[-1] == pytest.approx(cycle.loading_volume[0], rel=1e-10)


@pytest.mark.mpi
def test_min_principal_stretch_of_homogeneous_and_graded_deformations():
    # The shell's smallest principal stretch (the crease indicator, workbench.actuator), on 1
    # rank and under mpirun -n 2: 1 at rest; for u = (A - I) X with A = R diag(0.7, 1, 1/0.7)
    # (a rotation after a plane-strain stretch; P2 holds it exactly) 0.7 at every point; for
    # the graded stretch u_x = a x^2 / 2 (lambda_x = 1 + a x) 1 + a x_min at the shell's
    # smallest x (off the clamp), which is where it is reported. Bounds 1e-10 (round-off)
    # and, for the graded field, 5e-4: x^2 is not in the curved cells' isoparametric P2
    # space (measured 1.3e-4).
    from workbench.actuator import CREASE_STRETCH, ActuatorModel, compression_note

    settings = ActuatorSettings.from_scene(
        load_scene("studies/scenes/eccentric_dome.toml", [*DEVICE, "geometry.s=2.0"])
    )
    model = ActuatorModel(MPI.COMM_WORLD, settings)
    lam, _ = model.min_principal_stretch()
    assert lam == pytest.approx(1.0, abs=1e-12)

    def set_displacement(f):
        model.u.interpolate(f)
        pb = model.problem
        pb.state.x.array[model._u_map] = model.u.x.array
        pb.state.x.scatter_forward()

    c, s_ = np.cos(0.4), np.sin(0.4)
    A = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]) @ np.diag([0.7, 1.0, 1 / 0.7])
    set_displacement(lambda X: (A - np.eye(3)) @ X)
    lam, _ = model.min_principal_stretch()
    assert lam == pytest.approx(0.7, abs=1e-10)

    a = 0.08
    set_displacement(lambda X: np.vstack([a * X[0] ** 2 / 2, 0 * X[1], 0 * X[2]]))
    lam, where = model.min_principal_stretch()
    x_min = MPI.COMM_WORLD.allreduce(float(model._stretch_X[..., 0].min()), op=MPI.MIN)
    # the cells at the clamp (z = 0) are left out: every point lies below the clamp plane
    z_max = MPI.COMM_WORLD.allreduce(float(model._stretch_X[..., 2].max()), op=MPI.MAX)
    assert z_max < -0.1 and -5.2 < x_min < -4.5
    assert lam == pytest.approx(1 + a * x_min, abs=5e-4)
    assert where[0] == pytest.approx(x_min, abs=1e-12)
    record = {
        "min_principal_stretch": lam,
        **{f"min_stretch_{k}": v for k, v in zip("xyz", where, strict=True)},
    }
    assert lam < CREASE_STRETCH and "below the plane-strain crease threshold" in compression_note(
        record
    )


@pytest.mark.mpi
def test_the_error_estimate_is_richardson_on_its_coarse_run_on_one_or_two_groups(tmp_path):
    # fidelity.error_estimate: a second cycle at mesh.size x coarse_factor, capped at the
    # coarsest mesh (2.5 t = 1.0 here), Richardson of order 2 into summary.json. On 1 rank the
    # two cycles run one after the other; under mpirun -n 2 at the same time, the fine one on
    # rank 0 and the coarse one on rank 1 (coarse.log). Either way the estimate is
    # |Q_h - Q_rh| / (r^2 - 1) with r = 1.0 / 0.7, and the coarse QoIs equal those of the
    # coarse scene run by itself on all ranks (1 vs 2 ranks: to solver tolerance, 1e-7).
    from dataclasses import replace

    from workbench.actuator import QOI_KEYS, device_qois

    comm = MPI.COMM_WORLD
    overrides = [
        *[o for o in DEVICE if not o.startswith(("mesh.size", "loading.volume_change"))],
        "mesh.size=0.7",
        "loading.volume_change=4.0",  # before the fold at 11.3 mm^3: a smooth, cheap cycle
        "cycle.steps=4",
        "fidelity.error_estimate=true",
    ]
    scene = load_scene("studies/scenes/eccentric_dome.toml", overrides)
    out = comm.bcast(tmp_path if comm.rank == 0 else None)  # rank 0's folder on every rank
    assert run_scene(scene, out, comm, progress=False) == 0
    summary = json.loads((out / "summary.json").read_text())
    run = summary["error_estimate_run"]
    assert run["status"] == "complete" and run["ranks"] == 1 and summary["ranks"] == 1
    assert (out / "coarse.log").exists() == (comm.size > 1)
    q = summary["devices"]["volume"]
    r = 1.0 / 0.7
    for key in QOI_KEYS:
        if q[key] is not None:
            expected = abs(q[key] - q["coarse"][key]) / (r**2 - 1.0)
            assert summary["error_estimate"][key] == pytest.approx(expected, rel=1e-12, abs=1e-15)
    assert summary["error_estimate"]["W_in_mJ"] > 0.0  # the meshes differ: a nonzero estimate
    settings = ActuatorSettings.from_scene(scene)
    coarse = trace(
        comm, replace(settings, mesh=replace(settings.mesh, size=1.0)), show_progress=False
    )
    alone = device_qois(coarse, "volume")
    for key in ("W_in_mJ", "W_out_mJ", "tip_extent_x_mm", "tip_extent_y_mm"):
        assert q["coarse"][key] == pytest.approx(alone[key], rel=1e-7)

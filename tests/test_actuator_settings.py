"""Scene validation of the actuator: every bad key or value is named before any meshing."""

import numpy as np
import pytest

from workbench.actuator import ActuatorSettings
from workbench.commands.run import load_scene
from workbench.config import SettingsError

SCENE = "studies/scenes/eccentric_dome.toml"


def test_reference_scene_resolves():
    s = ActuatorSettings.from_scene(load_scene(SCENE))
    assert s.geometry.s == 2.0
    assert (s.jacobian_reuse, s.max_jacobians, s.anderson_depth) == (0.5, 5, 3)
    assert s.material.mu == pytest.approx(0.68)
    assert s.variant in ("half", "full")


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("geometry.s=9.0", "geometry.s"),
        ("geometry.t=-0.2", "geometry.t"),
        ("material.mu=0", "material.mu"),
        ("model.variant='quarter'", "model.variant"),
        ("model.formulation='hybrid'", "model.formulation"),
        ("model.pressure_element='P2'", "formulation.pressure_element"),
        ("loading.volume_change=-5", "loading.volume_change"),
        ("loading.devices=['syringe']", "loading.devices"),
        ("mesh.order=3", "mesh.order"),
        ("branching.amplitude=-1.0", "branching.amplitude"),
        ("branching.bisections=50", "branching.bisections"),
        ("loading.method='arc'", "loading.method"),
        ("cycle.steps=0", "cycle.steps"),
        ("cycle.min_step=0.9", "cycle.min_step"),
        ("snap.max_move=-1.0", "snap.max_move"),
        ("snap.momentum=1.0", "snap.momentum"),
        ("snap.speed=1.0", "snap.speed"),
        ("snap.min_shift=-1.0", "snap.min_shift"),
        ("snap.initial_shift=1000.0", "snap.initial_shift"),
        ("snap.metric='l2'", "snap.metric"),
        ("snap.fold_kick=0.0", "snap.fold_kick = 0.0 is outside the valid range"),
        ("snap.fold_overshoot=0.6", "snap.fold_overshoot = 0.6 is outside the valid range"),
        ("cycle.retrace=1", "cycle.retrace must be true or false"),
        ("material.split='flory'", "material.split"),
        ("stability.mirror='always'", "stability.mirror"),
        ("stability.mirror_stride=0", "stability.mirror_stride = 0 is outside the valid range"),
        ("solver.anderson_depth=50", "solver.anderson_depth = 50 is outside the valid range"),
    ],
)
def test_bad_values_are_named(override, message):
    with pytest.raises(SettingsError, match=message.replace(".", r"\.")):
        ActuatorSettings.from_scene(load_scene(SCENE, [override]))


def test_optional_settings_have_their_defaults_and_can_be_set():
    # Keys the reference scene does not list (its hash, and the stored sweep points' folders,
    # stay as they are): their defaults, and --set reaches them.
    s = ActuatorSettings.from_scene(load_scene(SCENE))
    assert s.cycle.relaxation.fold_kick == 0.1
    assert s.cycle.relaxation.fold_overshoot == 0.1
    assert s.cycle.retrace is True
    assert s.mirror_stride == 2
    s = ActuatorSettings.from_scene(
        load_scene(
            SCENE,
            [
                "snap.fold_kick=0.05",
                "snap.fold_overshoot=0.0",
                "cycle.retrace=false",
                "stability.mirror_stride=1",
            ],
        )
    )
    assert s.cycle.relaxation.fold_kick == 0.05
    assert s.cycle.relaxation.fold_overshoot == 0.0
    assert s.cycle.retrace is False
    assert s.mirror_stride == 1


def test_device_method_and_branching_need_the_inertia_count():
    with pytest.raises(SettingsError, match="loading.method = 'device' needs stability.inertia"):
        ActuatorSettings.from_scene(
            load_scene(SCENE, ["loading.method='device'", "stability.inertia=false"])
        )
    with pytest.raises(SettingsError, match="branching.enabled = true needs stability.inertia"):
        ActuatorSettings.from_scene(
            load_scene(SCENE, ["loading.method='path'", "stability.inertia=false"])
        )


def test_mirror_follower_needs_the_device_method():
    with pytest.raises(SettingsError, match="stability.mirror = 'follow' needs loading.method"):
        ActuatorSettings.from_scene(
            load_scene(SCENE, ["loading.method='path'", "stability.mirror='follow'"])
        )
    settings = ActuatorSettings.from_scene(load_scene(SCENE, ["stability.mirror='follow'"]))
    assert settings.mirror_follow and settings.mirror_check


def test_unknown_keys_are_named():
    with pytest.raises(SettingsError, match="geometry.thickness"):
        load_scene(SCENE, ["geometry.thickness=0.3"])
    scene = load_scene(SCENE)
    scene["loading"]["flux"] = 0.4
    with pytest.raises(SettingsError, match="flux"):
        ActuatorSettings.from_scene(scene)


def test_any_petsc_option_can_be_set_from_the_command_line():
    scene = load_scene(SCENE, ["solver.petsc.mat_mumps_icntl_24=0", "solver.petsc.snes_max_it=9"])
    assert scene["solver"]["petsc"] == {
        "snes_max_it": 9,
        "snes_linesearch_type": "basic",  # from the scene file
        "mat_mumps_icntl_24": 0,
    }
    with pytest.raises(SettingsError, match="solver.typo"):
        load_scene(SCENE, ["solver.typo.x=1"])


def test_snaps_in_a_row_count_only_snaps_close_to_the_one_before():
    # cycle.max_snaps bounds a creeping cycle (snaps one after the other, 2 min_step apart),
    # not a dome that snaps often: the thin concentric dome's measured snaps (t = 0.15, mesh
    # 0.5, V - V0 in mm^3, largest step 220 / 24) never make a row; 8 creeping snaps make 8.
    from workbench.device_cycle import snap_streak

    max_step = 220.0 / 24
    measured = [3.9, 19.95, 91.9, 125.9, 179.7, 189.0, 178.6, 153.6, 119.8, 27.77, 4.78]
    streak = (0, None)
    for c in measured:
        streak = snap_streak(streak, c, max_step)
        assert streak == (1, c)
    creeping = 120.0 + 2e-3 * max_step * np.arange(8)
    streak = (0, None)
    for c in creeping:
        streak = snap_streak(streak, c, max_step)
    assert streak == (8, creeping[-1])
    # one step away still continues the row, farther starts a new one
    assert snap_streak((3, 10.0), 10.0 + max_step, max_step)[0] == 4
    assert snap_streak((3, 10.0), 10.0 + 1.01 * max_step, max_step)[0] == 1

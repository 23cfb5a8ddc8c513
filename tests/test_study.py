"""Study files: expansion into points, derived settings, hashing, and clear errors."""

import pytest

from workbench.config import SettingsError
from workbench.study import axis_values, evaluate_expression, load_study, scene_hash

SCENE = "../../studies/scenes/eccentric_dome.toml"


def write_study(tmp_path, body: str, scene: str | None = None):
    from pathlib import Path

    scene = scene or str((Path(__file__).parent / "data" / SCENE).resolve())
    path = tmp_path / "study.toml"
    path.write_text(f'[study]\nscene = "{scene}"\n' + body)
    return path


def test_product_expands_in_file_order_with_ranges(tmp_path):
    path = write_study(
        tmp_path,
        '[axes]\n"geometry.s" = {start = 0.0, stop = 2.0, num = 3}\n'
        '"geometry.t" = {start = 0.2, stop = 0.3, step = 0.05}\n',
    )
    study = load_study(path)
    assert study.shape == (3, 3)
    points = study.points()
    assert [p.values["geometry.s"] for p in points[:4]] == [0.0, 0.0, 0.0, 1.0]
    assert [p.values["geometry.t"] for p in points[:3]] == pytest.approx([0.2, 0.25, 0.3])
    assert points[4].scene["geometry"]["s"] == 1.0
    assert points[4].scene["geometry"]["t"] == pytest.approx(0.25)
    # Every point has its own folder name; the same scene always hashes to the same name.
    assert len({p.point_id for p in points}) == 9
    assert scene_hash(points[4].scene) == points[4].point_id


def test_zip_pairs_axes_and_derived_settings_follow_each_point(tmp_path):
    path = write_study(
        tmp_path,
        'combine = "zip"\n'
        '[study.derived]\n"mesh.size" = "min(0.5, 2.5 * geometry.t)"\n'
        '[axes]\n"geometry.s" = [0.0, 1.0, 2.0]\n"geometry.t" = [0.15, 0.2, 0.3]\n',
    )
    study = load_study(path)
    assert study.shape == (3,)
    points = study.points()
    assert [(p.values["geometry.s"], p.values["geometry.t"]) for p in points] == [
        (0.0, 0.15),
        (1.0, 0.2),
        (2.0, 0.3),
    ]
    assert [p.scene["mesh"]["size"] for p in points] == pytest.approx([0.375, 0.5, 0.5])
    assert all(p.invalid is None for p in points)


def test_points_outside_the_geometry_range_are_kept_as_invalid_with_the_reason(tmp_path):
    path = write_study(tmp_path, '[axes]\n"geometry.s" = [0.0, 3.4]\n')
    points = load_study(path).points()
    assert points[0].invalid is None
    assert "geometry.s = 3.4" in points[1].invalid and "valid range" in points[1].invalid


@pytest.mark.parametrize(
    "body, message",
    [
        ('bogus = 1\n[axes]\n"geometry.s" = [0.0]\n', "unknown key(s) ['bogus'] in [study]"),
        ('[axes]\n"geometry.s" = []\n', "axes.geometry.s is empty"),
        ('[axes]\n"geometry.s" = {start = 0.0, stop = 1.0, num = 0}\n', "empty axis"),
        ('[axes]\n"model.variant" = [1.0, 2.0]\n', "only numeric settings can be swept"),
        ('[axes]\n"geometry.nope" = [1.0]\n', "unknown setting 'geometry.nope'"),
        ('[axes]\n"geometry.s" = [0.0, "a"]\n', "'a' is not a number"),
        ('[axes]\n"geometry.s" = {start = 1.0, stop = 0.0, num = 2}\n', "below start"),
        ("[axes]\n", "[axes] is empty"),
        (
            'combine = "zip"\n[axes]\n"geometry.s" = [0.0, 1.0]\n"geometry.t" = [0.2]\n',
            "axes of equal length",
        ),
        (
            '[study.derived]\n"mesh.size" = "__import__(\'os\')"\n[axes]\n"geometry.s" = [0.0]\n',
            "is not allowed",
        ),
        ('qois = ["speed"]\n[axes]\n"geometry.s" = [0.0]\n', "'speed' is not a QoI"),
        ('[study.set]\n"mesh.sise" = 0.4\n[axes]\n"geometry.s" = [0.0]\n', "study.set"),
        (
            '[study.refine]\nset = {"mesh.sise" = 0.35}\n[axes]\n"geometry.s" = [0.0]\n',
            "study.refine.set: unknown setting 'mesh.sise'",
        ),
        ('[study.refine]\nwhen = ["x"]\n[axes]\n"geometry.s" = [0.0]\n', "refine.set is empty"),
        (
            '[study.refine]\nwhen = "did not land"\nset = {"mesh.size" = 0.35}\n'
            '[axes]\n"geometry.s" = [0.0]\n',
            "study.refine.when = 'did not land' must be a non-empty list",
        ),
        (
            '[study.refine]\nif = ["x"]\nset = {"mesh.size" = 0.35}\n'
            '[axes]\n"geometry.s" = [0.0]\n',
            "unknown key(s) ['if'] in [study.refine]",
        ),
        (
            '[study.refine]\nmin_stretch = 1.5\nset = {"mesh.size" = 0.35}\n'
            '[axes]\n"geometry.s" = [0.0]\n',
            "study.refine.min_stretch = 1.5 is outside the valid range (0.0, 1.0]",
        ),
        (
            '[study.refine]\nmin_stretch = "0.5"\nset = {"mesh.size" = 0.35}\n'
            '[axes]\n"geometry.s" = [0.0]\n',
            "study.refine.min_stretch must be a number in (0.0, 1.0]",
        ),
    ],
)
def test_bad_study_files_are_rejected_naming_the_problem(tmp_path, body, message):
    with pytest.raises(SettingsError) as err:
        load_study(write_study(tmp_path, body))
    assert message in str(err.value)


def test_optional_settings_can_be_axes_and_refined(tmp_path):
    # An optional setting (workbench.config.OPTIONAL_SETTINGS) need not be in the base scene to
    # be an axis, a derived or a refined setting: each point's scene gets it, validated as a
    # --set would be (snap.fold_kick must be in (0, 10] mm).
    body = (
        '[study.refine]\nset = {"model.thickness_points" = 4}\n'
        '[axes]\n"snap.fold_kick" = [0.05, 0.2, 20.0]\n'
    )
    study = load_study(write_study(tmp_path, body))
    points = study.points()
    assert "fold_kick" not in study.base_scene["snap"]
    assert [p.scene["snap"]["fold_kick"] for p in points] == [0.05, 0.2, 20.0]
    assert points[0].refined_scene["model"]["thickness_points"] == 4
    assert len({p.point_id for p in points}) == 3
    assert points[0].invalid is None
    assert "snap.fold_kick = 20.0" in points[2].invalid
    derived = '[study.derived]\n"snap.fold_kick" = "0.5 * geometry.t"\n'
    derived += '[axes]\n"geometry.t" = [0.2]\n'
    point = load_study(write_study(tmp_path, derived)).points()[0]
    assert point.scene["snap"]["fold_kick"] == pytest.approx(0.1)
    # Their types hold: an integer setting takes integers, a text setting is no axis.
    with pytest.raises(SettingsError, match=r"\[1\.5\] are not integers"):
        load_study(write_study(tmp_path, '[axes]\n"model.thickness_points" = [2, 1.5]\n'))
    with pytest.raises(SettingsError, match="geometry.clamp takes str values"):
        load_study(write_study(tmp_path, '[axes]\n"geometry.clamp" = [1.0]\n'))


def test_axis_values_and_expressions():
    assert axis_values("x", {"start": 0.0, "stop": 1.0, "num": 5}) == [0, 0.25, 0.5, 0.75, 1.0]
    assert axis_values("x", {"start": 1.0, "stop": 1.0, "num": 1}) == [1.0]
    scene = {"geometry": {"t": 0.3}}
    assert evaluate_expression("max(0.25, 0.75 * geometry.t)", scene, "k") == pytest.approx(0.25)
    assert evaluate_expression("-geometry.t ** 2 / 3", scene, "k") == pytest.approx(-0.03)
    with pytest.raises(SettingsError, match="geometry.q"):
        evaluate_expression("geometry.q", scene, "k")


def test_refine_keeps_the_point_and_validates_the_refined_scene(tmp_path):
    # [study.refine] does not change a point's scene or id (its folder); the refined scene is
    # the point's with the refine settings; a refined scene that fails validation is an error
    # naming the point, before anything runs.
    body = '[axes]\n"geometry.s" = [0.0, 1.0]\n'
    plain = load_study(write_study(tmp_path, body)).points()
    refine = '[study.refine]\nwhen = ["did not land"]\nset = {"mesh.size" = 0.35}\n'
    study = load_study(write_study(tmp_path, refine + body))
    points = study.points()
    assert [p.point_id for p in points] == [p.point_id for p in plain]
    assert all(p.refined_scene["mesh"]["size"] == 0.35 for p in points)
    assert points[0].scene["mesh"] == plain[0].scene["mesh"]
    assert study.refines("volume loading: the snap did not land (...)")
    assert not study.refines("volume unloading: more than 6 snaps")
    # With min_stretch: a failure compressed below it is not refined (its stretch known),
    # one at or above it, or whose stretch is not known, is.
    assert study.refine_min_stretch is None and study.refines("did not land", 0.1)
    bounded = load_study(write_study(tmp_path, refine + "min_stretch = 0.5\n" + body))
    assert bounded.refine_min_stretch == 0.5
    assert not bounded.refines("the snap did not land", 0.499)
    assert "0.499, is below study.refine.min_stretch = 0.5" in bounded.too_compressed_note(0.499)
    assert bounded.refines("the snap did not land", 0.5)
    assert bounded.refines("the snap did not land", None)
    assert bounded.too_compressed_note(0.6) is None
    assert not bounded.refines("more than 6 snaps", 0.9)
    bad = load_study(write_study(tmp_path, refine.replace("0.35", "-1.0") + body))
    with pytest.raises(SettingsError, match=r"study\.refine at \{'geometry\.s': 0\.0\}"):
        bad.points()


@pytest.mark.parametrize(
    ("overrides", "measured_s"),
    [
        # Session 30, this 2-core machine, 1 rank beside another run (as a sweep's two
        # groups), the volume cycle, mirror probe off (the model's coefficient comes from the
        # first, the shell's factor from the last; the others are its predictions: 147.7 s
        # predicted -1 %, 210.0 s -10 %).
        (["mesh.size=0.5"], 99.4),
        (["mesh.size=0.4"], 147.7),
        (["mesh.size=0.35"], 210.0),
        (["mesh.size=0.5", "model.formulation='shell'"], 36.4),
    ],
)
def test_the_cost_model_predicts_measured_cycle_times(overrides, measured_s):
    # The dry run's and the ETA's estimate before any point of a sweep has finished, against
    # measured wall times of the reference scene's cycle: within 15 % (the runs' own spread
    # beside other jobs is ~15 %).
    from workbench.commands.run import load_scene
    from workbench.study import estimate_cost

    scene = load_scene("studies/scenes/eccentric_dome.toml", [*overrides, "stability.mirror=false"])
    assert estimate_cost(scene) == pytest.approx(measured_s, rel=0.15)
    # The mirror probe (a second LDL^T at every second state) makes a point dearer.
    with_probe = load_scene("studies/scenes/eccentric_dome.toml", overrides)
    assert estimate_cost(with_probe) > 1.1 * estimate_cost(scene)

"""The actuator benchmark takes a rung from a finished run only if it is that rung's scene."""

import json

import numpy as np
import pytest
import xarray as xr

from benchmarks.actuator import FIDELITIES, report, resolved_scene, row_from_run
from workbench.actuator import QOI_KEYS


def fake_run(folder, scene: dict) -> None:
    """A run folder as `workbench run` leaves it (the parts the benchmark reads)."""
    folder.mkdir()
    ds = xr.Dataset(
        {"jacobians": ("step", np.array([0, 3, 4]))}, attrs={"scene": json.dumps(scene)}
    )
    ds.to_netcdf(folder / "results.nc", engine="h5netcdf")
    summary = {k: 1.0 for k in QOI_KEYS}
    summary.update(
        ranks=1, dofs=10, cells=2, steps=3, newton_iterations=9, wall_time_s=5.0,
        time_mesh_s=1.0, time_path_s=3.0, time_jacobian_s=1.0, time_linear_solve_s=1.0,
        time_stability_s=0.5, status="complete",
        snap_events=[{"relaxation_wall_time_s": 0.25}, {"relaxation_wall_time_s": 0.5}],
    )  # fmt: skip
    (folder / "summary.json").write_text(json.dumps(summary))


def test_the_default_fidelity_is_the_cheapest_rung_within_tolerance_of_the_same_dome(
    monkeypatch, tmp_path
):
    # a rung that changes the dome (here the clamp) is never the default, however cheap
    from mpi4py import MPI

    import benchmarks.common

    monkeypatch.setattr(benchmarks.common, "RESULTS", tmp_path)

    def row(label, overrides, wall, scale):
        qois = {k: scale for k in QOI_KEYS}
        return {"label": label, "overrides": overrides, "status": "complete",
                "wall_time_s": wall, **qois}  # fmt: skip

    rows = [
        row("coarse", ["mesh.size=0.5"], 100.0, 1.03),  # 3 % off
        row("normal clamp", ["mesh.size=0.5", "geometry.clamp=normal"], 50.0, 1.01),
        row("medium", ["mesh.size=0.35"], 300.0, 1.01),
        row("fine", ["mesh.size=0.25"], 900.0, 1.0),
    ]
    out = report(MPI.COMM_SELF, rows, "actuator-test", {})
    assert out["default_fidelity"] == "medium"


def test_a_rung_is_taken_from_a_run_of_its_own_scene(tmp_path):
    label, overrides = FIDELITIES[0]
    fake_run(tmp_path / "run", resolved_scene(overrides))
    row = row_from_run(label, overrides, tmp_path / "run")
    assert row["jacobians"] == 7 and row["snaps"] == 2
    assert row["time_snaps_s"] == pytest.approx(0.75)
    assert row["states"] == 3 and row["status"] == "complete"


def test_a_run_of_another_scene_is_refused_naming_the_keys(tmp_path):
    label, overrides = FIDELITIES[0]
    scene = resolved_scene(overrides)
    scene["mesh"]["layers"] = 2
    scene["material"]["split"] = "isochoric"
    fake_run(tmp_path / "run", scene)
    with pytest.raises(ValueError, match=r"material\.split, mesh\.layers differ"):
        row_from_run(label, overrides, tmp_path / "run")


def test_a_shell_on_the_same_mesh_factorises_in_a_fraction_of_the_solid_flops():
    """The shell proposal's measurement (README): 0.112x / 0.189x the solid's flops at 0.5 mm."""
    from mpi4py import MPI

    from benchmarks.factorisation import measure

    solid, shell5, shell6 = measure(MPI.COMM_SELF, 0.5)
    assert solid["unknowns"] == pytest.approx(23003, rel=0.02)  # the actuator rung's dofs
    assert 3.0 < solid["gflop"] < 4.0
    assert 0.08 < shell5["gflop_vs_solid"] < 0.15  # 5 unknowns per P2 node
    assert 0.14 < shell6["gflop_vs_solid"] < 0.25  # 6 unknowns per P2 node
    assert shell5["factor_entries"] < 0.3 * solid["factor_entries"]


def test_the_scene_runs_at_the_stored_ladders_default_fidelity(monkeypatch, tmp_path):
    # The reference scene's fidelity (and make demo's) is the rung the stored ladder
    # (benchmarks/results/actuator.json) picks by the 2 % rule: the scene resolved with the
    # rung's overrides is the scene itself (since session 19 mesh 0.4; 0.35 before).
    from pathlib import Path

    from mpi4py import MPI

    import benchmarks.common
    from benchmarks.actuator import COMMON, SCENE
    from workbench.commands.run import load_scene

    monkeypatch.setattr(benchmarks.common, "RESULTS", tmp_path)  # report() writes its JSON

    stored = json.loads(
        (Path(__file__).resolve().parents[1] / "benchmarks/results/actuator.json").read_text()
    )
    # the stored choice is the rule's on the stored rows (report() picks it again)
    again = report(MPI.COMM_SELF, stored["rows"], "actuator-test", {})
    assert again["default_fidelity"] == stored["default_fidelity"]
    rows = {r["label"]: r for r in stored["rows"]}
    default = rows[stored["default_fidelity"]]
    assert default["max_rel_difference"] <= stored["tolerance"]
    assert resolved_scene(default["overrides"]) == load_scene(SCENE, COMMON)

"""Sweeps: a tiny 2 x 2 study run, redrawn, killed and resumed, with a failing point, on 1 and
2 ranks (``make test`` runs the ``mpi`` tests under ``mpirun -n 2`` too)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from mpi4py import MPI

from workbench.study import load_study
from workbench.sweep import dry_run, run_sweep

TINY = Path(__file__).parent / "data" / "tiny_study.toml"
ROOT = Path(__file__).resolve().parents[1]
# Variables that must agree between runs (everything but times and who ran it).
RESULT_VARS = (
    "W_in_mJ",
    "W_out_mJ",
    "hysteresis_ratio",
    "tip_extent_x_mm",
    "tip_extent_y_mm",
    "min_principal_stretch",
)


def open_study(folder) -> xr.Dataset:
    with xr.open_dataset(Path(folder) / "study.nc", engine="h5netcdf") as ds:
        return ds.load()


def statuses(folder) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(Path(folder).glob("points/*/status.json"))]


@pytest.fixture(scope="module")
def jit_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("jit")


@pytest.fixture(scope="module")
def serial_sweep(tmp_path_factory, jit_dir):
    out = tmp_path_factory.mktemp("sweep")
    counts = run_sweep(load_study(TINY), out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir)
    return out, counts


def test_tiny_sweep_gathers_every_point_into_study_nc(serial_sweep):
    out, counts = serial_sweep
    assert counts == {"ok": 4, "failed": 0, "invalid": 0, "pending": 0}
    ds = open_study(out)
    assert dict(ds.sizes) == {"s": 2, "t": 2}
    assert list(ds["s"].values) == [0.0, 0.5] and list(ds["t"].values) == [0.5, 0.6]
    assert ds["s"].attrs["setting"] == "geometry.s"
    assert (ds["status"].values == "ok").all()
    # Each point's folder holds its scene, results, summary and log; study.nc carries them.
    for st in statuses(out):
        folder = out / "points" / st["point_id"]
        scene = json.loads((folder / "scene.json").read_text())
        assert scene["geometry"]["s"] == st["values"]["geometry.s"]
        assert (folder / "results.nc").exists() and (folder / "workbench.log").exists()
        summary = json.loads((folder / "summary.json").read_text())
        i, j = (
            list(ds["s"].values).index(scene["geometry"]["s"]),
            [0.5, 0.6].index(scene["geometry"]["t"]),
        )
        assert ds["W_in_mJ"].values[i, j] == pytest.approx(summary["W_in_mJ"], rel=1e-12)
        assert ds["dofs"].values[i, j] == summary["dofs"]
        lam = summary["compression"]["min_principal_stretch"]
        assert ds["min_principal_stretch"].values[i, j] == pytest.approx(lam, rel=1e-12)
    # The compression indicator: the inflated thick caps compress their shell somewhat (the
    # measured smallest stretch 0.8-0.9), far from the crease threshold, which none reaches.
    lam = ds["min_principal_stretch"].values
    assert (lam > 0.7).all() and (lam < 0.99).all()
    assert np.isnan(ds["crease_volume_change"].values).all()
    # No jumps below the snap (12 mm^3 is before it): H = 0 to round-off, the work goes in and
    # comes out; a thicker shell stores more energy for the same volume.
    assert np.abs(ds["hysteresis_ratio"].values).max() < 1e-10
    w = ds["W_in_mJ"].values
    assert (w > 0).all() and (w[:, 1] > w[:, 0]).all()
    assert np.isnan(ds["snap_through_pressure_mbar"].values).all()  # no snap reached
    assert (ds["wall_time_s"].values > 0).all() and (ds["time_path_s"].values > 0).all()


def test_post_redraws_every_figure_from_study_nc_alone(serial_sweep, tmp_path):
    out, _ = serial_sweep
    shutil.copy(out / "study.nc", tmp_path / "study.nc")
    code = subprocess.run(
        [sys.executable, "-m", "workbench", "post", str(tmp_path)], cwd=ROOT, capture_output=True
    )
    assert code.returncode == 0, code.stderr.decode()
    maps = sorted(p.name for p in (tmp_path / "figures").glob("map_*.png"))
    assert "map_W_in_mJ.png" in maps and "map_hysteresis_ratio.png" in maps
    assert "map_min_principal_stretch.png" in maps
    assert len(list((tmp_path / "figures").glob("lines_*.png"))) == len(maps)


def test_post_draws_a_study_with_a_single_valued_axis_as_lines(serial_sweep, tmp_path):
    # A column of a map (t = 0.5 only): no 2 x 2 grid to draw a map or a contour on (the
    # compression indicator's crease contour raised TypeError on a 5 x 1 study), so every
    # QoI gets its line over s, and no map.
    out, _ = serial_sweep
    column = open_study(out).isel(t=[0])
    assert dict(column.sizes) == {"s": 2, "t": 1}
    column.to_netcdf(tmp_path / "study.nc", engine="h5netcdf")
    code = subprocess.run(
        [sys.executable, "-m", "workbench", "post", str(tmp_path)], cwd=ROOT, capture_output=True
    )
    assert code.returncode == 0, code.stderr.decode()
    assert not list((tmp_path / "figures").glob("map_*.png"))
    lines = sorted(p.name for p in (tmp_path / "figures").glob("lines_*.png"))
    assert "lines_W_in_mJ.png" in lines and "lines_min_principal_stretch.png" in lines


def test_killed_sweep_resumes_running_only_the_missing_points(serial_sweep, tmp_path, jit_dir):
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "workbench", "sweep", str(TINY), "--out", str(out)]
    cmd += ["--no-progress", "--no-post", "--jit-cache", str(jit_dir)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not list(out.glob("points/*/status.json")) and time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # mid-sweep, with the second point in flight
    proc.wait()
    first = statuses(out)
    assert len(first) == 1 and first[0]["status"] == "ok"
    # study.nc is complete and readable right after the kill (written atomically).
    assert set(np.unique(open_study(out)["status"].values)) <= {"ok", "pending"}
    counts = run_sweep(load_study(TINY), out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir)
    assert counts["ok"] == 4
    after = {s["point_id"]: s for s in statuses(out)}
    # The finished point was not run again; the three others (one had been in flight) were.
    assert after[first[0]["point_id"]]["run"] == first[0]["run"]
    assert len({s["run"] for pid, s in after.items() if pid != first[0]["point_id"]}) == 1
    assert all(s["run"] != first[0]["run"] for p, s in after.items() if p != first[0]["point_id"])
    # Same numbers as the uninterrupted sweep.
    ref, res = open_study(serial_sweep[0]), open_study(out)
    for var in RESULT_VARS:
        np.testing.assert_allclose(res[var].values, ref[var].values, rtol=1e-10, atol=1e-14)
    # A third call finds nothing to do.
    again = run_sweep(load_study(TINY), out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir)
    assert again["ok"] == 4 and {s["run"] for s in statuses(out)} == {
        s["run"] for s in after.values()
    }


def test_a_failing_point_is_recorded_and_the_others_complete(tmp_path, jit_dir, monkeypatch):
    # One Newton iteration per solve cannot converge: that point fails at its first volume
    # step; the other (the scene's 15) completes.
    study_file = tmp_path / "fail.toml"
    text = TINY.read_text().replace(
        '"geometry.s" = [0.0, 0.5]\n"geometry.t" = [0.5, 0.6]',
        '"solver.petsc.snes_max_it" = [1, 15]\n"geometry.t" = [0.5]',
    )
    study_file.write_text(text.replace("../../studies", str(ROOT / "studies")))
    out = tmp_path / "sweep"
    counts = run_sweep(
        load_study(study_file), out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir
    )
    assert counts == {"ok": 1, "failed": 1, "invalid": 0, "pending": 0}
    ds = open_study(out)
    assert list(ds["status"].values[:, 0]) == ["failed", "ok"]
    assert "first volume step failed" in ds["reason"].values[0, 0]
    assert np.isnan(ds["W_in_mJ"].values[0, 0]) and ds["W_in_mJ"].values[1, 0] > 0
    # Both points share the geometry: it was meshed once.
    assert len(list((out / ".meshes").glob("*.msh"))) == 1
    failed = next(s for s in statuses(out) if s["status"] == "failed")
    rest = failed["last_good_state"]
    assert rest == {
        "step": 0, "volume_change_mm3": 0.0, "pressure_mbar": 0.0,
        "min_principal_stretch": rest["min_principal_stretch"],
    }  # fmt: skip
    assert abs(rest["min_principal_stretch"] - 1.0) < 1e-12  # the rest state: F = I

    # [study.refine] with min_stretch: a failure compressed below it gets no second attempt,
    # and its reason says why (the point's last good state given a stretch of 0.3 here).
    refine = '[study.refine]\nwhen = ["first volume step failed"]\n'
    refine += 'set = {"solver.petsc.snes_max_it" = 15}\n'
    plain_text = study_file.read_text()
    study_file.write_text(plain_text.replace("[axes]", refine + "min_stretch = 0.5\n\n[axes]"))
    import workbench.sweep

    compressed = {**rest, "min_principal_stretch": 0.3}
    monkeypatch.setattr(workbench.sweep, "_last_good_state", lambda folder: compressed)
    bounded = load_study(study_file)
    counts = run_sweep(
        bounded, out, MPI.COMM_SELF, progress=False, retry_failed=True, jit_cache_dir=jit_dir
    )
    monkeypatch.undo()
    assert counts == {"ok": 1, "failed": 1, "invalid": 0, "pending": 0}
    failed = next(s for s in statuses(out) if s["status"] == "failed")
    assert "first volume step failed" in failed["reason"] and "refined" not in failed
    note = "stretch at the last good state, 0.300, is below study.refine.min_stretch = 0.5"
    assert note in failed["not_refined"] and note not in failed["reason"]
    assert note in str(open_study(out)["reason"].values[0, 0])  # gathered after the reason
    assert not (out / "points" / failed["point_id"] / "base").exists()
    assert "to refine" not in dry_run(bounded, out, 1, 1)

    # The same study with [study.refine] and no min_stretch: the failed point (and only it)
    # gets its second attempt, with 15 Newton iterations: then its scene is the other point's,
    # and so are its results (to round-off); its first attempt is kept in base/, the ok point
    # is not rerun.
    study_file.write_text(plain_text.replace("[axes]", refine + "\n[axes]"))
    assert "to refine" in dry_run(load_study(study_file), out, 1, 1)
    ok_before = next(s for s in statuses(out) if s["status"] == "ok")
    study = load_study(study_file)
    counts = run_sweep(study, out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir)
    assert counts == {"ok": 2, "failed": 0, "invalid": 0, "pending": 0}
    ds = open_study(out)
    assert list(ds["refined"].values[:, 0]) == [1, 0]
    for var in RESULT_VARS:
        a, b = ds[var].values[:, 0]
        assert abs(a - b) <= 1e-9 * abs(b), var
    ok_after = [s for s in statuses(out) if s["point_id"] == ok_before["point_id"]][0]
    assert ok_after["run"] == ok_before["run"]  # not rerun
    refined = next(s for s in statuses(out) if "refined" in s)
    assert refined["refined"]["set"] == {"solver.petsc.snes_max_it": 15}
    assert "first volume step failed" in refined["refined"]["first_reason"]
    folder = out / "points" / refined["point_id"]
    assert json.loads((folder / "base" / "status.json").read_text())["status"] == "failed"
    assert (folder / "base" / "workbench.log").exists()
    # Other refine settings on a finished sweep: a point that failed refined gets the new
    # refined attempt, unless its first attempt's stretch (recorded; in a folder older than
    # that record, read from base/results.nc) is below min_stretch. Planned only (dry run),
    # the refined attempt's status made a failure here.
    first_state = refined["refined"]["first_last_good_state"]
    assert first_state["min_principal_stretch"] == 0.3
    assert "not refined" not in refined["refined"]["first_reason"]
    status_file = folder / "status.json"
    recorded = status_file.read_text()
    failed_refined = {**json.loads(recorded), "status": "failed", "reason": "did not land"}
    status_file.write_text(json.dumps(failed_refined))
    other = plain_text.replace("[axes]", refine.replace("= 15", "= 14") + "\n[axes]")
    study_file.write_text(other)
    assert "to refine" in dry_run(load_study(study_file), out, 1, 1)
    study_file.write_text(other.replace("\n[axes]", "min_stretch = 0.5\n\n[axes]"))
    assert "to refine" not in dry_run(load_study(study_file), out, 1, 1)
    del failed_refined["refined"]["first_last_good_state"]
    status_file.write_text(json.dumps(failed_refined))
    assert "to refine" in dry_run(load_study(study_file), out, 1, 1)  # base/ at rest: 1.0
    monkeypatch.setattr(
        workbench.sweep, "_last_good_state", lambda f: compressed if f.name == "base" else None
    )
    assert "to refine" not in dry_run(load_study(study_file), out, 1, 1)
    monkeypatch.undo()
    status_file.write_text(recorded)
    # Nothing left to do: the refined attempt counts as done (no point runs again).
    runs = sorted(s["run"] for s in statuses(out))
    assert run_sweep(study, out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir) == counts
    assert sorted(s["run"] for s in statuses(out)) == runs
    # A sweep killed during the second attempt (the first attempt's status still in place,
    # marked refining; the second's files half written) resumes with the second attempt only.
    w_in = ds["W_in_mJ"].values[0, 0]
    (folder / "status.json").write_text((folder / "base" / "status.json").read_text())
    (folder / "summary.json").unlink()
    first_log = (folder / "base" / "workbench.log").read_text()
    run_sweep(study, out, MPI.COMM_SELF, progress=False, jit_cache_dir=jit_dir)
    resumed = json.loads((folder / "status.json").read_text())
    assert resumed["status"] == "ok" and resumed["run"] not in runs
    assert (folder / "base" / "workbench.log").read_text() == first_log
    assert abs(open_study(out)["W_in_mJ"].values[0, 0] - w_in) <= 1e-10 * abs(w_in)


@pytest.mark.mpi
def test_two_rank_sweeps_agree_with_one_rank(tmp_path, jit_dir):
    comm = MPI.COMM_WORLD
    if comm.size < 2:
        pytest.skip("needs mpirun -n 2")
    base = Path(comm.bcast(str(tmp_path), root=0))
    jit = comm.bcast(str(jit_dir), root=0)
    study = load_study(TINY)
    # Reference: rank 0 alone, every point serial.
    if comm.rank == 0:
        run_sweep(study, base / "serial", MPI.COMM_SELF, progress=False, jit_cache_dir=jit)
    comm.barrier()
    # Two groups of one rank (points handed out dynamically), then one group of two ranks
    # (each point's mesh distributed).
    groups = run_sweep(study, base / "k1", comm, 1, progress=False, jit_cache_dir=jit)
    shared = run_sweep(study, base / "k2", comm, 2, progress=False, jit_cache_dir=jit)
    assert groups["ok"] == shared["ok"] == 4
    if comm.rank == 0:
        ref = open_study(base / "serial")
        k1, k2 = open_study(base / "k1"), open_study(base / "k2")
        assert set(k1["ranks"].values.ravel()) == {1} and set(k2["ranks"].values.ravel()) == {2}
        for var in RESULT_VARS:
            # One rank per point: the same arithmetic as the serial run.
            np.testing.assert_allclose(k1[var].values, ref[var].values, rtol=1e-12, atol=1e-15)
            # Distributed points: solver tolerance (Newton rtol ~1e-9 on a few steps).
            np.testing.assert_allclose(k2[var].values, ref[var].values, rtol=1e-6, atol=1e-9)


def test_ranks_that_used_slepc_alone_exit_with_the_others(tmp_path):
    # A sweep's group that needs a critical mode (workbench.branching, SLEPc) used to be the
    # only one to import slepc4py, which registers a second exit-time collective cleanup on
    # COMM_WORLD: that rank then waited in MPI_Comm_dup at exit while the other was in
    # MPI_Finalize (every 5-point sweep of the map's columns hung so). Here rank 0 alone
    # imports slepc4py (as workbench.branching did) and solves a tiny eigenproblem; both ranks
    # must exit within the time limit (`import workbench` now imports slepc4py on every rank).
    script = tmp_path / "slepc_on_rank_0.py"
    script.write_text(
        "from mpi4py import MPI\n"
        "import workbench\n"
        "from petsc4py import PETSc\n"
        "if MPI.COMM_WORLD.rank == 0:\n"
        "    from slepc4py import SLEPc\n"
        "    A = PETSc.Mat().createAIJ((4, 4), nnz=1, comm=MPI.COMM_SELF)\n"
        "    for i in range(4):\n"
        "        A[i, i] = i + 1.0\n"
        "    A.assemble()\n"
        "    eps = SLEPc.EPS().create(MPI.COMM_SELF)\n"
        "    eps.setOperators(A)\n"
        "    eps.solve()\n"
        "    assert eps.getConverged() >= 1\n"
        "    eps.destroy(); A.destroy()\n"
    )
    mpirun = Path(sys.executable).parent / "mpirun"
    proc = subprocess.Popen(
        [str(mpirun), "-n", "2", sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("mpirun -n 2 did not exit within 60 s (one rank hung at exit)")
    assert proc.returncode == 0, err.decode()

"""Run a study: points handed out to groups of ranks, resumable, gathered into ``study.nc``.

Layout of a sweep folder ``DIR``::

    DIR/study.nc                  every point: axes as coordinates, QoIs, status, times
    DIR/sweep.log                 the sweep's log (rank 0)
    DIR/points/<id>/scene.json    the point's resolved scene (id = hash of it)
    DIR/points/<id>/results.nc    ... summary.json, workbench.log, plots: as ``workbench run``
    DIR/points/<id>/status.json   written last: ok / failed / invalid, reason, last good state
    DIR/.claims/<run>/<id>        which run is solving which point (dynamic hand-out)
    DIR/.jit/                     the sweep's form cache (compiled once, shared by all groups)
    DIR/.meshes/                  meshes by geometry hash (points sharing a geometry mesh once)

Scheduling: ``comm`` is split into groups of ``ranks_per_point`` ranks. The points still to do
are ordered by estimated cost (dearest first); the leader of each free group walks that list
and claims the first unclaimed point by creating its claim file exclusively (``O_EXCL``, an
atomic test-and-set on any POSIX or NFS file system), so groups never need to wait for a
dispatcher and the same command runs unchanged across the nodes of a cluster. A point is done
when its ``status.json`` exists; it is written atomically, last, so a sweep killed at any
moment (even ``kill -9``) loses only the points in flight: a restart (new run, new claims)
cleans and redoes exactly those. ``study.nc`` is rewritten atomically by rank 0 whenever a
point finishes, so it is always a complete, readable file.

Reproducibility: each point's path depends only on its own scene (no step sizes are carried
over from neighbours, which would make results depend on the order the groups happened to take
the points), so 1 rank and N ranks give the same study to solver tolerance. What the finished
points do teach is the cost: the ETA and the dry run use a cost coefficient fitted to them.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import threading
import time
import traceback
import uuid
from pathlib import Path

import numpy as np
from mpi4py import MPI

from geometry import mesh_cache
from workbench import __version__
from workbench.config import SettingsError
from workbench.groups import empty_garbage, free_group, jit_cache
from workbench.log import file_handler, setup_logging
from workbench.study import (
    COST_PER_CELL_POWER,
    DEFAULT_COST_COEFFICIENT,
    Study,
    StudyPoint,
    cost_model,
    qoi_variable,
)

SWEEP_LOGGER = logging.getLogger("workbench.sweep")
POINT_TIMES = ("wall_time_s", "time_mesh_s", "time_setup_s", "time_path_s", "time_stability_s")
POINT_COUNTS = ("dofs", "steps", "newton_iterations")
# The compression indicator (summary.json "compression"): study.nc variable -> summary key.
COMPRESSION = {
    "min_principal_stretch": "min_principal_stretch",
    "crease_volume_change": "first_volume_change_below_mm3",
}


def _log(comm: MPI.Comm, msg: str) -> None:
    if comm.rank == 0:
        SWEEP_LOGGER.info(msg)


def setup_sweep_logging(comm: MPI.Comm, logfile: Path, verbose: bool = True) -> None:
    """Sweep messages: stdout and ``logfile`` on rank 0 of ``comm`` (points log to their folder)."""
    setup_logging(comm, logfile, verbose, name=SWEEP_LOGGER.name)


def point_folder(out: Path, point: StudyPoint) -> Path:
    """``DIR/points/<id>``."""
    return Path(out) / "points" / point.point_id


def _atomic_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default))
    tmp.replace(path)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def read_status(folder: Path) -> dict | None:
    """The point's ``status.json`` if it holds a complete result (ok needs its results too)."""
    path = folder / "status.json"
    if not path.exists():
        return None
    try:
        status = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if status.get("status") == "ok" and not (folder / "summary.json").exists():
        return None
    return status


def cost_coefficient(out: Path, points: list[StudyPoint]) -> float:
    """Seconds per unit of :func:`workbench.study.cost_model`, fitted to the finished points."""
    ratios = []
    for p in points:
        status = read_status(point_folder(out, p))
        if status and status.get("status") == "ok" and status.get("wall_time_s"):
            ratios.append(status["wall_time_s"] * status.get("ranks", 1) / cost_model(p.scene))
    return float(np.median(ratios)) if ratios else DEFAULT_COST_COEFFICIENT


def _last_good_state(folder: Path) -> dict | None:
    """The last converged state of a point's path (from its results.nc), if any."""
    path = folder / "results.nc"
    if not path.exists():
        return None
    import xarray as xr

    with xr.open_dataset(path, engine="h5netcdf") as ds:
        if ds.sizes.get("step", 0) == 0:
            return None
        i = ds.sizes["step"] - 1
        state = {
            "step": int(i),
            "volume_change_mm3": float(ds["volume_change"][i]),
            "pressure_mbar": float(ds["pressure_mbar"][i]),
        }
        if "min_principal_stretch" in ds:  # the actuator scene's (a study may refine on it)
            state["min_principal_stretch"] = float(ds["min_principal_stretch"][i])
        return state


class _PointLog:
    """During a point, the group leader's ``workbench`` log goes to the point's folder only."""

    def __init__(self, comm: MPI.Comm, folder: Path):
        self.comm, self.folder = comm, folder
        self.logger = logging.getLogger("workbench")

    def __enter__(self):
        self.saved = list(self.logger.handlers), self.logger.propagate, self.logger.level
        self.logger.handlers.clear()
        self.logger.propagate = False
        self.logger.setLevel(logging.INFO)
        if self.comm.rank == 0:
            self.logger.addHandler(file_handler(self.folder / "workbench.log"))
        else:
            self.logger.addHandler(logging.NullHandler())
        return self

    def __exit__(self, *exc):
        for h in self.logger.handlers:
            h.close()
        handlers, self.logger.propagate, level = self.saved
        self.logger.handlers[:] = handlers
        self.logger.setLevel(level)
        return False


def run_point(
    point: StudyPoint, out: Path, comm: MPI.Comm, run_id: str, study: Study | None = None,
    from_scratch: bool = False,
) -> dict:  # fmt: skip
    """Solve one point on ``comm`` (all its ranks); rank 0 writes ``status.json`` last.

    A point that does not converge, fails to mesh or raises is recorded as ``failed`` with the
    reason and the last good state; nothing propagates to the sweep. If the study refines
    such a failure (``[study.refine]``), the point is solved once more with the refined scene:
    the first attempt's files move to ``base/``, its status stays in ``status.json`` (marked
    ``refining``) until the second attempt's replaces it, so a sweep killed meanwhile resumes
    with the second attempt. A failure whose last good state is compressed below
    ``study.refine.min_stretch`` is not refined; its status says why (``not_refined``).
    ``from_scratch``: rerun the first attempt even if one is on disk.
    """
    folder = point_folder(out, point)
    base = None
    if comm.rank == 0:
        base = None if from_scratch else _failed_first_attempt(folder, point, study)
        if base is None:
            if folder.exists():  # leftovers of a run killed in flight
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            _atomic_json(folder / "scene.json", point.scene)
    base = comm.bcast(base, root=0)
    if base is None:
        status = _attempt(point, point.scene, folder, comm, run_id)
        if status["status"] == "failed" and study is not None and point.refined_scene is not None:
            note = study.too_compressed_note(_stretch(status))
            if note is not None and study.refine_reason_matches(status["reason"]):
                status["not_refined"] = note  # shown after the reason (shown_reason)
        if not (status["status"] == "failed" and _refines(study, point, status)):
            if comm.rank == 0:
                _atomic_json(folder / "status.json", status)
            return status
        base = {**status, "refining": True}
    if comm.rank == 0:
        _atomic_json(folder / "status.json", base)  # kept if the second attempt is killed
        _keep_first_attempt(folder)
        _atomic_json(folder / "scene_refined.json", point.refined_scene)
    comm.barrier()
    status = _attempt(point, point.refined_scene, folder, comm, run_id)
    status["refined"] = {
        "set": study.refine,
        "first_reason": base["reason"],
        "first_wall_time_s": base["wall_time_s"],
        "first_run": base.get("run"),
        "first_last_good_state": base.get("last_good_state"),
    }
    status["wall_time_s"] += base["wall_time_s"]
    if comm.rank == 0:
        _atomic_json(folder / "status.json", status)
    return status


def shown_reason(status: dict) -> str:
    """A point's failure reason as logged and gathered, with why it was not refined if so."""
    note = status.get("not_refined")
    return f"{status.get('reason', '')}; {note}" if note else status.get("reason", "")


def _stretch(status: dict, results: Path | None = None) -> float | None:
    """The shell's smallest principal stretch at a failed attempt's last good state, if known.

    A status written before it was recorded gets it from the attempt's ``results`` folder.
    """
    state = status.get("last_good_state") or {}
    if "min_principal_stretch" not in state and results is not None:
        state = _last_good_state(results) or {}
    return state.get("min_principal_stretch")


def _refines(
    study: Study | None, point: StudyPoint, first: dict, results: Path | None = None
) -> bool:
    """Whether the study refines the point whose first attempt ended with status ``first``.

    ``results``: the first attempt's folder (its results.nc), for a status that predates the
    stretch's record.
    """
    return (
        study is not None
        and point.refined_scene is not None
        and study.refines(first["reason"], _stretch(first, results))
    )


def _failed_first_attempt(folder: Path, point: StudyPoint, study: Study | None) -> dict | None:
    """The status of a point's failed first attempt still to be refined, if one is on disk."""
    kept = folder / "base" / "status.json"
    if kept.exists():
        source, status = kept.parent, json.loads(kept.read_text())
    else:
        source, status = folder, read_status(folder)
    if status is None or status["status"] != "failed" or "refined" in status:
        return None
    return status if _refines(study, point, status, source) else None


def _keep_first_attempt(folder: Path) -> None:
    """Move the first attempt's files to ``base/`` (once: a copy there is complete)."""
    if not (folder / "base").exists():
        tmp = folder / "base.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for f in folder.iterdir():
            if f.is_file() and f.name != "scene.json":
                shutil.copy2(f, tmp / f.name)
        tmp.replace(folder / "base")
    for f in folder.iterdir():
        if f.is_file() and f.name not in ("scene.json", "status.json"):
            f.unlink()
        elif f.is_dir() and f.name != "base":
            shutil.rmtree(f)


def _attempt(point: StudyPoint, scene: dict, folder: Path, comm: MPI.Comm, run_id: str) -> dict:
    """Run ``scene`` in ``folder``; the status (on all ranks; not written)."""
    from workbench.commands.run import run_loaded_scene

    started = time.time()
    t0 = time.perf_counter()
    reason, code = "", 1
    with _PointLog(comm, folder):
        try:
            code = run_loaded_scene(scene, folder, comm, progress=False)
        except Exception as exc:  # recorded, never fatal for the sweep
            reason = f"{type(exc).__name__}: {exc}"
            if comm.rank == 0:
                with open(folder / "workbench.log", "a") as f:
                    f.write(traceback.format_exc())
    wall = time.perf_counter() - t0
    status: dict = {}
    if comm.rank == 0:
        summary = {}
        if (folder / "summary.json").exists():
            summary = json.loads((folder / "summary.json").read_text())
        ok = code == 0 and not reason and summary.get("status") == "complete"
        if not ok and not reason:
            reason = summary.get("message") or f"path status {summary.get('status', 'unknown')}"
        status = {
            "point_id": point.point_id,
            "index": point.index,
            "values": point.values,
            "status": "ok" if ok else "failed",
            "reason": reason,
            "wall_time_s": wall,
            "ranks": comm.size,
            "run": run_id,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "last_good_state": None if ok else _last_good_state(folder),
        }
    return comm.bcast(status, root=0)


def write_invalid(point: StudyPoint, out: Path) -> None:
    """Record a point whose scene fails validation (rank 0; no solve)."""
    folder = point_folder(out, point)
    folder.mkdir(parents=True, exist_ok=True)
    _atomic_json(folder / "scene.json", point.scene)
    _atomic_json(
        folder / "status.json",
        {
            "point_id": point.point_id,
            "index": point.index,
            "values": point.values,
            "status": "invalid",
            "reason": point.invalid,
            "wall_time_s": 0.0,
            "ranks": 0,
            "last_good_state": None,
        },
    )


# -- gathering --------------------------------------------------------------------------------


def axis_names(study: Study) -> dict[str, str]:
    """Coordinate names: the last part of each key (``geometry.s`` -> ``s``) unless ambiguous."""
    short = {k: k.rsplit(".", 1)[-1] for k in study.axes}
    if len(set(short.values())) < len(short):
        return {k: k.replace(".", "_") for k in study.axes}
    return short


def gather(study: Study, points: list[StudyPoint], out: Path):
    """All points into one xarray Dataset (axes as coordinates; pending points marked)."""
    import xarray as xr

    names = axis_names(study)
    shape = study.shape
    n = len(points)
    qoi_vars = {q: qoi_variable(q) for q in study.qois}
    floats = {v: np.full(n, np.nan) for v in qoi_vars.values()}
    floats.update({f"{v}_error_estimate": np.full(n, np.nan) for v in qoi_vars.values()})
    floats.update({k: np.full(n, np.nan) for k in POINT_TIMES})
    floats.update({k: np.full(n, np.nan) for k in COMPRESSION})
    ints = {k: np.full(n, -1, dtype=np.int64) for k in (*POINT_COUNTS, "ranks", "refined")}
    text = {k: np.full(n, "", dtype=object) for k in ("status", "reason", "point_id")}
    counts = {"ok": 0, "failed": 0, "invalid": 0, "pending": 0}
    for i, p in enumerate(points):
        folder = point_folder(out, p)
        status = read_status(folder)
        text["point_id"][i] = p.point_id
        if status is None:
            text["status"][i] = "pending"
            counts["pending"] += 1
            continue
        text["status"][i] = status["status"]
        text["reason"][i] = shown_reason(status)
        counts[status["status"]] += 1
        ints["ranks"][i] = status.get("ranks", 0)
        ints["refined"][i] = int("refined" in status)
        floats["wall_time_s"][i] = status.get("wall_time_s", np.nan)
        summary_path = folder / "summary.json"
        if not summary_path.exists():
            continue
        summary = json.loads(summary_path.read_text())
        for k in POINT_TIMES[1:]:
            floats[k][i] = summary.get(k, np.nan)
        for k in POINT_COUNTS:
            ints[k][i] = summary.get(k, -1)
        compression = summary.get("compression") or {}  # also up to a failure
        for k, key in COMPRESSION.items():
            value = compression.get(key)
            floats[k][i] = np.nan if value is None else value
        if status["status"] != "ok":
            continue  # QoIs of a broken path are not results
        for q, var in qoi_vars.items():
            device, _, key = q.rpartition(":")
            # A device the scene did not run (loading.devices) has no QoIs: NaN.
            source = summary["devices"].get(device, {}) if device else summary
            value = source.get(key)
            floats[var][i] = np.nan if value is None else value
            estimate = (source.get("error_estimate") or {}).get(key)
            floats[f"{var}_error_estimate"][i] = np.nan if estimate is None else estimate
    if study.combine == "zip":
        dims = ("point",)
        coords = {names[k]: ("point", np.asarray(v)) for k, v in study.axes.items()}
    else:
        dims = tuple(names[k] for k in study.axes)
        coords = {names[k]: np.asarray(v) for k, v in study.axes.items()}
    data = {}
    for group in (floats, ints, text):
        for k, arr in group.items():
            data[k] = (dims, arr.reshape(shape))
    ds = xr.Dataset(data, coords=coords)
    for k, name in names.items():
        ds[name].attrs["setting"] = k
    for q, var in qoi_vars.items():
        ds[var].attrs["qoi"] = q
        ds[f"{var}_error_estimate"].attrs["meaning"] = (
            "Richardson estimate from a coarser mesh (NaN unless fidelity.error_estimate)"
        )
    for k in POINT_TIMES:
        ds[k].attrs["units"] = "s"
    from workbench.actuator import CREASE_STRETCH

    ds["min_principal_stretch"].attrs.update(
        indicator="compression",
        crease_stretch=CREASE_STRETCH,
        meaning="smallest principal stretch of the shell over the point's states (up to the "
        "failure for a failed point); below crease_stretch the surface would crease "
        "(NaN: not recorded, results older than the indicator)",
    )
    ds["crease_volume_change"].attrs.update(
        units="mm^3",
        meaning="V - V0 of the first state compressed below crease_stretch (NaN: none, or "
        "not recorded)",
    )
    ds["status"].attrs["meaning"] = "ok / failed (reason) / invalid (scene rejected) / pending"
    ds["refined"].attrs["meaning"] = (
        "1: the result (ok or failed) is the second attempt's, with the study's refine "
        "settings (the first attempt's reason: status.json 'refined'), 0: the first's, "
        "-1: pending"
    )
    ds.attrs["refine"] = json.dumps(study.refine)
    ds.attrs.update(
        title=study.title,
        study_file=str(study.path),
        base_scene=str(study.scene_path),
        combine=study.combine,
        definition=json.dumps(study.definition, default=str),
        code_version=__version__,
        updated=time.strftime("%Y-%m-%dT%H:%M:%S"),
        **{f"points_{k}": v for k, v in counts.items()},
    )
    return ds


def write_study(study: Study, points: list[StudyPoint], out: Path) -> Path:
    """``DIR/study.nc``, atomically (temporary file + rename)."""
    ds = gather(study, points, out)
    path = Path(out) / "study.nc"
    tmp = path.with_name(f".study.nc.{os.getpid()}.tmp")
    ds.to_netcdf(tmp, engine="h5netcdf")
    tmp.replace(path)
    return path


# -- the progress monitor (rank 0) ------------------------------------------------------------


class _Monitor(threading.Thread):
    """Rank 0's view of the whole sweep: one bar, a log line per finished point, study.nc.

    It only reads the points' files (no MPI), so it sees what every group finishes.
    """

    def __init__(self, study, points, todo, out, run_id, enabled, interval=1.0):
        super().__init__(daemon=True)
        from workbench.log import progress

        self.study, self.points, self.out, self.run_id = study, points, out, run_id
        self.todo = {p.point_id: p for p in todo}
        self.seen: set[str] = set()
        self.interval = interval
        self.stop_event = threading.Event()
        self.bar = progress(MPI.COMM_SELF, len(todo), "sweep", enabled)
        self.failed = 0

    def poll(self) -> None:
        new = False
        for pid, p in self.todo.items():
            if pid in self.seen:
                continue
            status = read_status(point_folder(self.out, p))
            if status is None or status.get("run") != self.run_id or status.get("refining"):
                continue
            self.seen.add(pid)
            new = True
            self.failed += status["status"] != "ok"
            values = ", ".join(f"{k} = {v:g}" for k, v in p.values.items())
            msg = f"point {pid} ({values}): {status['status']}, {status['wall_time_s']:.1f} s"
            if status["reason"]:
                msg += f" - {shown_reason(status)}"
            SWEEP_LOGGER.info(msg)
            self.bar.update(1)
        claims = self.out / ".claims" / self.run_id
        running = len({c.name for c in claims.iterdir()} - self.seen) if claims.exists() else 0
        self.bar.set_postfix_str(
            f"done {len(self.seen) - self.failed}, failed {self.failed}, running {running}"
        )
        if new:
            write_study(self.study, self.points, self.out)

    def run(self) -> None:
        while not self.stop_event.wait(self.interval):
            self.poll()

    def finish(self) -> None:
        self.stop_event.set()
        self.join()
        self.poll()
        self.bar.close()


# -- the sweep --------------------------------------------------------------------------------


def _claim(out: Path, run_id: str, point: StudyPoint) -> bool:
    path = out / ".claims" / run_id / point.point_id
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    os.write(fd, f"{MPI.Get_processor_name()} {os.getpid()}\n".encode())
    os.close(fd)
    return True


def plan(study: Study, out: Path, retry_failed: bool = False):
    """Points, and those still to run (dearest first), with the fitted cost coefficient."""
    points = study.points()
    coefficient = cost_coefficient(out, points)
    for p in points:
        p.estimated_cost_s = coefficient * cost_model(p.scene)
    todo = []
    for p in points:
        if p.invalid:
            continue
        folder = point_folder(out, p)
        status = read_status(folder)
        if status is None or status.get("refining"):
            todo.append(p)
        elif status["status"] == "failed":
            refined = status.get("refined")
            first, results = status, folder
            if refined is not None:
                first = {
                    "reason": refined["first_reason"],
                    "last_good_state": refined.get("first_last_good_state"),
                }
                results = folder / "base"
            if retry_failed or (
                _refines(study, p, first, results)
                and (refined is None or refined["set"] != study.refine)
            ):
                if not retry_failed:  # only the refined attempt is still to run
                    p.estimated_cost_s = coefficient * cost_model(p.refined_scene)
                todo.append(p)
    todo.sort(key=lambda p: (-p.estimated_cost_s, p.index))
    return points, todo, coefficient


def dry_run(study: Study, out: Path, ranks_per_point: int, n_ranks: int) -> str:
    """The table ``workbench sweep --dry-run`` prints: points, cost, folders, what is done."""
    points, todo, coefficient = plan(study, out)
    todo_ids = {p.point_id for p in todo}
    names = axis_names(study)
    head = " ".join(f"{names[k]:>9s}" for k in study.axes)
    lines = [f"{'#':>4s} {head} {'est. s':>8s} {'state':8s} folder"]
    for p in points:
        values = " ".join(f"{p.values[k]:9.4g}" for k in study.axes)
        if p.invalid:
            state = "invalid"
        elif p.point_id in todo_ids:
            status = read_status(point_folder(out, p))
            state = "to run" if status is None or status["status"] == "ok" else "to refine"
        else:
            state = read_status(point_folder(out, p))["status"]
        lines.append(
            f"{p.index:4d} {values} {p.estimated_cost_s:8.0f} {state:8s} "
            f"{point_folder(out, p).relative_to(out) if out else p.point_id}"
        )
        if p.invalid:
            lines.append(f"{'':4s} invalid: {p.invalid}")
    groups = max(1, n_ranks // ranks_per_point)
    total = sum(p.estimated_cost_s for p in todo) / ranks_per_point
    lines.append(
        f"{len(points)} points: {len(todo)} to run, "
        f"{sum(1 for p in points if p.invalid)} invalid, "
        f"{len(points) - len(todo) - sum(1 for p in points if p.invalid)} done; "
        f"estimated {total / groups / 60:.1f} min on {groups} group(s) of {ranks_per_point} "
        f"rank(s) (cost coefficient {coefficient:.3g} s per cell^{COST_PER_CELL_POWER:g}"
        f"{', fitted to finished points' if coefficient != DEFAULT_COST_COEFFICIENT else ''})"
    )
    return "\n".join(lines)


def run_sweep(
    study: Study,
    out: Path,
    comm: MPI.Comm,
    ranks_per_point: int | None = None,
    progress: bool = True,
    retry_failed: bool = False,
    jit_cache_dir: Path | None = None,
) -> dict:
    """Run every point not yet done; returns the counts (same on all ranks).

    Args:
        study: The study.
        out: The sweep folder.
        comm: All ranks of the sweep.
        ranks_per_point: Ranks per group (default: the study's ``ranks_per_point``).
        progress: Progress bar on rank 0.
        retry_failed: Run failed points again (invalid ones never run).
        jit_cache_dir: Form cache (default ``DIR/.jit``: compiled once per sweep).
    """
    out = Path(out).resolve()
    k = ranks_per_point or study.ranks_per_point
    if comm.size % k:
        raise SettingsError(
            f"--ranks-per-point = {k} must divide the number of MPI ranks ({comm.size})"
        )
    t_start = time.perf_counter()
    run_id = comm.bcast(
        time.strftime("%Y%m%dT%H%M%S-") + uuid.uuid4().hex[:6] if comm.rank == 0 else None
    )
    plan_result = None
    if comm.rank == 0:
        (out / "points").mkdir(parents=True, exist_ok=True)
        (out / ".claims" / run_id).mkdir(parents=True)
        points, todo, _ = plan(study, out, retry_failed)
        for p in points:
            if p.invalid and read_status(point_folder(out, p)) is None:
                write_invalid(p, out)
        write_study(study, points, out)
        plan_result = (points, todo)
    points, todo = comm.bcast(plan_result, root=0)
    groups = comm.size // k
    _log(
        comm,
        f"sweep {study.title!r}: {len(points)} points, {len(todo)} to run on {groups} group(s) "
        f"of {k} rank(s); run {run_id}; folder {out}",
    )
    monitor = None
    if comm.rank == 0 and todo:
        monitor = _Monitor(study, points, todo, out, run_id, progress)
        monitor.start()
    group = comm.Split(color=comm.rank // k, key=comm.rank)
    try:
        jit = Path(jit_cache_dir) if jit_cache_dir else out / ".jit"
        with jit_cache(jit), mesh_cache(out / ".meshes"):
            for point in todo:
                claimed = _claim(out, run_id, point) if group.rank == 0 else None
                if group.bcast(claimed, root=0):
                    run_point(point, out, group, run_id, study, from_scratch=retry_failed)
                    empty_garbage(group)  # the point's PETSc objects, on the whole group
    finally:
        free_group(group)  # PETSc's garbage on it emptied first (see free_group)
    comm.barrier()
    if monitor is not None:
        monitor.finish()
    counts = None
    if comm.rank == 0:
        path = write_study(study, points, out)
        import xarray as xr

        with xr.open_dataset(path, engine="h5netcdf") as ds:
            counts = {k: int(ds.attrs[f"points_{k}"]) for k in ("ok", "failed", "invalid")}
            counts["pending"] = int(ds.attrs["points_pending"])
        _log(
            comm,
            f"sweep done in {time.perf_counter() - t_start:.1f} s: {counts['ok']} ok, "
            f"{counts['failed']} failed, {counts['invalid']} invalid -> {path}",
        )
    return comm.bcast(counts, root=0)

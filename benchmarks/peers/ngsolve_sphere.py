"""NGSolve peer for the thick-sphere verification benchmark (volume-controlled inflation).

Problem (units mm-MPa-s): a hollow neo-Hookean sphere, inner radius A = 1, outer B = 1.1,
shear modulus mu = 1, modelled as the octant x, y, z >= 0 with symmetry planes (u_x = 0 on
x = 0, ...). Strain energy, isochoric/volumetric split::

    W = mu/2 (J^(-2/3) I1 - 3) + kappa/2 (J - 1)^2,   kappa = kappa_ratio * mu.

Volume control: the octant cavity volume (Nanson, N the solid's outward normal on ``inner``)::

    V(u) = -(1/3) int_inner (X + u) . cof(F) N dA        (full cavity = 8 V)

is prescribed through one global Lagrange multiplier p (an NGSolve ``NumberSpace``),
L(u, p) = Pi(u) - p (V(u) - V_target), so p is the cavity pressure. ``steps`` equal volume
increments take the full cavity from V0 = 4/3 pi A^3 to 3.5 V0, through the pressure maximum
(V/V0 = 2.902). Only the tangential part of grad u enters cof(F) N, so the boundary term uses
the surface gradient of the trace of u.

Errors. ``rel_error`` = |p_h - P(V)| / P(V) against the incompressible closed form
(:mod:`workbench.exact`), at every step (``max_rel_error``), at the step nearest the maximum
(``error_at_pmax``) and for the maximum of a cubic spline through the discrete curve
(``interp_max``). The closed form is incompressible, so at finite kappa it contains a model
(compressibility) error; :func:`radial_reference_pressure` is the *compressible* solution of the
same W (1D radial problem, P2 finite elements, converged to ~1e-9) and ``disc_*`` errors are
measured against it: pure discretisation error of the 3D model.

Discretisation: netgen OCC geometry (sphere minus sphere, intersected with a box), curved
elements of the given geometric order (``mesh.Curve(order)``), ``VectorH1`` of the same order
for u (order 2 = P2), ``NumberSpace`` for p, Newton on the symbolic second variation
(``Variation``) with a direct sparse LU (UMFPACK, the one shipped in the PyPI wheel; PARDISO
needs MKL, which the wheel does not bring).

Quadrature matters: NGSolve's default rule for this ``Variation`` at order 2 is the degree-2
(4-point) tetrahedral rule (exact for the linearised P2 stiffness on straight elements), which
under-integrates the nonlinear volumetric term and so locks far less than the 14-point rule
(``quadrature_degree=4``); both converge to the same compressible solution.

Threads: the global multiplier couples every ``inner`` boundary element, so NGSolve's
colouring serialises the boundary assembly into one colour per element, and UMFPACK calls BLAS
on many small fronts. With 2 threads on this 2-core machine (shared with other jobs) both made
runs slower, not faster; the study records 1- and 2-thread timings and the load average.

Usage::

    from benchmarks.peers.ngsolve_sphere import run
    result = run(order=2, maxh=0.15, kappa_ratio=1000, steps=30)   # JSON-serialisable dict

    .venv/bin/python benchmarks/peers/ngsolve_sphere.py            # study + JSON file
    .venv/bin/python benchmarks/peers/ngsolve_sphere.py --quick    # one small case

The ``__main__`` study runs every case in a fresh subprocess with the thread count fixed from
the start (``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS`` and ``ngsolve.SetNumThreads``), so
1- and 2-thread timings do not leak into each other. If NGSolve is not importable, ``run``
returns ``{"skipped": reason}`` and the script exits with code 3.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve()
REPO = HERE.parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from workbench.exact import thick_sphere_pressure, thick_sphere_pressure_maximum  # noqa: E402

PEER = "ngsolve"
RESULT_PATH = REPO / "benchmarks" / "results" / "ngsolve_sphere.json"
SKIP_EXIT_CODE = 3
MATCHED_ACCURACY = 1e-3

INNER_RADIUS = 1.0
OUTER_RADIUS = 1.1
MU = 1.0
FINAL_VOLUME_RATIO = 3.5


def ngsolve_missing() -> str | None:
    """Why NGSolve cannot be used here, or ``None`` when it imports."""
    try:
        import netgen.occ  # noqa: F401
        import ngsolve  # noqa: F401
    except Exception as exc:  # ImportError, or a broken shared library
        return (
            f"ngsolve is not importable ({type(exc).__name__}: {exc}); "
            "install it with: .venv/bin/pip install ngsolve==6.2.2608"
        )
    return None


def step_volumes(steps: int, inner_radius: float = INNER_RADIUS) -> np.ndarray:
    """Full-sphere cavity volumes of steps 1..steps (V0 excluded)."""
    v_ref = 4.0 / 3.0 * math.pi * inner_radius**3
    k = np.arange(1, steps + 1)
    return v_ref * (1.0 + (FINAL_VOLUME_RATIO - 1.0) * k / steps)


# ----------------------------------------------------------------------------------------
# Compressible 1D reference (same W, finite kappa): isolates the discretisation error.


def radial_reference_pressure(
    volumes,
    kappa_ratio: float,
    inner_radius: float = INNER_RADIUS,
    outer_radius: float = OUTER_RADIUS,
    mu: float = MU,
    elements: int = 32,
) -> np.ndarray:
    """Cavity pressure of the *compressible* split neo-Hookean sphere at full volumes V.

    Radial motion r(R): l_r = r', l_t = r/R, J = l_r l_t^2. P2 elements in R, 4-point Gauss,
    r(A) = a = (3V / 4 pi)^(1/3) prescribed, traction-free at B. The pressure is the reaction
    at A per unit current area: p a^2 = int (W_{l_r} phi_0' + W_{l_t} phi_0 / R) R^2 dR.
    Volumes are solved in the given order, each from the previous solution.
    """
    a_ref, b_ref = inner_radius, outer_radius
    kappa = kappa_ratio * mu
    nodes = np.linspace(a_ref, b_ref, 2 * elements + 1)
    conn = np.array([[2 * e, 2 * e + 1, 2 * e + 2] for e in range(elements)])
    gp, gw = np.polynomial.legendre.leggauss(4)
    shp = np.stack([gp * (gp - 1) / 2, 1 - gp**2, gp * (gp + 1) / 2], axis=1)  # (ng, 3)
    dshp = np.stack([gp - 0.5, -2 * gp, gp + 0.5], axis=1)
    half = (b_ref - a_ref) / elements / 2
    rq = nodes[conn] @ shp.T  # (ne, ng)
    wq = gw[None, :] * half * rq**2

    def forces(r: np.ndarray) -> np.ndarray:
        re = r[conn]
        lr = re @ dshp.T / half
        lt = re @ shp.T / rq
        jac = lr * lt**2
        i1 = lr**2 + 2 * lt**2
        jm23 = jac ** (-2 / 3)  # complex-safe for the complex-step tangent
        w_r = (
            mu / 2 * (-2 / 3 * jm23 / jac * lt**2 * i1 + 2 * jm23 * lr) + kappa * (jac - 1) * lt**2
        )
        w_t = mu / 2 * (-4 / 3 * jm23 / jac * lr * lt * i1 + 4 * jm23 * lt)
        w_t = w_t + 2 * kappa * (jac - 1) * lr * lt
        fe = (w_r * wq)[..., None] * dshp[None] / half + (w_t * wq / rq)[..., None] * shp[None]
        out = np.zeros(len(nodes), dtype=fe.dtype)
        np.add.at(out, conn, fe.sum(axis=1))
        return out

    def tangent(r: np.ndarray) -> np.ndarray:
        """d forces / d r by complex-step differentiation (exact to round-off)."""
        h = 1e-30
        cols = []
        for j in range(len(r)):
            rc = r.astype(complex)
            rc[j] += 1j * h
            cols.append(forces(rc).imag / h)
        return np.array(cols).T

    pressures = []
    r = None
    for volume in np.atleast_1d(np.asarray(volumes, dtype=float)):
        a = float(np.cbrt(3 * volume / (4 * math.pi)))
        # start: the incompressible map for the first volume, else the last solution scaled
        r = np.cbrt(nodes**3 - a_ref**3 + a**3) if r is None else r * (a / r[0])
        r[0] = a
        for _ in range(50):  # Newton; stops when the update is at round-off (|dr| ~ 1e-14)
            dr = np.linalg.solve(tangent(r)[1:, 1:], forces(r)[1:])
            r[1:] -= dr
            if np.max(np.abs(dr)) <= 1e-14 * b_ref:
                break
        else:
            raise RuntimeError(f"radial reference: Newton did not converge at V = {volume}")
        pressures.append(float(forces(r)[0].real) / a**2)
    return np.array(pressures)


def radial_reference_maximum(
    kappa_ratio: float,
    inner_radius: float = INNER_RADIUS,
    outer_radius: float = OUTER_RADIUS,
    mu: float = MU,
) -> tuple[float, float]:
    """(V, P) at the pressure maximum of the compressible radial reference."""
    from scipy.optimize import minimize_scalar

    _, v_max, _ = thick_sphere_pressure_maximum(inner_radius, outer_radius, mu)
    res = minimize_scalar(
        lambda v: -radial_reference_pressure([v], kappa_ratio, inner_radius, outer_radius, mu)[0],
        bounds=(0.9 * v_max, 1.1 * v_max),
        method="bounded",
        options={"xatol": 1e-9},
    )
    return float(res.x), float(-res.fun)


# ----------------------------------------------------------------------------------------
# The NGSolve model.


def build_mesh(maxh: float, order: int, inner_radius: float, outer_radius: float):
    """Curved netgen mesh of the shell octant; boundaries inner, outer, sym_x, sym_y, sym_z."""
    import ngsolve
    from netgen.occ import Box, OCCGeometry, Pnt, Sphere, X, Y, Z

    outer = Sphere(Pnt(0, 0, 0), outer_radius)
    outer.faces.name = "outer"
    inner = Sphere(Pnt(0, 0, 0), inner_radius)
    inner.faces.name = "inner"
    size = 2.0 * outer_radius
    box = Box(Pnt(0, 0, 0), Pnt(size, size, size))
    box.faces.Min(X).name = "sym_x"
    box.faces.Min(Y).name = "sym_y"
    box.faces.Min(Z).name = "sym_z"
    shell = (outer - inner) * box
    mesh = ngsolve.Mesh(OCCGeometry(shell).GenerateMesh(maxh=maxh))
    mesh.Curve(order)
    names = set(mesh.GetBoundaries())
    expected = {"inner", "outer", "sym_x", "sym_y", "sym_z"}
    if names != expected:
        raise RuntimeError(f"boundary names {sorted(names)} != {sorted(expected)}")
    return mesh


def _interpolated_maximum(volumes: np.ndarray, pressures: np.ndarray) -> tuple[float, float]:
    """(V, P) at the maximum of a cubic spline through the discrete curve."""
    from scipy.interpolate import CubicSpline
    from scipy.optimize import minimize_scalar

    k = int(np.argmax(pressures))
    if k == 0 or k == len(pressures) - 1:
        return float(volumes[k]), float(pressures[k])
    spline = CubicSpline(volumes, pressures)
    res = minimize_scalar(
        lambda v: -spline(v),
        bounds=(volumes[k - 1], volumes[k + 1]),
        method="bounded",
        options={"xatol": 1e-12},
    )
    return float(res.x), float(-res.fun)


class _NullContext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def run(
    order: int = 2,
    maxh: float = 0.15,
    kappa_ratio: float = 1000.0,
    steps: int = 30,
    *,
    threads: int = 1,
    taskmanager_scope: str = "run",
    predictor: str = "previous",
    inverse: str = "umfpack",
    rtol: float = 1e-10,
    atol: float = 1e-13,
    max_iterations: int = 20,
    max_bisections: int = 4,
    line_search: str = "residual",
    reuse_symbolic: bool = True,
    compile_cf: bool = True,
    quadrature_degree: int | None = None,
    inner_radius: float = INNER_RADIUS,
    outer_radius: float = OUTER_RADIUS,
    mu: float = MU,
    verbose: bool = False,
) -> dict[str, Any]:
    """Solve the volume-controlled thick-sphere inflation with NGSolve.

    Args:
        order: polynomial order of the displacement space and of the curved geometry.
        maxh: netgen global mesh size (mm).
        kappa_ratio: bulk modulus over shear modulus.
        steps: number of equal volume increments from V0 to 3.5 V0.
        threads: NGSolve threads; 1 runs without a ``TaskManager`` (serial assembly), more
            run under ``TaskManager`` after ``SetNumThreads(threads)``. BLAS threads inside
            UMFPACK follow ``OPENBLAS_NUM_THREADS`` of the process (the study sets it).
        taskmanager_scope: with threads > 1, ``"assembly"`` opens the ``TaskManager`` around
            each residual/tangent assembly only (its spinning workers then do not compete
            with the LU), ``"run"`` around the whole load path.
        predictor: ``"previous"`` (start each step from the last converged state) or
            ``"secant"`` (linear extrapolation of the last two converged states, u and p).
        inverse: sparse direct solver, ``"umfpack"`` (or ``"pardiso"`` if MKL is present).
        rtol: Newton stops at ||r|| <= max(rtol ||r_0||, atol); r on the free dofs, r_0 the
            residual of the step's predictor.
        atol: absolute floor of the Newton tolerance.
        max_iterations: Newton iterations per solve; on failure the volume increment is
            bisected (from the last converged state), at most ``max_bisections`` deep.
        max_bisections: depth of increment bisection before the run is declared failed.
        line_search: ``"residual"`` (from the 2nd iteration of a step, halve the step down to
            1/64 while ||r|| grows) or ``"none"``. Either way a step to a state that
            evaluates to NaN (J <= 0) is halved.
        reuse_symbolic: keep the LU object and refactorise numerically (``inv.Update()``)
            instead of a fresh ``Inverse`` (symbolic + numeric) every Newton iteration.
        compile_cf: ``CoefficientFunction.Compile()`` the energy and volume integrands.
        quadrature_degree: degree of the tetrahedral rule for the strain energy. ``None``
            keeps NGSolve's default for this ``Variation``, which for order 2 is the degree-2
            (4-point) rule: exact for the linearised P2 stiffness on straight elements but
            under-integrating the nonlinear volumetric term, which relieves volumetric
            locking. Degree 3-5 is the 14-point rule (locks more at kappa = 1e3 mu).
        inner_radius: A (mm).
        outer_radius: B (mm).
        mu: shear modulus (MPa).
        verbose: print one line per step.

    Returns:
        A JSON-serialisable dict (see the module docstring), or ``{"skipped": reason}`` when
        NGSolve is not installed.
    """
    reason = ngsolve_missing()
    if reason is not None:
        return {"skipped": reason, "peer": PEER}
    if predictor not in ("previous", "secant"):
        raise ValueError(f"predictor = {predictor!r} must be 'previous' or 'secant'")
    if taskmanager_scope not in ("assembly", "run"):
        raise ValueError(f"taskmanager_scope = {taskmanager_scope!r}: 'assembly' or 'run'")
    if line_search not in ("residual", "none"):
        raise ValueError(f"line_search = {line_search!r} must be 'residual' or 'none'")

    import ngsolve
    from ngsolve import (
        CF,
        Cof,
        Det,
        GridFunction,
        Id,
        InnerProduct,
        NumberSpace,
        Parameter,
        TaskManager,
        Trace,
        VectorH1,
        ds,
        dx,
        specialcf,
        x,
        y,
        z,
    )
    from ngsolve import Grad as grad

    load_start = os.getloadavg()
    ngsolve.SetNumThreads(threads)
    t_start = time.perf_counter()
    kappa = kappa_ratio * mu

    t0 = time.perf_counter()
    mesh = build_mesh(maxh, order, inner_radius, outer_radius)
    mesh_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    space_u = VectorH1(
        mesh, order=order, dirichletx="sym_x", dirichlety="sym_y", dirichletz="sym_z"
    )
    fes = space_u * NumberSpace(mesh)
    u, p = fes.TrialFunction()
    free = np.array(list(fes.FreeDofs()), dtype=bool)

    position = CF((x, y, z))
    normal = specialcf.normal(3)
    deformation = Id(3) + grad(u)
    jac = Det(deformation)
    first_invariant = Trace(deformation.trans * deformation)
    strain_energy = mu / 2 * (jac ** (-2 / 3) * first_invariant - 3) + kappa / 2 * (jac - 1) ** 2
    trace_u = u.Trace()
    surface_deformation = Id(3) + grad(trace_u)  # cof(F) N needs only the tangential part
    volume_density = -1 / 3 * InnerProduct(position + trace_u, Cof(surface_deformation) * normal)
    if compile_cf:
        strain_energy = strain_energy.Compile()
        volume_density = volume_density.Compile()

    target = Parameter(0.0)  # octant target cavity volume
    lagrangian = ngsolve.BilinearForm(fes)
    if quadrature_degree is None:  # NGSolve's choice for this Variation: the degree-2 rule
        dx_energy = dx
        tet_points = None
    else:
        rule = ngsolve.IntegrationRule(ngsolve.TET, quadrature_degree)
        dx_energy = dx(intrules={ngsolve.TET: rule})
        tet_points = len(rule.points)
    lagrangian += ngsolve.Variation(strain_energy * dx_energy)
    lagrangian += ngsolve.Variation(-p * volume_density * ds("inner"))
    # The + p V_target term is added to the residual vector (p row) in residual_norm, not
    # integrated: an integral over dx would put p in every volume element and serialise the
    # parallel assembly (NGSolve colours elements by shared dofs).
    p_index = fes.Range(1).start
    volume_functional = ngsolve.BilinearForm(fes)  # V(u) alone, for the reported volume
    volume_functional += ngsolve.Variation(volume_density * ds("inner"))

    state = GridFunction(fes)
    residual = state.vec.CreateVector()
    update = state.vec.CreateVector()
    previous = state.vec.CreateVector()
    previous2 = state.vec.CreateVector()
    trial = state.vec.CreateVector()
    previous.data = state.vec
    setup_s = time.perf_counter() - t0

    v_ref = 4.0 / 3.0 * math.pi * inner_radius**3
    cavity0_h = 8.0 * volume_functional.Energy(state.vec)
    timers = {"residual": 0.0, "linearization": 0.0, "factor": 0.0, "backsolve": 0.0}

    def assembly_scope():
        """TaskManager around assembly only (threads > 1, taskmanager_scope == "assembly")."""
        return TaskManager() if threads > 1 and taskmanager_scope == "assembly" else _NullContext()

    def residual_norm(vec) -> float:
        t = time.perf_counter()
        with assembly_scope():
            lagrangian.Apply(vec, residual)
        residual[p_index] += target.Get()
        timers["residual"] += time.perf_counter() - t
        return float(np.linalg.norm(residual.FV().NumPy()[free]))

    counters = {"iterations": 0, "residual_evaluations": 0, "line_search_cuts": 0}
    counters.update(full_factorisations=0, failed_attempts=0, wasted_iterations=0)
    lu: dict[str, Any] = {"inv": None, "mat": None}

    def newton() -> tuple[bool, int, list[float]]:
        """Newton from the current ``state`` for the current target; (converged, its, ||r||)."""
        norm = residual_norm(state.vec)
        counters["residual_evaluations"] += 1
        tolerance = max(rtol * norm, atol)
        history = [norm]
        iterations = 0
        while not norm <= tolerance:  # also leaves on NaN
            if iterations >= max_iterations or not math.isfinite(norm):
                return False, iterations, history
            t = time.perf_counter()
            with assembly_scope():
                lagrangian.AssembleLinearization(state.vec)
            timers["linearization"] += time.perf_counter() - t
            t = time.perf_counter()
            if lu["inv"] is not None and reuse_symbolic and lu["mat"] is lagrangian.mat:
                lu["inv"].Update()
            else:
                lu["inv"] = lagrangian.mat.Inverse(fes.FreeDofs(), inverse=inverse)
                lu["mat"] = lagrangian.mat
                counters["full_factorisations"] += 1
            timers["factor"] += time.perf_counter() - t
            t = time.perf_counter()
            update.data = lu["inv"] * residual  # residual holds r(state)
            timers["backsolve"] += time.perf_counter() - t
            iterations += 1
            counters["iterations"] += 1
            # The first iteration from a converged state (the tangent predictor) is always
            # taken whole: its residual jump (~10-100x, the volumetric term) is normal.
            search = line_search if iterations > 1 else "none"
            alpha = 1.0
            for _ in range(12):
                trial.data = state.vec - alpha * update
                new_norm = residual_norm(trial)
                counters["residual_evaluations"] += 1
                if math.isfinite(new_norm) and (
                    search == "none" or new_norm <= norm or alpha <= 1 / 64
                ):
                    break
                alpha *= 0.5
                counters["line_search_cuts"] += 1
            state.vec.data = trial
            norm = new_norm
            history.append(norm)
        return True, iterations, history

    # Converged states: ``previous`` at volume v_last, ``previous2`` one increment before.
    records: list[dict[str, Any]] = []
    failure: str | None = None
    failed_history: list[float] = []
    newton_s = 0.0
    increments = {"last": 0.0}

    def advance(v_from: float, v_to: float, depth: int) -> tuple[bool, int, int, list[float]]:
        """Converge at v_to from the converged state at v_from, bisecting on failure."""
        nonlocal failed_history
        target.Set(v_to / 8.0)
        if predictor == "secant" and increments["last"] > 0.0:
            ratio = (v_to - v_from) / increments["last"]
            state.vec.data = previous + ratio * (previous - previous2)
        else:
            state.vec.data = previous
        ok, its, history = newton()
        if ok:
            previous2.data = previous
            previous.data = state.vec
            increments["last"] = v_to - v_from
            return True, its, 1, history
        counters["failed_attempts"] += 1
        counters["wasted_iterations"] += its
        failed_history = history
        if depth >= max_bisections:
            return False, its, 1, history
        v_mid = 0.5 * (v_from + v_to)
        ok1, its1, n1, _ = advance(v_from, v_mid, depth + 1)
        if not ok1:
            return False, its + its1, 1 + n1, history
        ok2, its2, n2, history2 = advance(v_mid, v_to, depth + 1)
        return ok2, its + its1 + its2, 1 + n1 + n2, history2

    with TaskManager() if threads > 1 and taskmanager_scope == "run" else _NullContext():
        v_last = v_ref
        for step, v_full in enumerate(step_volumes(steps, inner_radius), start=1):
            v_full = float(v_full)
            t_newton = time.perf_counter()
            ok, iterations, attempts, history = advance(v_last, v_full, 0)
            newton_s += time.perf_counter() - t_newton
            if not ok:
                failure = (
                    f"step {step}: Newton did not converge after {max_bisections} bisections "
                    f"(last ||r|| = {failed_history[-1]:.3e})"
                )
                break
            v_last = v_full
            pressure = float(state.components[1].vec[0])
            exact = float(thick_sphere_pressure(v_full, inner_radius, outer_radius, mu))
            records.append(
                {
                    "step": step,
                    "volume_ratio": v_full / v_ref,
                    "volume": v_full,
                    "volume_h": 8.0 * volume_functional.Energy(state.vec),
                    "pressure": pressure,
                    "exact": exact,
                    "rel_error": abs(pressure - exact) / abs(exact),
                    "newton_iterations": iterations,  # incl. failed attempts of this step
                    "newton_solves": attempts,  # > 1: the increment was bisected
                    "residual_history": history,  # of the last (converged) solve
                }
            )
            if verbose:
                print(
                    f"  step {step:2d} V/V0 = {v_full / v_ref:.4f}  p = {pressure:.7f}  "
                    f"exact = {exact:.7f}  err = {records[-1]['rel_error']:.2e}  "
                    f"its = {iterations} ({attempts} solves)  |r| {history[0]:.1e} -> "
                    f"{history[-1]:.1e}",
                    flush=True,
                )
    wall_time_s = time.perf_counter() - t_start

    la_max, v_max, p_max = thick_sphere_pressure_maximum(inner_radius, outer_radius, mu)
    iteration_s = sum(timers.values())
    result: dict[str, Any] = {
        "peer": PEER,
        "ngsolve_version": ngsolve.__version__,
        "order": order,
        "maxh": maxh,
        "dofs": fes.ndof,  # 3 x scalar P2 dofs (incl. symmetry-constrained) + 1 for p
        "free_dofs": int(free.sum()),
        "elements": mesh.ne,
        "steps": steps,
        "completed_steps": len(records),
        "kappa_ratio": kappa_ratio,
        "threads": threads,
        "taskmanager_scope": taskmanager_scope if threads > 1 else None,
        "blas_threads_env": os.environ.get("OPENBLAS_NUM_THREADS"),
        "inverse": inverse,
        "predictor": predictor,
        "line_search": line_search,
        "reuse_symbolic": reuse_symbolic,
        "compile_cf": compile_cf,
        "quadrature_degree": quadrature_degree,
        "quadrature_points_per_tet": tet_points,
        "rtol": rtol,
        "atol": atol,
        "max_iterations": max_iterations,
        "max_bisections": max_bisections,
        "newton_iterations": counters["iterations"],  # all, incl. failed attempts
        "failed_attempts": counters["failed_attempts"],
        "wasted_iterations": counters["wasted_iterations"],
        "bisected_steps": sum(1 for r in records if r["newton_solves"] > 1),
        "residual_evaluations": counters["residual_evaluations"],
        "line_search_cuts": counters["line_search_cuts"],
        "full_factorisations": counters["full_factorisations"],
        "wall_time_s": wall_time_s,
        "mesh_s": mesh_s,
        "setup_s": setup_s,
        "newton_s": newton_s,
        "residual_s": timers["residual"],
        "linearization_s": timers["linearization"],
        "factor_s": timers["factor"],
        "backsolve_s": timers["backsolve"],
        # assembly = residual vectors + tangent matrices; solve = LU factorisation + backsolve
        "assembly_s": timers["residual"] + timers["linearization"],
        "solve_s": timers["factor"] + timers["backsolve"],
        "time_per_iteration_s": iteration_s / max(counters["iterations"], 1),
        "loadavg_start": load_start[0],
        "loadavg_end": os.getloadavg()[0],
        "initial_cavity_rel_error": cavity0_h / v_ref - 1.0,
        "exact_max": {"inner_stretch": la_max, "volume": v_max, "pressure": p_max},
        "failure": failure,
        "failed_step_residuals": failed_history,
    }
    if not records:
        result.update(max_rel_error=None, error_at_pmax=None, records=[])
        return result

    volumes = np.array([r["volume"] for r in records])
    pressures = np.array([r["pressure"] for r in records])
    exacts = np.array([r["exact"] for r in records])
    errors = np.array([r["rel_error"] for r in records])
    reference = radial_reference_pressure(volumes, kappa_ratio, inner_radius, outer_radius, mu)
    disc = np.abs(pressures - reference) / np.abs(reference)
    for rec, ref, err in zip(records, reference, disc, strict=True):
        rec["compressible_reference"] = float(ref)
        rec["disc_error"] = float(err)
    nearest = int(np.argmin(np.abs(step_volumes(steps, inner_radius) - v_max)))
    result.update(
        max_rel_error=float(errors.max()),
        max_rel_error_step=int(records[int(errors.argmax())]["step"]),
        max_disc_error=float(disc.max()),
        records=records,
    )
    if nearest >= len(records):  # the path stopped before the maximum
        result.update(error_at_pmax=None, disc_error_at_pmax=None)
        return result
    result.update(
        error_at_pmax=float(errors[nearest]),
        signed_error_at_pmax=float((pressures[nearest] - exacts[nearest]) / exacts[nearest]),
        pmax_step=int(records[nearest]["step"]),
        pmax_step_volume_ratio=float(volumes[nearest] / v_ref),
        disc_error_at_pmax=float(disc[nearest]),
        compressibility_error_at_pmax=float(
            (reference[nearest] - exacts[nearest]) / exacts[nearest]
        ),
    )
    if failure is None and 0 < int(np.argmax(pressures)) < len(pressures) - 1:
        v_h, p_h = _interpolated_maximum(volumes, pressures)
        _, p_e = _interpolated_maximum(volumes, exacts)
        _, p_c = radial_reference_maximum(kappa_ratio, inner_radius, outer_radius, mu)
        result["interp_max"] = {
            "volume": v_h,
            "pressure": p_h,
            "rel_error": abs(p_h - p_max) / p_max,
            "volume_rel_error": abs(v_h - v_max) / v_max,
            # the same spline through the exact samples: the interpolation floor
            "exact_samples_rel_error": abs(p_e - p_max) / p_max,
            "compressible_max": p_c,
            "disc_rel_error": abs(p_h - p_c) / p_c,
        }
    return result


# ----------------------------------------------------------------------------------------
# Study driver: each case in its own process, thread counts fixed from process start.


def _run_case_subprocess(case: dict[str, Any]) -> dict[str, Any]:
    case = dict(case)
    threads = int(case.get("threads", 1))
    blas_threads = int(case.pop("blas_threads", threads))
    env = dict(os.environ)
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[name] = str(blas_threads)
    proc = subprocess.run(
        [sys.executable, str(HERE), "--worker", json.dumps(case)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        return {"peer": PEER, **case, "failure": f"worker exit {proc.returncode}: {proc.stderr}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def print_table(results: list[dict[str, Any]]) -> None:
    """One line per case. Errors relative; 'disc' against the compressible reference."""
    header = (
        f"{'maxh':>5} {'k/mu':>6} {'q':>2} {'thr':>3} {'blas':>4} {'pred':>8} "
        f"{'dofs':>6} {'its':>4} "
        f"{'wall s':>7} {'s/it':>7} {'asm s':>7} {'lin s':>7} {'res s':>6} {'fac s':>7} "
        f"{'bsol s':>6} {'err@Pmax':>9} {'interpMax':>9} {'maxErr':>8} {'disc@Pmax':>9}"
    )
    print(header)
    print("-" * len(header))
    for r in results:
        interp = (r.get("interp_max") or {}).get("rel_error")
        print(
            f"{r.get('maxh', 0):5.3f} {r.get('kappa_ratio', 0):6.0f} "
            f"{r.get('quadrature_degree') or 2:2d} {r.get('threads', 0):3d} "
            f"{r.get('blas_threads_env') or '-':>4} "
            f"{r.get('predictor', 'previous'):>8} {r.get('dofs', 0):6d} "
            f"{r.get('newton_iterations', 0):4d} {_fmt(r.get('wall_time_s'), '7.2f')} "
            f"{_fmt(r.get('time_per_iteration_s'), '7.4f')} {_fmt(r.get('assembly_s'), '7.2f')} "
            f"{_fmt(r.get('linearization_s'), '7.2f')} {_fmt(r.get('residual_s'), '6.2f')} "
            f"{_fmt(r.get('factor_s'), '7.2f')} {_fmt(r.get('backsolve_s'), '6.2f')} "
            f"{_fmt(r.get('error_at_pmax'), '9.2e')} {_fmt(interp, '9.2e')} "
            f"{_fmt(r.get('max_rel_error'), '8.1e')} {_fmt(r.get('disc_error_at_pmax'), '9.2e')}"
            + (f"  FAILED: {r['failure'][:80]}" if r.get("failure") else "")
        )


def _study_cases(quick: bool) -> list[dict[str, Any]]:
    """The study: mesh sizes x threads x quadrature x kappa. ``blas_threads`` is the
    OPENBLAS/OMP thread count of the worker process (default: ``threads``)."""
    base = {"order": 2, "steps": 30}
    if quick:
        return [{**base, "maxh": 0.3, "kappa_ratio": 1000.0, "threads": 1}]
    k3 = {**base, "kappa_ratio": 1000.0}
    cases = []
    for maxh in (0.3, 0.2, 0.15, 0.1, 0.07):  # NGSolve default quadrature, 1 thread
        cases.append({**k3, "maxh": maxh, "threads": 1})
    for maxh in (0.3, 0.15, 0.1):  # 2 threads: TaskManager(2) with 2 or 1 BLAS threads
        cases.append({**k3, "maxh": maxh, "threads": 2})
        cases.append({**k3, "maxh": maxh, "threads": 2, "blas_threads": 1})
    cases.append({**k3, "maxh": 0.15, "threads": 1, "blas_threads": 2})
    for maxh in (0.3, 0.15, 0.1, 0.07):  # 14-point rule
        cases.append({**k3, "maxh": maxh, "threads": 1, "quadrature_degree": 4})
    for maxh in (0.3, 0.2, 0.15, 0.1):  # compressibility error: kappa = 1e4 mu
        cases.append({**base, "maxh": maxh, "kappa_ratio": 1e4, "threads": 1})
    for maxh in (0.15, 0.1):
        cases.append(
            {**base, "maxh": maxh, "kappa_ratio": 1e4, "threads": 1, "quadrature_degree": 4}
        )
    cases.append({**k3, "maxh": 0.15, "threads": 1, "predictor": "secant"})
    return cases


def _cheapest(
    results: list[dict[str, Any]], key: str, kappa_ratio: float, quadrature_degree: int | None
) -> dict | None:
    ok = [
        r
        for r in results
        if r.get("threads") == 1
        and r.get("blas_threads_env") in (None, "1")
        and r.get("kappa_ratio") == kappa_ratio
        and r.get("predictor", "previous") == "previous"
        and r.get("quadrature_degree") == quadrature_degree
        and not r.get("failure")
        and r.get(key) is not None
        and r[key] <= MATCHED_ACCURACY
    ]
    if not ok:
        return None
    best = min(ok, key=lambda r: r["wall_time_s"])
    return {
        "criterion": (
            f"{key} <= {MATCHED_ACCURACY:g}, kappa = {kappa_ratio:g} mu, 1 thread, "
            f"quadrature degree {quadrature_degree or 'default (2)'}"
        ),
        **{k: best[k] for k in ("maxh", "dofs", "wall_time_s", "newton_iterations", key)},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the study (or one worker case), print the table, write the JSON results."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", help="JSON dict of run() keyword arguments (internal)")
    parser.add_argument("--quick", action="store_true", help="one small case only")
    parser.add_argument("--output", type=Path, default=RESULT_PATH)
    args = parser.parse_args(argv)

    reason = ngsolve_missing()
    if reason is not None:
        print(f"SKIPPED: {reason}", file=sys.stderr)
        return SKIP_EXIT_CODE

    if args.worker:
        print(json.dumps(run(**json.loads(args.worker))))
        return 0

    results = []
    for case in _study_cases(args.quick):
        print(f"running {case} ...", flush=True)
        results.append(_run_case_subprocess(case))
    print()
    print_table(results)

    matched = {
        f"{key}_kappa{kappa:g}_q{q or 'default'}": _cheapest(results, key, kappa, q)
        for key in ("error_at_pmax", "disc_error_at_pmax")
        for kappa in (1000.0, 1e4)
        for q in (None, 4)
    }
    v_max = thick_sphere_pressure_maximum(INNER_RADIUS, OUTER_RADIUS, MU)[1]
    compressibility = {
        f"{k:g}": float(
            radial_reference_pressure([v_max], k)[0]
            / thick_sphere_pressure(v_max, INNER_RADIUS, OUTER_RADIUS, MU)
            - 1.0
        )
        for k in (1e3, 1e4)
    }
    print("\ncompressibility error at V_max (compressible radial reference vs exact):")
    for k, value in compressibility.items():
        print(f"  kappa = {k} mu: {value:+.3e}")
    print(f"matched accuracy (cheapest, error <= {MATCHED_ACCURACY:g} at the maximum step):")
    for name, best in matched.items():
        print(f"  {name}: {best}")
    payload = {
        "peer": PEER,
        "benchmark": "thick_sphere_volume_control",
        "solver": results[0].get("inverse", "umfpack") if results else "umfpack",
        "compressibility_error_at_vmax": compressibility,
        "matched_accuracy": matched,
        "results": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The mid-surface shell (workbench/shell.py) against exact solutions and the solid model.

- Membrane: the octant of a thin sphere (R = 1, t = 0.05, mu = 1) inflated under volume control
  through its pressure maximum, against the exact incompressible thick-sphere pressure with inner
  and outer radii R -+ t/2. The shell theory's own error is O((t/R)^2): measured 1.3e-3 at
  t/R = 0.05 (5.1e-3 at 0.1, 2.2e-4 at 0.02), the same at h = 0.15 and 0.075.
- Bending: a clamped circular plate (a = 1, t = 0.01) under a small volume change, against
  Kirchhoff's p = 64 D w0 / a^4 with D = mu t^3 / 3 (incompressible); measured +5.1 % at
  h = 0.2 and +0.79 % at h = 0.1 (+0.04 % at h = 0.05; the shear correction is 1e-4).
- The reference dome inflated to V - V0 = 40 mm^3 (mesh 0.5) against the converged solid
  (P2-P1, mesh 0.35, two layers; benchmarks/results/thickness.json): max |dp| measured
  0.15 mbar = 2.1 % of the largest pressure, at every mesh 0.5 / 0.35 / 0.25.
"""

import json
import math
from pathlib import Path

import gmsh
import numpy as np
import pytest
from mpi4py import MPI

from geometry import CLAMP, SYMMETRY, TIP
from geometry.dome import _remove_orphans
from geometry.midsurface import build_midsurface_mesh
from workbench.actuator import ActuatorModel, ActuatorSettings, prisms_to_tets
from workbench.cavity import VolumeControl
from workbench.commands.run import load_scene
from workbench.config import SettingsError
from workbench.exact import thick_sphere_pressure
from workbench.materials import NeoHookean
from workbench.mesh_io import dolfinx_mesh_from_gmsh
from workbench.shell import ShellCavityProblem
from workbench.stepping import PathFollower, StepSettings

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "studies" / "scenes" / "eccentric_dome.toml"


def _surface_mesh(comm, build):
    """Mesh a surface on rank 0: cells tagged 1 (stiffness factor 1: the dome's forms)."""

    def run():
        build()
        gmsh.model.mesh.generate(2)
        gmsh.model.mesh.setOrder(2)
        return {}

    return dolfinx_mesh_from_gmsh(comm, run)[0]


def _octant(radius: float, size: float):
    occ = gmsh.model.occ
    gmsh.model.add("octant")
    vol = occ.addSphere(0, 0, 0, radius, angle1=0.0, angle2=math.pi / 2, angle3=math.pi / 2)
    occ.synchronize()
    faces = [f for _, f in gmsh.model.getBoundary([(3, vol)], oriented=False)]
    curved = [f for f in faces if min(abs(c) for c in occ.getCenterOfMass(2, f)) > 1e-3]
    _remove_orphans(2, curved)
    planes = {11: [], 12: [], 13: []}  # x = 0, y = 0, z = 0
    for _, c in gmsh.model.getEntities(1):
        lo, hi = gmsh.model.getParametrizationBounds(1, c)
        pts = np.reshape(gmsh.model.getValue(1, c, list(np.linspace(lo[0], hi[0], 5))), (-1, 3))
        for k in range(3):
            if np.all(np.abs(pts[:, k]) < 1e-9):
                planes[11 + k].append(c)
    gmsh.option.setNumber("Mesh.MeshSizeMax", size)
    gmsh.option.setNumber("Mesh.MeshSizeMin", size)
    gmsh.model.addPhysicalGroup(2, curved, 1)
    for tag, curves in planes.items():
        gmsh.model.addPhysicalGroup(1, curves, tag)


def _disc(radius: float, size: float):
    gmsh.model.add("disc")
    s = gmsh.model.occ.addDisk(0, 0, 0, radius, radius)
    gmsh.model.occ.synchronize()
    gmsh.option.setNumber("Mesh.MeshSizeMax", size)
    gmsh.option.setNumber("Mesh.MeshSizeMin", size)
    gmsh.model.addPhysicalGroup(2, [s], 1)
    gmsh.model.addPhysicalGroup(1, [c for _, c in gmsh.model.getEntities(1)], 2)


def _shell(comm, mesh, dirichlet, thickness, orientation, **kwargs):
    md = mesh
    return ShellCavityProblem(
        comm,
        md.mesh,
        md.facet_tags,
        NeoHookean(mu=1.0, kappa=1000.0, split="none"),
        thickness,
        orientation,
        dirichlet,
        VolumeControl(0.0),
        cell_tags=md.cell_tags,
        region_stiffness={1: 1.0},
        **kwargs,
    )


def _sphere_pressures(comm, R, t, stretches):
    """The octant's pressures at the inner stretches (volume control), and the exact ones."""
    A, B = R - t / 2, R + t / 2
    mesh = _surface_mesh(comm, lambda: _octant(R, 0.15))
    # symmetry planes: the normal displacement and (the exact solution has none) the rotation
    planes = [(11, [0, 3, 4]), (12, [1, 3, 4]), (13, [2, 3, 4])]
    normals = {11: (1.0, 0.0, 0.0), 12: (0.0, 1.0, 0.0), 13: (0.0, 0.0, 1.0)}
    v0 = 4.0 / 3.0 * math.pi * A**3
    pb = _shell(
        comm,
        mesh,
        planes,
        t,
        lambda X: X,
        frame_axis=(1.0, 1.0, -1.0),  # never parallel to the octant's normals
        symmetry_factor=8.0,
        rest_volume=v0,
        symmetry_planes=normals,
        name="shell_sphere",
    )
    assert pb.cavity_volume() == pytest.approx(v0, rel=1e-12)
    pressures, exact = [], []
    for stretch in stretches:
        pb.control.target = v0 * stretch**3
        assert pb.solve().converged
        exact.append(thick_sphere_pressure(pb.cavity_volume(), A, B, 1.0))
        pressures.append(pb.cavity_pressure())
    return np.array(pressures), np.array(exact)


@pytest.mark.mpi
@pytest.mark.mpi
def test_the_shells_positioned_jacobian_is_dolfinxs(comm, jacobian_assembly_check):
    # The shell's K - p V'' (P2 triangles, displacement and rotation fields, the symmetry
    # planes' conditions) at a random state under a cavity pressure: the same matrix as
    # DOLFINx assembles, with and without the conditions (workbench.assembly).
    R, t = 1.05, 0.1
    mesh = _surface_mesh(comm, lambda: _octant(R, 0.3))
    planes = [(11, [0, 3, 4]), (12, [1, 3, 4]), (13, [2, 3, 4])]
    pb = _shell(comm, mesh, planes, t, lambda X: X, frame_axis=(1.0, 1.0, -1.0),
                symmetry_factor=8.0, name="shell_jacobian")  # fmt: skip
    rng = np.random.default_rng(3 + comm.rank)
    pb.state.x.array[:] = 1e-3 * rng.standard_normal(pb.state.x.array.shape)
    pb.state.x.scatter_forward()
    pb.pressure.value = 0.01
    jacobian_assembly_check(pb.system, rtol=1e-13)


def test_a_thin_sphere_inflates_as_the_exact_thick_sphere(comm):
    stretches = np.linspace(1.1, 2.0, 10)  # the pressure maximum is at l_a ~ 1.4
    pressures, exact = _sphere_pressures(comm, 1.0, 0.05, stretches)
    assert 0 < int(np.argmax(pressures)) < len(pressures) - 1  # through the maximum
    assert np.abs(pressures / exact - 1.0).max() < 2e-3  # measured 1.3e-3 (the theory's)
    if comm.size > 1:  # the same mesh on one rank: the same pressures to solver tolerance
        alone, _ = _sphere_pressures(MPI.COMM_SELF, 1.0, 0.05, stretches)
        assert np.abs(alone / pressures - 1.0).max() < 1e-8


def test_a_clamped_plate_bends_as_kirchhoffs(comm):
    a, t, mu = 1.0, 0.01, 1.0
    rel = []
    for size in (0.2, 0.1):
        mesh = _surface_mesh(comm, lambda size=size: _disc(a, size))
        pb = _shell(
            comm, mesh, [(2, [0, 1, 2, 3, 4])], t, lambda X: np.tile([0.0, 0.0, 1.0], (len(X), 1))
        )
        dv = 1e-6
        pb.control.target = pb.cavity_volume() + dv
        assert pb.solve().converged
        # w = w0 (1 - r^2/a^2)^2: V = pi a^2 w0 / 3, p = 64 D w0 / a^4, D = mu t^3 / 3
        kirchhoff = 64.0 * (mu * t**3 / 3.0) * (3.0 * dv / (math.pi * a**2)) / a**4
        rel.append(pb.cavity_pressure() / kirchhoff - 1.0)
    assert 0.0 < rel[1] < 0.012  # measured +0.79 % (shear locking, O(h^2) at h / t = 10)
    assert rel[1] < rel[0] / 4  # measured +5.1 % -> +0.79 %


def test_the_dome_inflates_as_the_converged_solid(comm):
    settings = ActuatorSettings.from_scene(
        load_scene(SCENE, ["mesh.size=0.5", "model.formulation=shell"])
    )
    g = settings.geometry
    md, info = build_midsurface_mesh(comm, g, settings.mesh, "half")
    pb = ShellCavityProblem(
        comm,
        md.mesh,
        md.facet_tags,
        settings.material,
        g.t,
        lambda X: np.array([g.s, 0.0, 10.0 * g.h]) - X,
        [(CLAMP, [0, 1, 2, 3, 4]), (SYMMETRY, [1, 3])],
        VolumeControl(0.0),
        rest_volume=info["derived"]["cavity_volume"],
        symmetry_planes={SYMMETRY: (0.0, 1.0, 0.0)},
        symmetry_factor=2.0,
        cell_tags=md.cell_tags,
        region_stiffness={TIP: settings.tip_stiffness},
        name="shell_dome",
    )
    v0 = pb.cavity_volume()
    assert v0 == pytest.approx(info["derived"]["cavity_volume"], rel=1e-12)
    pb.control.target = v0
    samples = v0 + 40.0 * np.arange(1, 41) / 40
    pressure = {}

    def on_point(problem, point):
        if point.requested:
            pressure[point.control] = 1e4 * point.pressure

    path = PathFollower(
        pb, StepSettings(jump_guard=3.0, jump_floor=0.25), on_point=on_point, show_progress=False
    ).follow(samples, first_step=0.5)
    assert path.status == "complete"
    rows = json.loads((ROOT / "benchmarks/results/thickness.json").read_text())["rows"]
    solid = next(r for r in rows if r["label"] == "P2-P1 h0.35 L2")
    p_solid = np.array(solid["pressure_mbar"])
    p_shell = np.array([pressure[v] for v in samples])
    assert np.abs(p_shell - p_solid).max() < 0.03 * p_solid.max()  # measured 2.1 %
    assert p_shell[1] == pytest.approx(p_solid[1], rel=0.02)  # the first bump: -0.7 %


def _stiffness_at_rest(comm, overrides, dv=0.05):
    """dp/dV (mbar/mm^3) of the reference dome after a volume change of dv from rest."""
    settings = ActuatorSettings.from_scene(
        load_scene(SCENE, ["stability.mirror=false", "mesh.size=0.5", *overrides])
    )
    pb = ActuatorModel(comm, settings).problem
    pb.control.target = pb.cavity_volume() + dv
    assert pb.solve().converged
    return 1e4 * pb.cavity_pressure() / dv


def test_the_boundary_sections_are_part_of_the_shell_solid_difference(comm):
    # The dome's stiffness at rest (linear regime), mesh 0.5: the solid clamped along the base
    # circle's normals (the shell's clamp) is softer than the one clamped in the plane z = 0
    # (measured -0.56 %; -0.66 % at mesh 0.25), its tip region cut along the normals (the
    # shell's tip edge) softer again (-0.16 %), and the shell is closer to that solid of its
    # own boundaries (measured -0.81 %) than to the reference solid (-1.52 %); the rest is
    # the shell model.
    plane = _stiffness_at_rest(comm, [])
    normal = _stiffness_at_rest(comm, ["geometry.clamp=normal"])
    sections = _stiffness_at_rest(comm, ["geometry.clamp=normal", "geometry.tip_cut=normal"])
    shell = _stiffness_at_rest(comm, ["model.formulation=shell"])
    assert normal / plane - 1.0 == pytest.approx(-0.0056, abs=0.002)
    assert sections / normal - 1.0 == pytest.approx(-0.0016, abs=0.001)
    assert shell / sections - 1.0 == pytest.approx(-0.0081, abs=0.003)
    assert shell / plane - 1.0 == pytest.approx(-0.0152, abs=0.003)


def test_prisms_cut_into_conforming_tetrahedra():
    # two triangles sharing the edge (1, 2), numbered so that both cut cases occur
    tri = np.array([[0, 1, 2], [3, 2, 1]])
    n = 4
    tets = prisms_to_tets(tri, n)
    assert tets.shape == (6, 4)
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    pts = np.vstack([X, X + [0, 0, 1]])
    e = pts[tets[:, 1:]] - pts[tets[:, :1]]
    assert np.abs(np.linalg.det(e)).sum() / 6 == pytest.approx(1.0)  # two unit half-prisms
    faces = {}
    for tet in tets:
        for k in range(4):
            f = tuple(sorted(np.delete(tet, k)))
            faces[f] = faces.get(f, 0) + 1
    # the shared quadrilateral (1, 2, 6, 5) is cut alike from both sides: 2 faces seen twice,
    # and each prism's own internal faces twice; no face three times
    assert max(faces.values()) == 2
    assert sum(1 for v in faces.values() if v == 2) == 2 + 2 * 2


def test_the_mirror_map_carries_shell_states_between_the_half_and_the_full_model(
    mirror_map_check,
):
    # The full shell with mesh.mirror is the half's mesh plus its mirror image (it was meshed
    # freely, so the mirror follower stopped: "1515 dofs of the full model have no counterpart
    # in the half model"). Both inflated by 2 mm^3 from rest, solved tightly: the half state
    # extended by the mirror (u_y and theta_1 odd) is the full model's solution and the full
    # state restricted is the half's (measured 3.4e-14 mm of a largest displacement of
    # 0.10 mm, the pressures 1.5e-13 apart; bounds 1e-11). That needs the half model's normal
    # on the mirror plane kept in it (it was one side's average, leaning out by up to 5e-3:
    # 1.4e-7 mm, 1.7e-7 in pressure). The full state has no antisymmetric part (measured
    # 7e-16 mm, bound 1e-12).
    from workbench.cavity import VolumeControl as Volume

    models = {}
    for variant in ("half", "full"):
        settings = ActuatorSettings.from_scene(
            load_scene(
                SCENE,
                [
                    "mesh.size=0.5",
                    "model.formulation=shell",
                    "stability.mirror=false",
                    "solver.petsc.snes_atol=1e-13",
                    "solver.petsc.snes_rtol=1e-13",
                    f"model.variant={variant}",
                ],
            )
        )
        pb = ActuatorModel(MPI.COMM_WORLD, settings).problem
        pb.control = Volume(target=pb.cavity_volume() + 2.0)
        assert pb.solve().converged
        models[variant] = pb
    half, full = models["half"], models["full"]
    assert full.cavity_pressure() == pytest.approx(half.cavity_pressure(), rel=1e-11)
    mirror_map_check(half, full, 1e-11, 1e-12, 0.05)


def test_the_half_shells_section_is_its_thickness_times_the_meridian():
    # The frames draw the shell as prisms between its faces X +- t/2 N. A half model's nodal
    # normal on the mirror plane was the average over one side's cells and leaned out of the
    # plane (its y up to 5e-3 at mesh 0.5), which put the faces' vertices off y = 0 and made
    # the section y = 0 a jagged cut of those prisms (its area 1.3 % short of t x the
    # meridian's length at rest, 2.1 % over at mid-cycle). The normal is kept in the plane
    # (director_frame's symmetry_planes), so are the director and the faces: y = 0 (to
    # round-off) at rest and deformed, and the section's area is t x the meridian's length
    # (measured -0.09 %; tolerance 0.3 %).
    import pyvista as pv

    from postprocess.render import mirror_half

    settings = ActuatorSettings.from_scene(
        load_scene(SCENE, ["mesh.size=0.5", "model.formulation=shell", "stability.mirror=false"])
    )
    model = ActuatorModel(MPI.COMM_SELF, settings)
    model.store_frame()
    pb = model.problem
    pb.control.target = pb.cavity_volume() + 2.0
    assert pb.solve().converged
    model.store_frame()
    coords, tets = model.frame_mesh()
    frames = np.array(model._frames)
    n = len(coords) // 2
    mid = 0.5 * (coords[:n] + coords[n:])
    plane = np.abs(mid[:, 1]) < 1e-9
    assert plane.sum() > 10
    faces = np.concatenate([plane, plane])
    assert np.abs(coords[faces, 1]).max() < 1e-12
    assert np.abs((coords + frames[1])[faces, 1]).max() < 1e-12
    assert np.abs(frames[1]).max() > 0.01  # deformed (mm)
    meridian = mid[plane][np.argsort(mid[plane, 0])]
    length = np.linalg.norm(np.diff(meridian, axis=0), axis=1).sum()
    x, c, _ = mirror_half(coords, tets)
    eps = 1e-7 * float(np.ptp(x, axis=0).max())
    cut = pv.UnstructuredGrid({pv.CellType.TETRA: c}, x).slice(
        normal=(0.0, 1.0, 0.0), origin=(0.0, eps, 0.0)
    )
    area = cut.compute_cell_sizes(length=False, volume=False)["Area"].sum()
    assert area == pytest.approx(settings.geometry.t * length, rel=3e-3)


@pytest.mark.parametrize(
    "override, name",
    [
        ("geometry.profile=tangent_torus", "geometry.profile"),
        ("mesh.layers=2", "mesh.layers"),
        ("geometry.pillar=soft", "geometry.pillar"),
        ("model.thickness_points=7", "thickness_points"),
        ("geometry.clamp=plane", "geometry.clamp"),
        ("geometry.tip_cut=vertical", "geometry.tip_cut"),
    ],
)
def test_a_shell_scene_outside_what_the_shell_offers_is_rejected(override, name):
    with pytest.raises(SettingsError, match=name):
        ActuatorSettings.from_scene(load_scene(SCENE, ["model.formulation=shell", override]))


def _dynamic_sphere(comm, t, settings, rho, name):
    """The octant of the thin sphere (R = 1) with inertia and damping; (problem, terms)."""
    from workbench.dynamics import InertiaTerms

    terms = InertiaTerms(settings, rho)
    v0 = 4.0 / 3.0 * math.pi * (1.0 - t / 2) ** 3
    pb = _shell(
        comm,
        _surface_mesh(comm, lambda: _octant(1.0, 0.15)),
        [(11, [0, 3, 4]), (12, [1, 3, 4]), (13, [2, 3, 4])],
        t,
        lambda X: X,
        frame_axis=(1.0, 1.0, -1.0),
        symmetry_factor=8.0,
        rest_volume=v0,
        symmetry_planes={11: (1.0, 0.0, 0.0), 12: (0.0, 1.0, 0.0), 13: (0.0, 0.0, 1.0)},
        name=name,
        extra_residual=terms,
    )
    terms.compile(pb)
    return pb, terms


def _breathing_period(t: float, rho: float) -> float:
    # the incompressible sphere A = 1 - t/2 <= R <= B = 1 + t/2 (mu = 1): kinetic energy
    # 2 pi rho a^4 (1/a - 1/b) adot^2, stiffness 4 pi A^2 dP/da (12 mu / (rho R^2) as t -> 0)
    A, B = 1.0 - t / 2, 1.0 + t / 2
    omega2 = 4.0 * (1.0 - (A / B) ** 3) / (rho * A**2 * (1.0 - A / B))
    return 2.0 * math.pi / math.sqrt(omega2)


@pytest.mark.mpi
def test_a_thin_sphere_breathes_at_the_exact_period(comm):
    # The shell's inertia rho t (u'' . w + t^2/12 theta'' . theta_w): released from a static
    # state at V = 1.01 V0 under p = 0, Newmark average acceleration (rho_inf = 1), no damping,
    # 40 steps a period: the volume crosses V0 at T/4 and 5T/4. Measured: the period +0.28 %
    # of the exact incompressible thick sphere's (Newmark's elongation (omega dt)^2 / 12 =
    # 0.21 %), the first crossing +0.6 %, U + K constant within 8e-5 E0; tolerances 1 %, 2 %
    # and 1e-3.
    from workbench.dynamics import DynamicSettings, free_oscillation

    t, rho = 0.05, 1e-6
    period = _breathing_period(t, rho)
    dt = period / 40
    s = DynamicSettings(rayleigh_alpha=0.0, rayleigh_beta=0.0, rho_inf=1.0, dt_min=dt, dt_max=dt)
    pb, terms = _dynamic_sphere(comm, t, s, rho, "shell_breathing")
    res, crossings = free_oscillation(comm, pb, terms, s, 1.5 * period)
    assert res["status"] == "complete"
    a = res["arrays"]
    assert len(crossings) == 2
    assert crossings[0] == pytest.approx(0.25 * period, rel=0.02)
    assert crossings[1] - crossings[0] == pytest.approx(period, rel=0.01)
    energy = a["strain_energy"] + a["kinetic_energy"]
    assert np.ptp(energy) < 1e-3 * energy[0]


def test_the_shells_damping_dissipates_and_the_energy_balances(comm):
    # A fast ramp from V0 to 1.5 V0 in 5 breathing periods with alpha = beta = 1e-4 (beta on
    # the shell's membrane, bending and shear strain rates; beta omega / 2 = 0.17): pressure
    # work = strain + kinetic energy + damping dissipation + the integrator's A, with D > 0
    # and never decreasing. Measured: D = 1.3 % and max K = 0.38 % of W, max |A| = 3.5e-5 W
    # in 109 steps; tolerance 1e-3 W.
    from workbench.dynamics import DynamicSettings, run_flux_history

    t, rho = 0.05, 1e-6
    period = _breathing_period(t, rho)
    v0 = 4.0 / 3.0 * math.pi * (1.0 - t / 2) ** 3
    t_in = 5 * period
    s = DynamicSettings(
        rho_inf=1.0,
        flux_peak=2.0 * 0.5 * v0 / t_in,
        inflation_time=t_in,
        deflation_time=0.0,
        dt_min=1e-6,
        dt_max=1e-4,
    )
    pb, terms = _dynamic_sphere(comm, t, s, rho, "shell_damped")
    res = run_flux_history(comm, pb, terms, s, show_progress=False)
    assert res["status"] == "complete"
    a = res["arrays"]
    w = a["pressure_work"][-1]
    assert a["volume"][-1] == pytest.approx(1.5 * v0, rel=1e-8)
    assert a["damping_dissipation"][-1] > 0.01 * w
    assert np.all(np.diff(a["damping_dissipation"]) >= 0)
    assert np.max(a["kinetic_energy"]) > 1e-3 * w
    assert np.max(np.abs(a["algorithmic_dissipation"])) < 1e-3 * w

r"""The reference actuator scene: inflate and deflate the eccentric dome through its snaps.

Procedure (``workbench run studies/scenes/eccentric_dome.toml --out DIR``):

1. Mesh the dome (:mod:`geometry`), full or half (mirror plane y = 0) model; clamp the base
   ring, u_y = 0 on the mirror plane; the tip disc is ``tip_stiffness`` times stiffer (the pillar
   glued on it). ``model.formulation = "shell"``: its mid-surface instead
   (:mod:`geometry.midsurface`, :class:`workbench.shell.ShellCavityProblem`; the clamp also
   holds the director, the mirror plane its out-of-plane rotation; the pillar follows the tip
   region's mid-surface, the compression indicator both faces).
2. ``loading.method = "device"`` (the default): step each device's cycle under that device
   (:mod:`workbench.device_cycle`): volume control from rest to V - V0 = ``volume_change`` and
   back, then pressure and gas control if asked; where the device loses its branch (a limit
   point or a bifurcation, told by the inertia of the constrained tangent,
   :mod:`workbench.stability`) the snap is relaxed in pseudo-time (:mod:`workbench.relaxation`)
   and the cycle goes on from where it lands; a half model can hand over to the mirrored full
   model where its symmetry is lost (:mod:`workbench.mirror`). ``"path"``: one arc-length path
   (:mod:`workbench.arclength`), every device's cycle derived from it.
3. At every state: cavity pressure and volume, the pillar tip (rigid extension of the tip disc:
   best-fit rigid motion of the tip disc's upper face, applied to the pillar axis), its tilt,
   the mean equivalent strain of the two flanks, the shell's smallest principal stretch, the
   stored energy, the unstable-mode counts, Newton iterations, LUs, time.
4. Per device: jump points, snap-through and snap-back pressures, W_in, W_out, H, and the
   pillar-tip loop with its swept area (:func:`device_qois`); with ``fidelity.error_estimate``
   a second cycle on a coarser mesh gives a Richardson estimate of each (at the same time on
   its own ranks when there are two or more, :func:`_trace_fine_and_coarse`).
5. ``results.nc``, ``summary.json``, plots and pictures in ``DIR`` (:func:`write_results`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from workbench import MBAR, __version__
from workbench.arclength import ArcLengthFollower, ArcLengthSettings
from workbench.branching import BranchSettings, BranchSwitcher
from workbench.cavity import P_ATM, VolumeControl
from workbench.config import SettingsError, check_choice, check_keys, check_range, given_or_default
from workbench.device_cycle import CycleSettings, DeviceCycleRunner, empty_cycle, make_control
from workbench.dynamics import DynamicSettings
from workbench.hysteresis import along_path, device_cycle, loop_area
from workbench.log import info, progress
from workbench.materials import NeoHookean
from workbench.mirror import Discretisation, MirrorFollower, MirrorMap
from workbench.problem import CavityProblem, Formulation
from workbench.relaxation import RelaxationTerm
from workbench.shell import ShellCavityProblem
from workbench.stability import (
    AntisymmetricProbe,
    InertiaProbe,
    MirrorSchedule,
    assemble_unconstrained,
    classify,
)

SCENE_TABLES = [
    "scene",
    "geometry",
    "mesh",
    "model",
    "material",
    "loading",
    "path",
    "solver",
    "outputs",
    "fidelity",
    "stability",
    "dynamics",
    "branching",
    "cycle",
    "snap",
]

# A neo-Hookean half-space compressed in plane strain creases (folds into self-contact) at
# the principal stretch 0.646 (compressive strain 0.354; Hong, Zhao & Suo, Appl. Phys. Lett.
# 95, 111901, 2009), before its linear (Biot) instability at 0.544. The model has no contact:
# a shell compressed below this stretch has left the states it can represent faithfully.
CREASE_STRETCH = 0.646

# The paper's numbers (Li et al.; see shared/REFERENCE.md), for the printed comparison.
PAPER = {
    "snap_through_pressure_mbar": {"simulation": 41.0, "experiment": 36.0},
    "snap_back_pressure_mbar": {"simulation": 0.0, "experiment": 0.0},
    "hysteresis_ratio": {"simulation": 0.366},
    "W_in_mJ": {"simulation": 3.201},
    "W_out_mJ": {"simulation": 3.201 - 1.171},
    "swept_area_mm2": {"simulation": 28.647, "experiment": 28.144},
    "tip_extent_x_mm": {"simulation": 8.0},
    "tip_extent_y_mm": {"simulation": 5.0},
}


@dataclass
class ActuatorSettings:
    """The resolved actuator scene (mm, MPa, s).

    Attributes:
        geometry: Dome parameters (``[geometry]``).
        mesh: Mesh options (``[mesh]``).
        variant: ``"half"`` (mirror plane y = 0) or ``"full"``.
        formulation: Discretisation (``[model] formulation, degree, thickness_points``):
            the solid (``"mixed"``, ``"displacement"``) or the mid-surface ``"shell"``.
        material: Neo-Hookean solid (``[material]``).
        tip_stiffness: Stiffness factor of the tip disc (glued pillar), 1 = same silicone.
        volume_change: Inflate until V - V0 reaches this (mm^3).
        method: ``"device"``: each device's cycle stepped under that device, its snaps
            relaxed in pseudo-time (:mod:`workbench.device_cycle`); ``"path"``: the whole
            equilibrium path traced by arc length, the devices' cycles derived from it.
        first_volume_step: First (volume-controlled) step of the path method (mm^3).
        devices: Devices whose loading/unloading is derived.
        cycle: Stepping and snap relaxation of the device method (``[cycle]``, ``[snap]``).
        dead_volume: Gas device: syringe + tubing volume (mm^3).
        p_atm: Atmospheric pressure (MPa).
        path: Arc-length step control.
        length_scale: Displacement unit of the arc-length metric (mm).
        petsc: PETSc options of the solver (``[solver.petsc]``).
        jacobian_reuse: Rebuild the Jacobian only when the residual contracts by less than
            this factor per iteration (``[solver] jacobian_reuse``; 0 = plain Newton).
        max_jacobians: Fail fast: a step needing more fresh Jacobians is cut (0 = no limit).
        anderson_depth: Anderson mixing of the chord iterations over this many previous
            iterates (``[solver] anderson_depth``; 0 = plain chord iterations).
        fields: Write displacement fields (VTX .bp) for ParaView.
        frames: Store vertex displacements for pictures (``fields.nc``).
        error_estimate: Also run a coarser mesh and report Richardson error estimates.
        coarse_factor: Mesh-size ratio of that coarser run (at most the coarsest mesh the
            geometry admits, 2.5 t for P2).
        stability: Count unstable modes per device at every state (one LDL^T each).
        mirror_check: Half model: also count the antisymmetric modes (a second LDL^T).
        mirror_follow: Half model, device method: step the mirrored full model wherever an
            antisymmetric mode is unstable (``stability.mirror = "follow"``,
            :class:`workbench.mirror.MirrorFollower`).
        mirror_stride: The check factorises at every this many states, and at every state
            between two whose counts differ (:class:`workbench.stability.MirrorSchedule`);
            the follower counts every state.
        dynamics: The optional dynamic flux cycle (``[dynamics]``, :mod:`workbench.dynamics`).
        branching: Branch switching at bifurcations (``[branching]``,
            :mod:`workbench.branching`); needs the stability probe.
    """

    geometry: object
    mesh: object
    variant: str = "half"
    formulation: Formulation = field(default_factory=Formulation)
    material: NeoHookean = field(default_factory=NeoHookean)
    tip_stiffness: float = 100.0
    volume_change: float = 150.0
    method: str = "path"
    first_volume_step: float = 0.5
    devices: tuple[str, ...] = ("pressure", "volume", "gas")
    dead_volume: float = 400.0
    p_atm: float = P_ATM
    path: ArcLengthSettings = field(default_factory=ArcLengthSettings)
    length_scale: float = 0.1
    petsc: dict = field(default_factory=dict)
    jacobian_reuse: float = 0.0
    max_jacobians: int = 0
    anderson_depth: int = 0
    fields: bool = True
    frames: bool = True
    error_estimate: bool = False
    coarse_factor: float = 1.5
    stability: bool = True
    mirror_check: bool = True
    mirror_follow: bool = False
    mirror_stride: int = 2
    dynamics: DynamicSettings = field(default_factory=DynamicSettings)
    branching: BranchSettings = field(default_factory=BranchSettings)
    cycle: CycleSettings = field(default_factory=CycleSettings)

    @classmethod
    def from_scene(cls, scene: dict) -> ActuatorSettings:
        """Validate and resolve a scene dict (TOML tables); unknown keys are errors."""
        from geometry import DomeGeometry, MeshOptions
        from geometry import validate as validate_geometry

        check_keys("<scene file>", scene, SCENE_TABLES)
        check_keys("scene", scene.get("scene", {}), ["kind", "title"])
        geometry = DomeGeometry.from_dict(scene.get("geometry", {}))
        mesh = MeshOptions.from_dict(scene.get("mesh", {}))
        model = scene.get("model", {})
        check_keys(
            "model",
            model,
            [
                "variant",
                "formulation",
                "pressure_element",
                "degree",
                "tip_stiffness",
                "thickness_points",
            ],
        )
        variant = check_choice("model.variant", model.get("variant", "half"), ("half", "full"))
        formulation = Formulation(
            kind=check_choice(
                "model.formulation",
                model.get("formulation", Formulation.kind),
                ("mixed", "displacement", "shell"),
            ),
            degree=model.get("degree", mesh.order),
            pressure_element=given_or_default(model, Formulation, "pressure_element"),
            thickness_points=given_or_default(model, Formulation, "thickness_points"),
        )
        # before any gmsh call
        if formulation.kind == "shell":
            from geometry.midsurface import validate_midsurface

            given = scene.get("geometry", {})  # the shell's only clamp and tip edge
            geometry = replace(
                geometry,
                clamp=given.get("clamp", "normal"),
                tip_cut=given.get("tip_cut", "normal"),
            )

            validate_midsurface(geometry, mesh, variant)
            if mesh.layers != 1:
                raise SettingsError(
                    f"mesh.layers = {mesh.layers} must be 1 with model.formulation = 'shell' "
                    "(the shell integrates through the thickness: model.thickness_points)"
                )
        else:
            validate_geometry(geometry, mesh, variant)
        if formulation.degree != mesh.order:
            raise SettingsError(
                f"model.degree = {formulation.degree} must equal mesh.order = {mesh.order} "
                "(curved geometry of the same degree)"
            )
        material = NeoHookean.from_dict(scene.get("material", {}))
        loading = scene.get("loading", {})
        check_keys(
            "loading",
            loading,
            ["volume_change", "method", "first_volume_step", "devices", "dead_volume", "p_atm"],
        )
        method = check_choice("loading.method", loading.get("method", "path"), ("path", "device"))
        devices = tuple(loading.get("devices", ("pressure", "volume", "gas")))
        for d in devices:
            check_choice("loading.devices[]", d, ("pressure", "volume", "gas"))
        path_d = scene.get("path", {})
        check_keys(
            "path",
            path_d,
            [
                "length_scale",
                "max_step",
                "min_step",
                "growth",
                "cut",
                "easy_iterations",
                "easy_jacobians",
                "max_turn",
                "max_steps",
                "initial_step",
            ],
        )
        path = ArcLengthSettings(
            **{k: path_d[k] for k in path_d if k != "length_scale"},
        )
        check_range("path.max_step", path.max_step, 0.0, 1e3, low_open=True)
        check_range("path.max_steps", path.max_steps, 1, 100000)
        solver = scene.get("solver", {})
        check_keys("solver", solver, ["petsc", "jacobian_reuse", "max_jacobians", "anderson_depth"])
        outputs = scene.get("outputs", {})
        check_keys("outputs", outputs, ["fields", "frames"])
        fidelity = scene.get("fidelity", {})
        check_keys("fidelity", fidelity, ["error_estimate", "coarse_factor"])
        stability = scene.get("stability", {})
        check_keys("stability", stability, ["inertia", "mirror", "mirror_stride"])
        mirror = stability.get("mirror", True)
        if mirror not in (True, False, "follow"):
            raise SettingsError(
                f"stability.mirror = {mirror!r} must be true (count the antisymmetric modes), "
                "false or 'follow' (also step the mirrored full model where one is unstable)"
            )
        if mirror == "follow" and method != "device":
            raise SettingsError(
                "stability.mirror = 'follow' needs loading.method = 'device' (the path method "
                "cannot hand its path to the full model: use model.variant = 'full')"
            )
        if method == "device" and not stability.get("inertia", True):
            raise SettingsError(
                "loading.method = 'device' needs stability.inertia = true (the inertia count "
                "tells where a device loses its branch)"
            )
        return cls(
            geometry=geometry,
            mesh=mesh,
            variant=variant,
            formulation=formulation,
            material=material,
            tip_stiffness=check_range(
                "model.tip_stiffness", model.get("tip_stiffness", 100.0), 1e-3, 1e6
            ),
            volume_change=check_range(
                "loading.volume_change",
                loading.get("volume_change", 150.0),
                0.0,
                1e5,
                low_open=True,
            ),
            first_volume_step=check_range(
                "loading.first_volume_step",
                loading.get("first_volume_step", 0.5),
                0.0,
                1e3,
                low_open=True,
            ),
            method=method,
            devices=devices,
            dead_volume=check_range(
                "loading.dead_volume", loading.get("dead_volume", 400.0), 0.0, 1e7
            ),
            p_atm=check_range(
                "loading.p_atm", loading.get("p_atm", P_ATM), 0.0, 1.0, low_open=True
            ),
            path=path,
            length_scale=check_range(
                "path.length_scale", path_d.get("length_scale", 0.1), 0.0, 100.0, low_open=True
            ),
            petsc=dict(solver.get("petsc", {})),
            jacobian_reuse=check_range(
                "solver.jacobian_reuse", solver.get("jacobian_reuse", 0.0), 0.0, 1.0, high_open=True
            ),
            max_jacobians=int(
                check_range("solver.max_jacobians", solver.get("max_jacobians", 0), 0, 1000)
            ),
            anderson_depth=int(
                check_range("solver.anderson_depth", solver.get("anderson_depth", 0), 0, 20)
            ),
            fields=bool(outputs.get("fields", True)),
            frames=bool(outputs.get("frames", True)),
            error_estimate=bool(fidelity.get("error_estimate", False)),
            coarse_factor=check_range(
                "fidelity.coarse_factor",
                fidelity.get("coarse_factor", 1.5),
                1.0,
                4.0,
                low_open=True,
            ),
            stability=bool(stability.get("inertia", True)),
            mirror_check=mirror in (True, "follow"),
            mirror_follow=mirror == "follow" and variant == "half",
            mirror_stride=int(
                check_range("stability.mirror_stride", stability.get("mirror_stride", 2), 1, 100)
            ),
            dynamics=DynamicSettings.from_dict(scene.get("dynamics", {})),
            branching=BranchSettings.from_dict(
                scene.get("branching", {}), stability=bool(stability.get("inertia", True))
            ),
            cycle=CycleSettings.from_dict(scene.get("cycle", {}), scene.get("snap", {})),
        )


class ActuatorModel:
    """The meshed dome, its cavity problem and the per-state quantities of interest.

    Args:
        comm: Communicator.
        settings: Resolved scene.
        extra_residual: An extra residual term of the problem (the dynamics' inertia).
        relaxation: Add the pseudo-time term of :mod:`workbench.relaxation` (device method).
    """

    def __init__(
        self, comm: MPI.Comm, settings: ActuatorSettings, extra_residual=None, relaxation=False
    ):
        from geometry import CLAMP, SHELL, SYMMETRY, TIP, TIP_TOP, WETTED, build_actuator_mesh
        from geometry.midsurface import build_midsurface_mesh

        self.comm = comm
        self.settings = settings
        self.is_shell = is_shell = settings.formulation.kind == "shell"
        g = settings.geometry
        t0 = time.perf_counter()
        build = build_midsurface_mesh if is_shell else build_actuator_mesh
        mesh_data, self.mesh_info = build(comm, g, settings.mesh, settings.variant)
        self.time_mesh = time.perf_counter() - t0
        mesh = mesh_data.mesh
        self.mesh = mesh
        tdim = mesh.topology.dim
        half = settings.variant == "half"
        factor = 2.0 if half else 1.0
        # Dirichlet components: u_x, u_y, u_z (and the shell's director rotations theta_1,
        # theta_2, theta_1 turning the director out of the plane y = 0).
        clamp = [0, 1, 2, 3, 4] if is_shell else [0, 1, 2]
        symmetric, antisymmetric = ([1, 3], [0, 2, 4]) if is_shell else ([1], [0, 2])
        dirichlet = [(CLAMP, clamp)] + ([(SYMMETRY, symmetric)] if half else [])
        t0 = time.perf_counter()
        concave_side = np.array([g.s, 0.0, 10.0 * g.h])  # the shell's normal points up

        def cavity_problem(dirichlet_conditions, name, extra=None):
            common = {
                "dirichlet": dirichlet_conditions,
                "control": VolumeControl(target=0.0),
                "symmetry_factor": factor,
                "snes_options": settings.petsc,
                "cell_tags": mesh_data.cell_tags,
                "region_stiffness": {TIP: settings.tip_stiffness},
                "name": name,
                "extra_residual": extra,
            }
            if is_shell:
                return ShellCavityProblem(
                    comm,
                    mesh,
                    mesh_data.facet_tags,
                    settings.material,
                    thickness=g.t,
                    orientation=lambda X: concave_side - X,
                    wetted_side=-1,
                    frame_axis=(0.0, 1.0, 0.0),
                    thickness_points=settings.formulation.thickness_points,
                    quadrature_degree=settings.formulation.quadrature_degree or 4,
                    rest_volume=self.mesh_info["derived"]["cavity_volume"],
                    symmetry_planes={SYMMETRY: (0.0, 1.0, 0.0)} if half else None,
                    **common,
                )
            return CavityProblem(
                comm,
                mesh,
                mesh_data.facet_tags,
                settings.material,
                wetted_tags=[WETTED],
                formulation=settings.formulation,
                wall_volume=self.mesh_info["derived"]["rigid_wall_volume_term"] / factor,
                **common,
            )

        # The device method's snaps relax in pseudo-time: sigma M (u - u_k) (0 otherwise).
        self.relaxation = RelaxationTerm(settings.cycle.relaxation.metric) if relaxation else None
        if self.relaxation is not None and extra_residual is not None:
            raise ValueError("the relaxation term and another extra residual are exclusive")
        self.problem = cavity_problem(dirichlet, "actuator", extra_residual or self.relaxation)
        # Same mesh and space with the antisymmetric mirror condition: the symmetry check.
        self.mirror_problem = None
        if half and settings.stability and settings.mirror_check:
            self.mirror_problem = cavity_problem(
                [(CLAMP, clamp), (SYMMETRY, antisymmetric)], "mirror"
            )
        self.time_setup = time.perf_counter() - t0
        self.rest_volume = self.problem.cavity_volume()
        self.problem.control.target = self.rest_volume

        # Displacement in its own (collapsed) space, for the QoIs and outputs.
        pb = self.problem
        if settings.formulation.kind in ("mixed", "shell"):
            self.u_space, self._u_map = pb.space.sub(0).collapse()
        else:
            self.u_space, self._u_map = pb.space, np.arange(len(pb.state.x.array))
        self.u = fem.Function(self.u_space, name="displacement")
        fdim = tdim - 1
        if is_shell:  # the tip region's mid-surface moves as rigidly as its upper face
            tip_dofs = fem.locate_dofs_topological(
                self.u_space, tdim, mesh_data.cell_tags.find(TIP)
            )
        else:
            tip_dofs = fem.locate_dofs_topological(
                self.u_space, fdim, mesh_data.facet_tags.find(TIP_TOP)
            )
        bs = self.u_space.dofmap.index_map_bs
        n_owned_blocks = self.u_space.dofmap.index_map.size_local
        self._tip_blocks = tip_dofs[tip_dofs < n_owned_blocks]
        self._tip_X = self.u_space.tabulate_dof_coordinates()[self._tip_blocks]
        self._bs = bs
        derived = self.mesh_info["derived"]
        self.pillar_base = np.array(derived["pillar"]["base"])
        self.pillar_tip_ref = np.array(derived["pillar"]["tip"])
        self.pillar_axis = np.array(derived["pillar"]["axis"])

        # Flank strains: mean equivalent Green-Lagrange strain on x < x_mid and x > x_mid.
        X = ufl.SpatialCoordinate(mesh)
        u_ufl = pb.u_ufl
        if is_shell:  # the mid-surface's: membrane strain, thickness strain along the normal
            P = ufl.Identity(3) - ufl.outer(pb.cell_normal, pb.cell_normal)
            F_s = P + ufl.grad(u_ufl)
            alpha = pb.thickness_stretch_ufl
            E = 0.5 * (F_s.T * F_s - P + (alpha**2 - 1) * ufl.outer(pb.cell_normal, pb.cell_normal))
            # the faces' deformation gradients, where a bent shell is most compressed
            faces = [pb.deformation_gradient(zeta) for zeta in (-0.5 * g.t, 0.5 * g.t)]
        else:
            F = ufl.Identity(3) + ufl.grad(u_ufl)
            E = 0.5 * (F.T * F - ufl.Identity(3))
            faces = [F]
        E_dev = E - ufl.tr(E) / 3 * ufl.Identity(3)
        eq = ufl.sqrt(2.0 / 3.0 * ufl.inner(E_dev, E_dev) + 1e-30)
        x_mid = 0.5 * settings.geometry.s
        left = ufl.conditional(ufl.lt(X[0], x_mid), 1.0, 0.0)
        dx = ufl.Measure(
            "dx", domain=mesh, subdomain_data=mesh_data.cell_tags, metadata={"quadrature_degree": 2}
        )(SHELL)
        self._flank_forms = [
            fem.form(eq * left * dx),
            fem.form(left * dx),
            fem.form(eq * (1 - left) * dx),
            fem.form((1 - left) * dx),
        ]
        # Surface compression: C = F^T F at the corners and edge midpoints of each shell cell,
        # whose smallest eigenvalue is lambda_min^2. Left out: the tip disc, and the cells with
        # a vertex on the clamp (the clamped face's edges are corners of the domain, where the
        # strain is singular and grows with refinement).
        corners = np.vstack([np.zeros(tdim), np.eye(tdim)])
        edges = [(a, b) for a in range(tdim + 1) for b in range(a + 1, tdim + 1)]
        points = np.vstack([corners, [(corners[a] + corners[b]) / 2 for a, b in edges]])
        n_owned_cells = mesh.topology.index_map(tdim).size_local
        shell = mesh_data.cell_tags.find(SHELL)
        mesh.topology.create_connectivity(fdim, 0)
        mesh.topology.create_connectivity(0, tdim)
        clamp_vertices = dmesh.compute_incident_entities(
            mesh.topology, mesh_data.facet_tags.find(CLAMP), fdim, 0
        )
        at_clamp = dmesh.compute_incident_entities(mesh.topology, clamp_vertices, 0, tdim)
        shell = np.setdiff1d(shell[shell < n_owned_cells], at_clamp)
        self._shell_cells = shell.astype(np.int32)
        self._cauchy_green = [fem.Expression(Fk.T * Fk, points, comm=comm) for Fk in faces]
        self._stretch_X = fem.Expression(X, points, comm=comm).eval(mesh, self._shell_cells)
        self._frames: list[np.ndarray] = []
        self._p1 = None

    def enable_jacobian_reuse(self) -> None:
        """Apply the scene's ``[solver]`` Jacobian reuse, fail-fast and mixing settings (if any)."""
        s = self.settings
        if s.jacobian_reuse > 0.0 or s.max_jacobians:
            self.problem.system.enable_jacobian_reuse(
                s.jacobian_reuse, s.max_jacobians, s.anderson_depth
            )

    def sync_displacement(self) -> None:
        """Copy the displacement part of the state into :attr:`u`."""
        self.u.x.array[:] = self.problem.state.x.array[self._u_map]
        self.u.x.scatter_forward()

    def pillar(self) -> tuple[np.ndarray, float]:
        """Pillar tip position (mm) and tilt (deg, about y, + when the tip moves to +x).

        The tip disc's upper face moves (nearly) rigidly; its best-fit rotation R and
        translation (Kabsch) carry the pillar axis: tip = c + R (tip_ref - C).
        """
        self.sync_displacement()
        u = self.u.x.array.reshape(-1, self._bs)[self._tip_blocks]
        X_all = self.comm.gather(self._tip_X, root=0)
        x_all = self.comm.gather(self._tip_X + u, root=0)
        result = None
        if self.comm.rank == 0:
            X = np.concatenate(X_all)
            x = np.concatenate(x_all)
            if self.settings.variant == "half":  # mirror the half face: the fit sees the whole
                # disc, each node once (the nodes on the plane are their own images)
                mirror = np.array([1.0, -1.0, 1.0])
                off = np.abs(X[:, 1]) > 1e-9 * np.abs(X).max()
                X, x = np.vstack([X, X[off] * mirror]), np.vstack([x, x[off] * mirror])
            C, c = X.mean(axis=0), x.mean(axis=0)
            H = (X - C).T @ (x - c)
            U, _, Vt = np.linalg.svd(H)
            d = np.sign(np.linalg.det(Vt.T @ U.T))
            R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
            tip = c + R @ (self.pillar_tip_ref - C)
            axis = R @ self.pillar_axis
            tilt = math.degrees(math.atan2(axis[0], axis[2]))
            result = (tip, tilt)
        return self.comm.bcast(result, root=0)

    def flank_strains(self) -> tuple[float, float]:
        """Mean equivalent strain of the shallow (x < x_mid) and steep (x > x_mid) flank."""
        vals = [self.comm.allreduce(fem.assemble_scalar(f), op=MPI.SUM) for f in self._flank_forms]
        return vals[0] / vals[1], vals[2] / vals[3]

    def min_principal_stretch(self) -> tuple[float, np.ndarray]:
        """Smallest principal stretch of the shell and where it is (mm).

        lambda_min = sqrt(min eig C), C = F^T F, at the corners and edge midpoints of every
        shell cell (the points on the cell faces, where a bent shell is most compressed), the
        tip disc and the cells at the clamp left out; the location is in the reference
        configuration. A neo-Hookean surface compressed in plane strain creases at
        lambda = :data:`CREASE_STRETCH`.
        """
        local = (np.inf, np.zeros(3))
        X = self._stretch_X.reshape(-1, 3)
        for expression in self._cauchy_green:  # the shell: both faces
            C = expression.eval(self.mesh, self._shell_cells).reshape(-1, 3, 3)
            if len(C):
                lam2 = np.linalg.eigvalsh(C)[:, 0]
                i = int(np.argmin(lam2))
                stretch = math.sqrt(max(lam2[i], 0.0))
                if stretch < local[0]:
                    local = (stretch, X[i].copy())
        best = min(self.comm.allgather(local), key=lambda v: v[0])
        return best[0], best[1]

    def _vertex_fields(self, *functions) -> list[np.ndarray] | None:
        """Owned P1 vertex values of P1 Functions, gathered in global order on rank 0."""
        imap = self._p1.dofmap.index_map
        n = imap.size_local
        glob = imap.local_to_global(np.arange(n, dtype=np.int32))
        parts = self.comm.gather([glob] + [f.x.array.reshape(-1, 3)[:n] for f in functions], 0)
        if self.comm.rank != 0:
            return None
        out = [np.zeros((imap.size_global, 3)) for _ in functions]
        for glob_k, *values in parts:
            for o, v in zip(out, values, strict=True):
                o[glob_k] = v
        return out

    def store_frame(self) -> None:
        """Keep the vertex displacement of this state (rank 0 gathers) for pictures.

        The shell is drawn as the solid it stands for: its faces X +- t/2 N move to
        x +- t/2 d (u -+ t/2 (d - N)), the prisms between them cut into tetrahedra
        (:meth:`frame_mesh`).
        """
        if self._p1 is None:
            self._p1 = fem.functionspace(self.mesh, ("Lagrange", 1, (3,)))
            self._p1_u = fem.Function(self._p1)
            if self.is_shell:
                pb = self.problem
                points = self._p1.element.interpolation_points
                self._p1_N, self._p1_d = fem.Function(self._p1), fem.Function(self._p1)
                self._p1_N.interpolate(pb.normal)
                self._director = fem.Expression(pb.director_ufl, points, comm=self.comm)
        self.sync_displacement()
        self._p1_u.interpolate(self.u)
        if not self.is_shell:
            values = self._vertex_fields(self._p1_u)
            if values is not None:
                self._frames.append(values[0])
            return
        self._p1_d.interpolate(self._director)
        self._p1_d.x.array[:] -= self._p1_N.x.array  # d - N
        values = self._vertex_fields(self._p1_u, self._p1_d)
        if values is not None:
            u, turn = values
            half = 0.5 * self.settings.geometry.t
            self._frames.append(np.vstack([u - half * turn, u + half * turn]))

    def frame_mesh(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Vertex coordinates and tetrahedra (global P1 numbering) on rank 0.

        The shell's: vertices X - t/2 N (0..n-1) and X + t/2 N (n..2n-1); each prism
        (b0, b1, b2, b0 + n, b1 + n, b2 + n) cut into three tetrahedra, every quadrilateral
        face's diagonal through its lowest-numbered vertex (so that neighbours agree).
        """
        imap = self._p1.dofmap.index_map
        n = imap.size_local
        coords = self._p1.tabulate_dof_coordinates()[:n]
        glob = imap.local_to_global(np.arange(n, dtype=np.int32))
        num_cells = self.mesh.topology.index_map(self.mesh.topology.dim).size_local
        cells = self._p1.dofmap.list[:num_cells]
        cells_glob = imap.local_to_global(cells.ravel()).reshape(cells.shape)
        parts = self.comm.gather((glob, coords, cells_glob), root=0)
        normals = self._vertex_fields(self._p1_N) if self.is_shell else None
        if self.comm.rank != 0:
            return None
        out = np.zeros((imap.size_global, 3))
        for g, c, _ in parts:
            out[g] = c
        cells = np.concatenate([p[2] for p in parts])
        if not self.is_shell:
            return out, cells
        normal = normals[0]
        half = 0.5 * self.settings.geometry.t
        total = imap.size_global
        return np.vstack([out - half * normal, out + half * normal]), prisms_to_tets(cells, total)


def prisms_to_tets(triangles: np.ndarray, offset: int) -> np.ndarray:
    """Tetrahedra of the prisms (b0, b1, b2, b0 + offset, ...) over triangles (conforming).

    Each triangle is rotated to start at its lowest vertex b0; the quadrilateral face opposite
    b0 is cut along b1-t2 if b1 < b2, else along b2-t1, and the faces through b0 along the
    diagonals through b0 (Dompierre et al. 1999: neighbours cut a shared face alike).
    """
    tri = np.asarray(triangles, dtype=np.int64)
    first = np.argmin(tri, axis=1)
    rolled = np.stack([np.roll(t, -k) for t, k in zip(tri, first, strict=True)])
    b0, b1, b2 = rolled.T
    t0, t1, t2 = b0 + offset, b1 + offset, b2 + offset
    low = (b1 < b2)[:, None]
    first_cut = np.stack([b0, b1, b2, t2], axis=1), np.stack([b0, b1, t2, t1], axis=1)
    second_cut = np.stack([b0, b1, b2, t1], axis=1), np.stack([b0, t1, b2, t2], axis=1)
    top = np.stack([b0, t1, t2, t0], axis=1)
    return np.concatenate(
        [
            np.where(low, first_cut[0], second_cut[0]),
            np.where(low, first_cut[1], second_cut[1]),
            top,
        ]
    )


DEVICE_CODES = {"volume": 0, "pressure": 1, "gas": 2, "arclength": 3}


def trace(
    comm: MPI.Comm, settings: ActuatorSettings, show_progress: bool = True, out: Path | None = None
) -> dict:
    """Build the model, run every device's cycle (or trace the path). Same dict on all ranks."""
    t_start = time.perf_counter()
    device_method = settings.method == "device"
    model = ActuatorModel(comm, settings, relaxation=device_method)
    pb = model.problem
    model.enable_jacobian_reuse()
    v0 = model.rest_volume
    records: list[dict] = []
    models = [model]  # the half model and, once the mirror follower needs it, the full one
    timing = {"stability": 0.0, "jacobians": 0}
    writer = None
    if settings.fields and out is not None:
        from dolfinx.io import VTXWriter

        writer = VTXWriter(comm, str(out / "displacement.bp"), [model.u], engine="BP4")
    gas = (settings.dead_volume, settings.p_atm)
    probes = []  # (probe, its matrix block) of each model, destroyed at the end
    schedules = []  # the antisymmetric probe's schedule of each half model

    def recorder(m: ActuatorModel, shift: dict | None = None, mirror_map=None):
        """The ``observe`` of model ``m``: one record per state (index, negative pivots).

        ``shift`` is added to the negative pivots (the full model's counts in the half
        model's frame); with ``mirror_map`` the pictures and fields show the state's part on
        y >= 0 in the half model (every frame on one mesh).
        """
        probe = InertiaProbe(m.problem) if settings.stability else None
        block = probe.matrix.duplicate() if probe is not None else None
        probes.append((probe, block))
        mirror_probe = mirror_schedule = None
        if m.mirror_problem is not None:
            mirror_probe = AntisymmetricProbe(m.problem, m.mirror_problem)
            probes.append((mirror_probe, None))
            # The follower hands over at the first unstable state: it counts every one.
            stride = 1 if settings.mirror_follow else settings.mirror_stride
            mirror_schedule = MirrorSchedule(mirror_probe, records, stride)
            schedules.append(mirror_schedule)
        shift = {} if shift is None else shift

        def observe(problem, point) -> tuple[int, int]:
            tip, tilt = m.pillar()
            left, right = m.flank_strains()
            lam_min, lam_at = m.min_principal_stretch()
            t_probe = time.perf_counter()
            n_neg = n_anti = -1
            counted = 0
            device = point.device if point.device in ("volume", "pressure", "gas") else "volume"
            if probe is not None:
                # One assembly of K per state (where the mirror probe is due, or where the
                # probe factorises); each probe applies its own Dirichlet rows and border.
                field_block = None
                if mirror_probe is not None and mirror_schedule.due(len(records)):
                    field_block = assemble_unconstrained(problem, block)
                n_neg = point.negative_pivots  # counted by the branch switcher, if it runs
                if n_neg is None:  # the Newton solver's LDL^T, where it stands for the state
                    n_neg = probe.newton_count(device, field_block)
                if n_neg is None:
                    if field_block is None:
                        field_block = assemble_unconstrained(problem, block)
                    n_neg = probe.negative_pivots(field_block, device, gas)
                if device == "volume":
                    probe.note_recorded(n_neg)
                n_neg += shift.get(device, 0)
                if mirror_probe is not None:
                    n_anti, counted = mirror_schedule.count(len(records), field_block)
            timing["stability"] += time.perf_counter() - t_probe
            jacobians = sum(mm.problem.system.timings.jacobians for mm in models)
            records.append(
                {
                    "negative_pivots": n_neg,
                    # -1: not counted (no mirror probe, or a state of the full model)
                    "antisymmetric_negative_pivots": n_anti,
                    # 1: factorised at this state; 0: its neighbours' (MirrorSchedule)
                    "antisymmetric_counted": int(counted),
                    "full_model": int(m is not model),
                    "device": DEVICE_CODES[point.device],
                    "cavity_volume": point.volume,
                    "pressure": point.pressure,
                    "control": point.control,
                    "newton_iterations": point.iterations,
                    # Fresh Jacobians (= numerical LU factorisations) since the previous
                    # state, failed steps and snaps included: with Jacobian reuse the cost of
                    # a state.
                    "jacobians": jacobians - timing["jacobians"],
                    "step_wall_time": point.wall_time,
                    "predictor_error": point.correction,
                    "pillar_tip_x": tip[0],
                    "pillar_tip_y": tip[1],
                    "pillar_tip_z": tip[2],
                    "tilt_deg": tilt,
                    "flank_strain_shallow": left,
                    "flank_strain_steep": right,
                    "min_principal_stretch": lam_min,
                    "min_stretch_x": lam_at[0],
                    "min_stretch_y": lam_at[1],
                    "min_stretch_z": lam_at[2],
                    "strain_energy": problem.strain_energy(),
                }
            )
            if mirror_map is not None and (settings.frames or writer is not None):
                half_state = model.problem.state
                n = model.problem.system.n_owned
                half_state.x.array[:n] = mirror_map.restrict(problem.get_state())[:n]
                half_state.x.scatter_forward()
            if settings.frames:
                model.store_frame()
            if writer is not None:
                model.sync_displacement()
                writer.write(float(len(records)))
            info(
                comm,
                f"  state {len(records):3d} ({point.device}"
                f"{', full model' if m is not model else ''}): V - V0 = "
                f"{point.volume - v0:9.4f} mm^3, p = {point.pressure / MBAR:8.3f} mbar, tip z = "
                f"{tip[2]:7.3f} mm, tilt = {tilt:6.2f} deg, lambda_min = {lam_min:.3f}, "
                f"{point.iterations} its, "
                f"{records[-1]['jacobians']} LUs"
                + (
                    f", predictor off by {point.correction:.3g} mm" if point.correction >= 0 else ""
                ),
            )
            timing["jacobians"] = jacobians
            return len(records) - 1, n_neg

        return observe, probe

    observe, probe = recorder(model)
    mirror = None
    if device_method and settings.mirror_follow:
        mirror = MirrorFollower(
            Discretisation(pb, model.relaxation, probe, observe),
            lambda offset: _full_model(comm, settings, model, offset, models, recorder),
            records,
        )
    t0 = time.perf_counter()
    if device_method:
        outcome = _run_device_cycles(
            comm, settings, model, probe, observe, records, show_progress, mirror
        )
    else:
        outcome = _trace_path(comm, settings, model, probe, observe, records, show_progress)
    t_probe = time.perf_counter()
    for schedule in schedules:
        schedule.finish()  # the last state, if it was skipped
    timing["stability"] += time.perf_counter() - t_probe
    t_path = time.perf_counter() - t0
    if writer is not None:
        writer.close()
    if outcome["status"] != "complete" and records:
        outcome["message"] += "; " + compression_note(records[-1])

    arrays = {k: np.array([r[k] for r in records]) for k in records[0]}
    # The arc length of the path method, the control variable of the device method.
    arrays["arc_length" if not device_method else "control"] = arrays.pop("control")
    if device_method:
        stability = _device_stability(arrays, outcome, settings.devices)
    else:
        outcome["cycles"] = {
            device: device_cycle(
                arrays["cavity_volume"],
                arrays["pressure"],
                device,
                dead_volume=settings.dead_volume,
                p_atm=settings.p_atm,
            )
            for device in settings.devices
        }
        stability = None
        if probe is not None:
            stability = classify(
                arrays["negative_pivots"],
                arrays["cavity_volume"],
                arrays["pressure"],
                settings.dead_volume,
                settings.p_atm,
            )
    probe_work = {
        "probe_factorisations": sum(p.factorisations for p, _ in probes if p is not None),
        "probe_counts_from_newton": sum(p.newton_counts for p, _ in probes if p is not None),
    }
    for p, block in probes:
        if p is not None:
            p.destroy()
        if block is not None:
            block.destroy()
    verdict = None
    if model.mirror_problem is not None:
        verdict = _mirror_verdict(comm, arrays, v0, mirror)
    totals = {
        key: sum(getattr(m.problem.system.timings, key) for m in models)
        for key in ("iterations", "jacobians", "residual", "jacobian", "linear_solve")
    }
    full = models[1] if len(models) > 1 else None
    return {
        "arrays": arrays,
        "cycles": outcome["cycles"],
        "stability": stability,
        "mirror_symmetry": verdict,
        "time_stability_s": timing["stability"],
        **probe_work,
        "status": outcome["status"],
        "message": outcome["message"],
        "branch_events": [] if device_method else outcome["events"],
        "snap_events": outcome["events"] if device_method else [],
        "method": settings.method,
        "rest_volume": v0,
        "dofs": pb.num_dofs(),
        "cells": int(model.mesh_info["quality"]["n_cells"]),
        "mesh_info": model.mesh_info,
        "dofs_full_model": None if full is None else full.problem.num_dofs(),
        # the full model's meshing and set-up count in the path time (paid when needed)
        "time_mesh_s": model.time_mesh,
        "time_setup_s": model.time_setup,
        "time_path_s": t_path,
        "time_total_s": time.perf_counter() - t_start,
        "newton_iterations": int(totals["iterations"]),
        "jacobians": int(totals["jacobians"]),
        "time_residual_s": totals["residual"],
        "time_jacobian_s": totals["jacobian"],
        "time_linear_solve_s": totals["linear_solve"],
        "ranks": comm.size,
        "model": model,
    }


def _full_model(comm, settings, half: ActuatorModel, offset: dict, models: list, recorder):
    """The mirror follower's full model: the mirrored full mesh of the half model's geometry.

    Its negative pivots are shifted by ``offset`` - its own counts at rest, so that both
    models' counts share the half model's offset. Returns ``(Discretisation, MirrorMap)``.
    """
    full_settings = replace(
        settings, variant="full", mesh=replace(settings.mesh, mirror=True), mirror_follow=False
    )
    t0 = time.perf_counter()
    full = ActuatorModel(comm, full_settings, relaxation=True)
    full.enable_jacobian_reuse()
    models.append(full)
    mirror_map = MirrorMap(comm, half.problem, full.problem)
    shift: dict = {}  # filled from its counts at rest (the full model is at rest now)
    observe, probe = recorder(full, shift, mirror_map)
    gas = (settings.dead_volume, settings.p_atm)
    shift.update({d: offset[d] - probe.negative_pivots(device=d, gas=gas) for d in offset})
    info(
        comm,
        f"  full model: {full.problem.num_dofs()} dofs, meshed and set up in "
        f"{time.perf_counter() - t0:.1f} s",
    )
    return Discretisation(full.problem, full.relaxation, probe, observe, shift), mirror_map


def _run_device_cycles(
    comm, settings, model, probe, observe, records, show_progress, mirror=None
) -> dict:
    """Each device's cycle, stepped under that device (:mod:`workbench.device_cycle`).

    Volume control runs first (always: it fixes the others' ends): its inflation ends at
    V - V0 = ``volume_change``; pressure and gas control load until the volume reaches that
    too (a snap may carry it past), at most to 1.5 x the largest pressure of the volume cycle.
    """
    pb = model.problem
    runner = DeviceCycleRunner(
        pb,
        model.relaxation,
        probe,
        observe,
        records,
        settings.cycle,
        settings.dead_volume,
        settings.p_atm,
        mirror,
    )
    order = ["volume", *[d for d in settings.devices if d != "volume"]]
    cycles, messages = {}, []
    end_volume = model.rest_volume + settings.volume_change
    runner.runaway_volume = model.rest_volume + 3.0 * settings.volume_change
    pressure_cap = None
    bar = progress(comm, len(order), "device cycles", show_progress)
    for device in order:
        stop_volume = None
        if device == "volume":
            end = end_volume
        elif pressure_cap is None:
            message = f"{device}: not run (the volume-controlled cycle did not complete)"
            cycles[device] = empty_cycle(device, message)
            messages.append(message)
            continue
        else:
            # Load until the volume reaches the inflation's end (a snap may carry it past),
            # at most to 1.5 x the largest pressure of the volume-controlled cycle.
            stop_volume = end_volume
            end = make_control(device, 0.0, settings.dead_volume, settings.p_atm).value_at(
                end_volume, pressure_cap
            )
        info(comm, f"{device} control: load to {end:.6g}, then unload to rest")
        cycle = runner.run(device, end, stop_volume)
        bar.update(1)
        if device == "volume" and cycle.complete:
            pressure_cap = 1.5 * float(np.max(cycle.loading_pressure))
        if device in settings.devices:
            cycles[device] = cycle
        if not cycle.complete:
            messages.append(cycle.message)
    bar.close()
    complete = all(c.complete for c in cycles.values()) and not messages
    return {
        "cycles": cycles,
        "status": "complete" if complete else "stopped",
        "message": "; ".join(m for m in messages if m),
        "events": runner.events,
        "offsets": runner.offset,
    }


def _device_stability(arrays: dict, outcome: dict, devices) -> dict:
    """Unstable modes of each state under its own device (-1 for other devices' states)."""
    unstable = {}
    for device in devices:
        own = arrays["device"] == DEVICE_CODES[device]
        counts = np.where(own, arrays["negative_pivots"] - outcome["offsets"][device], -1)
        unstable[device] = counts
    events = [
        {k: e[k] for k in ("device", "phase", "type", "control", "volume", "pressure")}
        for e in outcome["events"]
    ]
    return {"unstable": unstable, "critical_points": events}


def _mirror_verdict(comm, arrays: dict, v0: float, follower=None) -> dict:
    """Whether an antisymmetric mode became unstable at any state (the half model's check).

    With the mirror follower, also where the full model took over and handed back.
    """
    anti = arrays["antisymmetric_negative_pivots"]
    # -1: a state of the full model (its antisymmetric modes are not counted apart)
    unstable_anti = np.where(anti >= 0, anti - anti[0], -1)
    arrays["unstable_antisymmetric_modes"] = unstable_anti
    broken = np.nonzero(unstable_anti > 0)[0]
    mirror = {"holds": len(broken) == 0}
    if follower is not None:
        mirror["handovers"] = follower.handovers
        mirror["full_model_states"] = int(np.sum(arrays["full_model"]))
    if len(broken):
        i = int(broken[0])
        where = (
            f"(V - V0 = {arrays['cavity_volume'][i] - v0:.3f} mm^3, "
            f"p = {arrays['pressure'][i] / MBAR:.3f} mbar)"
        )
        if follower is not None:
            action = (
                f"the mirrored full model stepped {mirror['full_model_states']} states there "
                f"({len(follower.handovers)} hand-overs)"
            )
        else:
            action = (
                "the half model cannot follow it: run the full model beyond this point "
                "(stability.mirror = 'follow', or model.variant = 'full')"
            )
        mirror.update(
            first_state=i,
            volume=float(arrays["cavity_volume"][i]),
            pressure=float(arrays["pressure"][i]),
            message=(
                f"mirror symmetry: an antisymmetric mode is unstable from state {i} on "
                f"{where}; {action}"
            ),
        )
        info(comm, mirror["message"])
    else:
        info(comm, "mirror symmetry: no antisymmetric mode became unstable at any state")
    return mirror


def _trace_path(comm, settings, model, probe, observe, records, show_progress) -> dict:
    """The path method: the equilibrium path by arc length (:mod:`workbench.arclength`)."""
    pb = model.problem
    v0 = model.rest_volume
    observe(pb, _rest_point(pb))
    switcher = None
    if settings.branching.enabled and probe is not None:
        switcher = BranchSwitcher(probe, settings.branching)
    follower = ArcLengthFollower(
        pb,
        settings.length_scale,
        settings.path,
        on_point=observe,
        show_progress=show_progress,
        branching=switcher,
    )
    target = v0 + settings.volume_change
    path = follower.trace(
        settings.first_volume_step,
        stop=lambda pt: pt.volume >= target,
        # The inflation path never returns below the rest volume: if the trace does, it has
        # turned back onto the loading branch (measured at mesh 0.5 after a narrow volume fold).
        abort=lambda pt: (
            f"the path returned below the rest volume (V - V0 = {pt.volume - v0:.3f} mm^3): it "
            "turned back along the loading branch instead of following the inflation"
            if pt.volume < v0 - 0.05 * settings.volume_change
            else None
        ),
        progress_total=settings.volume_change,
        progress_value=lambda pt: max(0.0, min(pt.volume - v0, settings.volume_change)),
    )
    if path.status == "complete":
        # Land exactly on the requested volume (V is increasing there).
        records.pop()
        if settings.frames and comm.rank == 0:
            model._frames.pop()
        pb.control = VolumeControl(target=target)
        t1 = time.perf_counter()
        result = pb.solve()
        if result.converged:
            point = _rest_point(pb)
            point.iterations, point.wall_time = result.iterations, time.perf_counter() - t1
            point.control = path.points[-1].control
            point.device = "arclength"
            observe(pb, point)
    return {"status": path.status, "message": path.message, "events": path.events}


def compression_note(record: dict) -> str:
    """How compressed the shell is at a state (the last good one of a failed cycle)."""
    lam = record["min_principal_stretch"]
    at = ", ".join(f"{record[f'min_stretch_{c}']:.2f}" for c in "xyz")
    verdict = (
        "below the plane-strain crease threshold of a neo-Hookean surface, "
        f"{CREASE_STRETCH}: a real surface may crease there (fold into self-contact), which "
        "this model (no contact) cannot represent"
        if lam < CREASE_STRETCH
        else f"above the plane-strain crease threshold {CREASE_STRETCH}"
    )
    return (
        f"at the last good state the shell's smallest principal stretch is {lam:.3f} at "
        f"({at}) mm, {verdict}"
    )


def compression_summary(arrays: dict, v0: float) -> dict:
    """The most compressed state of the shell over the run (for summary.json)."""
    lam = arrays["min_principal_stretch"]
    i = int(np.argmin(lam))
    below = np.nonzero(lam < CREASE_STRETCH)[0]
    return {
        "min_principal_stretch": float(lam[i]),
        "state": i,
        "volume_change_mm3": float(arrays["cavity_volume"][i] - v0),
        "location_mm": [float(arrays[f"min_stretch_{c}"][i]) for c in "xyz"],
        "crease_stretch": CREASE_STRETCH,
        # the first state compressed below the crease threshold (None: none is)
        "first_state_below": int(below[0]) if len(below) else None,
        "first_volume_change_below_mm3": (
            float(arrays["cavity_volume"][below[0]] - v0) if len(below) else None
        ),
    }


def _rest_point(pb):
    from workbench.stepping import PathPoint

    return PathPoint(0.0, pb.cavity_volume(), pb.cavity_pressure(), 0, 0.0, True, "volume")


def device_qois(result: dict, device: str) -> dict:
    """Thresholds, work, H and the pillar loop of one device (mbar, mJ, mm, mm^2)."""
    cycle = result["cycles"][device]
    a = result["arrays"]
    positions = np.concatenate([cycle.loading_positions, cycle.unloading_positions])
    x = along_path(a["pillar_tip_x"], positions)
    z = along_path(a["pillar_tip_z"], positions)
    st, sb = cycle.snap_through_pressure, cycle.snap_back_pressure
    return {
        "device": device,
        "snap_through_pressure_mbar": None if st is None else st / MBAR,
        "snap_back_pressure_mbar": None if sb is None else sb / MBAR,
        "hysteresis_ratio": cycle.hysteresis_ratio,
        "W_in_mJ": cycle.work_in,
        "W_out_mJ": cycle.work_out,
        "W_in_trapezoid_mJ": cycle.work_in_trapezoid,
        "W_out_trapezoid_mJ": cycle.work_out_trapezoid,
        "retraced_states": cycle.retraced_states,
        "swept_area_mm2": abs(loop_area(x, z)),
        # Extents of the device's own cycle (its states and landings, not other devices').
        "tip_extent_x_mm": float(np.ptp(x)) if len(x) else 0.0,
        "tip_extent_y_mm": float(np.ptp(z)) if len(z) else 0.0,
        "jumps": [asdict(j) for j in cycle.jumps],
        "complete": cycle.complete,
        "message": cycle.message,
    }


QOI_KEYS = (
    "snap_through_pressure_mbar",
    "snap_back_pressure_mbar",
    "hysteresis_ratio",
    "W_in_mJ",
    "W_out_mJ",
    "swept_area_mm2",
    "tip_extent_x_mm",
    "tip_extent_y_mm",
)


def summarize(result: dict, settings: ActuatorSettings, coarse: dict | None = None) -> dict:
    """summary.json: per-device QoIs, with error estimates given the coarse run's QoIs.

    ``coarse`` is :func:`_coarse_qois` of the coarse run (None: no estimate).
    """
    devices = {}
    for device in settings.devices:
        q = device_qois(result, device)
        if coarse is not None:
            qc = coarse["devices"][device]
            ratio = settings.coarse_factor
            estimates = {}
            for key in QOI_KEYS:
                if q[key] is None or qc[key] is None:
                    estimates[key] = None
                    continue
                # Richardson, order 2 in h: e ~ |Q_h - Q_rh| / (r^2 - 1).
                estimates[key] = abs(q[key] - qc[key]) / (ratio**2 - 1.0)
            q["error_estimate"] = estimates
            q["coarse"] = {key: qc[key] for key in QOI_KEYS}
        devices[device] = q
    # Volume control (the cavity volume prescribed, as a syringe of incompressible fluid or
    # Abaqus' fluid flux without gas compliance) is the primary device; see README for gas.
    primary = "volume" if "volume" in devices else settings.devices[0]
    return {
        "scene": "actuator",
        "code_version": __version__,
        "primary_device": primary,
        **{k: devices[primary][k] for k in QOI_KEYS},
        "error_estimate": devices[primary].get("error_estimate"),
        # the coarse run's status and cost (its QoIs are in devices[...]["coarse"])
        "error_estimate_run": None
        if coarse is None
        else {k: coarse[k] for k in ("status", "dofs", "ranks", "wall_time_s")},
        "devices": devices,
        "status": result["status"],
        "message": result["message"],
        "method": result["method"],
        "branch_events": result["branch_events"],
        "snap_events": result["snap_events"],
        "critical_points": (result["stability"] or {}).get("critical_points", []),
        "mirror_symmetry": result["mirror_symmetry"],
        "compression": compression_summary(result["arrays"], result["rest_volume"]),
        "time_stability_s": result["time_stability_s"],
        # LDL^T factorisations of the probes, and states counted from the Newton solver's
        "probe_factorisations": result["probe_factorisations"],
        "probe_counts_from_newton": result["probe_counts_from_newton"],
        "dofs": result["dofs"],
        "dofs_full_model": result.get("dofs_full_model"),
        "cells": result["cells"],
        "steps": len(result["arrays"]["pressure"]),
        "newton_iterations": result["newton_iterations"],
        "wall_time_s": result["time_total_s"],
        "time_mesh_s": result["time_mesh_s"],
        "time_setup_s": result["time_setup_s"],
        "time_path_s": result["time_path_s"],
        "time_jacobian_s": result["time_jacobian_s"],
        "time_linear_solve_s": result["time_linear_solve_s"],
        "ranks": result["ranks"],
        "paper": PAPER,
    }


def comparison_table(summary: dict) -> str:
    """The printed comparison with the paper (ours, paper simulation, paper experiment)."""
    lines = [
        f"{'quantity':30s} {'workbench':>12s} {'+-est.':>9s} {'paper sim':>10s} {'paper exp':>10s}"
        f" {'diff vs sim':>12s}"
    ]
    est = summary.get("error_estimate") or {}
    for key in QOI_KEYS:
        ours = summary.get(key)
        ref = PAPER[key]
        sim, expt = ref.get("simulation"), ref.get("experiment")

        def fmt(v, w=10):
            return f"{'-':>{w}s}" if v is None else f"{v:{w}.3f}"

        diff = "-" if ours is None or sim is None else f"{ours - sim:+.3f}"
        lines.append(
            f"{key:30s} {fmt(ours, 12)} {fmt(est.get(key), 9)} {fmt(sim)} {fmt(expt)} {diff:>12s}"
        )
    return "\n".join(lines)


def write_results(comm: MPI.Comm, result: dict, summary: dict, scene: dict, out: Path) -> None:
    """results.nc (per-step arrays, device paths), summary.json, fields.nc (rank 0, atomic)."""
    model = result["model"]
    mesh_arrays = model.frame_mesh() if model.settings.frames else None
    if comm.rank != 0:
        return
    import xarray as xr

    out.mkdir(parents=True, exist_ok=True)
    a = result["arrays"]
    data = {k: ("step", v) for k, v in a.items()}
    data["pressure_mbar"] = ("step", a["pressure"] / MBAR)
    data["volume_change"] = ("step", a["cavity_volume"] - result["rest_volume"])
    for device, cycle in result["cycles"].items():
        n = len(a["pressure"])
        on_branch = np.zeros(n, dtype=np.int8)
        for positions in (cycle.loading_positions, cycle.unloading_positions):
            whole = positions[np.isclose(positions, np.round(positions))].astype(int)
            on_branch[whole] = 1
        data[f"on_{device}_cycle"] = ("step", on_branch)
        if result["stability"] is not None:
            data[f"unstable_modes_{device}"] = ("step", result["stability"]["unstable"][device])
        for phase in ("loading", "unloading"):
            dim = f"{device}_{phase}"
            data[f"{dim}_volume"] = (dim, getattr(cycle, f"{phase}_volume"))
            data[f"{dim}_pressure"] = (dim, getattr(cycle, f"{phase}_pressure"))
            data[f"{dim}_position"] = (dim, getattr(cycle, f"{phase}_positions"))
    ds = xr.Dataset(data)
    for name, unit in (
        ("cavity_volume", "mm^3"),
        ("pressure", "MPa"),
        ("pressure_mbar", "mbar"),
        ("pillar_tip_x", "mm"),
        ("pillar_tip_z", "mm"),
        ("tilt_deg", "deg"),
        ("strain_energy", "mJ"),
        ("step_wall_time", "s"),
        ("predictor_error", "mm"),
        ("min_stretch_x", "mm"),
        ("min_stretch_y", "mm"),
        ("min_stretch_z", "mm"),
    ):
        ds[name].attrs["units"] = unit
    for device in result["cycles"]:
        ds[f"on_{device}_cycle"].attrs["meaning"] = "1 where the device's loading/unloading passes"
        if f"unstable_modes_{device}" in ds:
            ds[f"unstable_modes_{device}"].attrs["meaning"] = "unstable modes under this device"
    ds.attrs["scene"] = json.dumps(scene)
    ds.attrs["code_version"] = __version__
    ds.attrs["rest_volume_mm3"] = result["rest_volume"]
    ds.attrs["summary"] = json.dumps(_jsonable(summary))
    _atomic_netcdf(ds, out / "results.nc")
    if mesh_arrays is not None and model._frames:
        coords, cells = mesh_arrays
        fields_ds = xr.Dataset(
            {
                "coordinates": (("vertex", "xyz"), coords),
                "cells": (("cell", "corner"), cells.astype(np.int64)),
                "displacement": (("step", "vertex", "xyz"), np.array(model._frames)),
                "cavity_volume": ("step", a["cavity_volume"]),
                "pressure_mbar": ("step", a["pressure"] / MBAR),
            },
            attrs={"variant": model.settings.variant},
        )
        _atomic_netcdf(fields_ds, out / "fields.nc")
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(_jsonable(summary), indent=1))
    tmp.replace(out / "summary.json")


def _atomic_netcdf(ds, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    ds.to_netcdf(tmp, engine="h5netcdf")
    tmp.replace(path)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def _coarse_settings(comm: MPI.Comm, settings: ActuatorSettings) -> ActuatorSettings | None:
    """The error estimate's coarse run's settings (None: none asked for, or none coarser).

    Its mesh is mesh.size x coarse_factor, at most the coarsest mesh the geometry admits.
    """
    if not settings.error_estimate:
        return None
    from geometry.params import SIZE_LIMIT_PER_T

    coarsest = SIZE_LIMIT_PER_T[settings.mesh.order] * settings.geometry.t
    size = min(settings.mesh.size * settings.coarse_factor, coarsest)
    if size < 1.05 * settings.mesh.size:
        info(comm, f"error estimate: skipped (mesh {settings.mesh.size} mm is the coarsest)")
        return None
    return replace(settings, mesh=replace(settings.mesh, size=size), fields=False, frames=False)


def _coarse_qois(result: dict, devices) -> dict:
    """What the error estimate needs of the coarse run: each device's QoIs, and its cost."""
    return {
        "devices": {device: device_qois(result, device) for device in devices},
        "status": result["status"],
        "dofs": result["dofs"],
        "ranks": result["ranks"],
        "wall_time_s": result["time_total_s"],
    }


def _trace_fine_and_coarse(comm, settings, coarse_settings, out: Path, progress: bool):
    """The fine and the coarse cycle, one after the other on ``comm`` or at once on two groups.

    With two ranks or more the coarse cycle runs on its own group (a third of the ranks, at
    least one: the coarse mesh costs about 0.4x the fine one) while the others trace the fine
    one; at this size a second rank speeds one cycle up little (README). Returns
    ``(group, result, coarse)``: the communicator of the fine run (``comm`` itself when
    sequential), its result (None on the coarse group) and the coarse QoIs (on every rank).
    The coarse group logs to ``out/coarse.log``.
    """
    if coarse_settings is None:
        return comm, trace(comm, settings, show_progress=progress, out=out), None
    size = coarse_settings.mesh.size
    if comm.size < 2 or settings.dynamics.enabled:  # the dynamic run reuses the fine group
        result = trace(comm, settings, show_progress=progress, out=out)
        info(comm, f"error estimate: coarse run at mesh size {size:.4g} mm")
        coarse = trace(comm, coarse_settings, show_progress=progress)
        return comm, result, _coarse_qois(coarse, settings.devices)
    n_coarse = max(1, comm.size // 3)
    coarse_root = comm.size - n_coarse
    on_coarse = comm.rank >= coarse_root
    group = comm.Split(color=int(on_coarse), key=comm.rank)
    ranks = f"rank {coarse_root}" if n_coarse == 1 else f"ranks {coarse_root}-{comm.size - 1}"
    info(
        comm,
        f"error estimate: coarse run at mesh size {size:.4g} mm on {ranks} at the same time "
        f"(log: {out / 'coarse.log'})",
    )
    from workbench.groups import jit_cache
    from workbench.log import setup_logging

    result = coarse = error = None
    try:
        with jit_cache(None):  # both groups compile the same forms at the same moment
            if on_coarse:
                setup_logging(group, out / "coarse.log", verbose=False)
                coarse_run = trace(group, coarse_settings, show_progress=False)
                coarse = _coarse_qois(coarse_run, settings.devices)
                coarse_run = None
                setup_logging(comm)  # no handler: only rank 0 of the run logs
            else:
                result = trace(group, settings, show_progress=progress, out=out)
    except Exception as exc:  # raised on every rank below: the other group must not wait
        error = exc
    errors = [e for e in comm.allgather(None if error is None else repr(error)) if e]
    if errors:
        if error is not None:
            raise error
        raise RuntimeError(f"the {'fine' if on_coarse else 'coarse'} run failed: {errors[0]}")
    coarse = comm.bcast(coarse, root=coarse_root)
    info(
        comm,
        f"error estimate: coarse run {coarse['status']}, {coarse['dofs']} dofs, "
        f"{coarse['wall_time_s']:.1f} s",
    )
    return group, result, coarse


def run_scene(scene: dict, out: Path, comm: MPI.Comm, progress: bool = True) -> int:
    """``workbench run`` for ``kind = "actuator"``: trace, summarise, write, plot, compare."""
    settings = ActuatorSettings.from_scene(scene)
    out = Path(out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    info(
        comm,
        f"actuator scene: {settings.variant} model, s = {settings.geometry.s} mm, "
        f"t = {settings.geometry.t} mm, mesh {settings.mesh.size} mm, {settings.formulation.kind}",
    )
    coarse_settings = _coarse_settings(comm, settings)
    if coarse_settings is not None:  # the Richardson estimate uses the ratio actually run
        settings = replace(settings, coarse_factor=coarse_settings.mesh.size / settings.mesh.size)
    group, result, coarse = _trace_fine_and_coarse(comm, settings, coarse_settings, out, progress)
    status = None
    if result is not None:  # the fine run's ranks
        summary = summarize(result, settings, coarse)
        write_results(group, result, summary, scene, out)
        status = result["status"]
        if comm.rank == 0:
            from postprocess.actuator import plot_actuator

            plot_actuator(out)
            if settings.frames:
                from postprocess.render import render_all

                t0 = time.perf_counter()
                render_all(out)
                info(
                    comm,
                    f"pictures (frames/, cycle.gif, section.png): {time.perf_counter() - t0:.1f} s",
                )
        info(
            comm,
            f"{result['status']}: {result['dofs']} dofs, {summary['steps']} states, "
            f"{result['newton_iterations']} Newton its, {summary['wall_time_s']:.1f} s",
        )
        if result["message"]:
            info(comm, result["message"])
        info(comm, "comparison with the paper (primary device: " + summary["primary_device"] + ")")
        info(comm, comparison_table(summary))
        if settings.dynamics.enabled:  # the dynamic flux cycle against this quasi-static path
            from workbench.dynamics import run_dynamic

            run_dynamic(comm, settings, out, quasi_static=result, show_progress=progress)
    result = None
    if group is not comm:
        from workbench.groups import free_group

        free_group(group)
    status = comm.bcast(status, root=0)
    return 0 if status == "complete" else 1

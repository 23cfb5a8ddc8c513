"""A hyperelastic body around an air cavity, solved monolithically for (u, [p_s], p).

The unknowns are the displacement u (P2, or P2-P1 Taylor-Hood with a solid pressure p_s for the
mixed formulation) and the cavity pressure p, one global scalar. With Pi_s the strain energy of the
(symmetric part of the) body and V(u) the cavity volume (:mod:`workbench.cavity`), the equations
are

    dPi_s/du . v - p dV/du . v = 0      for all v (p does work on the cavity wall),
    g(V(u), p) = 0                       the loading device's equation.

Newton's Jacobian is the bordered matrix of :mod:`workbench.bordered`; the field block
K - p V'' contains the follower-load stiffness exactly (``ufl.derivative`` of the Nanson volume).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import basix.ufl
import numpy as np
import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from workbench.bordered import BorderedSystem, SolveResult
from workbench.cavity import VolumeControl, cavity_volume_form
from workbench.config import SettingsError, check_choice, check_keys
from workbench.materials import NeoHookean

# Measured on the sphere Jacobian (P2-P1, 9.2k dofs, 1 rank): -O2 0.217 s, -O3 -march=native
# 0.159 s, -O3 -march=native -ffast-math 0.066 s. NaN/Inf semantics are kept
# (-fno-finite-math-only) so that inverted elements still show up as a NaN residual. On a
# cluster with mixed CPUs sharing one JIT cache, drop -march=native ([solver] jit_flags).
DEFAULT_JIT_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fno-finite-math-only", "-g0"]
DEFAULT_JIT_OPTIONS = {"cffi_extra_compile_args": DEFAULT_JIT_FLAGS}


@dataclass
class Formulation:
    """Discretisation choices.

    Attributes:
        kind: ``"displacement"`` (P_k displacement), ``"mixed"`` (u-p_s) or ``"shell"`` (the
            mid-surface model of :mod:`workbench.shell`, P2).
        degree: Displacement degree k (1 or 2).
        pressure_element: Solid pressure p_s of the mixed formulation: ``"P1"`` (continuous
            P_{k-1}, Taylor-Hood) or ``"P0"`` (one constant per cell, P2-P0: every cell's mean
            J is constrained). Measured on the dome (README, "Convergence of the inflation"):
            P2-P0 is too soft on thin shells (28 % on one layer, 6 % on two), since one
            constant per cell cannot follow p_s through the thickness in bending.
        quadrature_degree: Volume quadrature degree (default 2k - 1 mixed, 2k displacement; the
            shell's in-plane degree, default 4); the automatic degree of J^(-2/3) on curved
            cells explodes, so it is always explicit.
        surface_quadrature_degree: Quadrature on the wetted surface (default 2k + 2).
        thickness_points: The shell's Gauss points through the thickness.
    """

    kind: str = "mixed"
    degree: int = 2
    pressure_element: str = "P1"
    quadrature_degree: int | None = None
    surface_quadrature_degree: int | None = None
    thickness_points: int = 3

    def __post_init__(self):
        check_choice("formulation.kind", self.kind, ("displacement", "mixed", "shell"))
        check_choice("formulation.degree", self.degree, (1, 2))
        check_choice("formulation.thickness_points", self.thickness_points, (1, 2, 3, 4, 5))
        if self.kind == "shell" and self.degree != 2:
            raise SettingsError("formulation.degree must be 2 for kind = 'shell' (P2)")
        check_choice("formulation.pressure_element", self.pressure_element, ("P1", "P0"))
        if self.kind == "mixed" and self.degree < 2:
            raise SettingsError(
                "formulation.degree must be 2 for kind = 'mixed' (Taylor-Hood P2-P1)"
            )

    @classmethod
    def from_dict(cls, d: dict) -> Formulation:
        check_keys(
            "formulation",
            d,
            [
                "kind",
                "degree",
                "pressure_element",
                "quadrature_degree",
                "surface_quadrature_degree",
                "thickness_points",
            ],
        )
        return cls(**d)

    @property
    def volume_degree(self) -> int:
        # Mixed: 2k - 1, measured on the sphere (P2-P1, kappa/mu = 1e6) as accurate as 2k (max
        # error 1.1e-5 vs 1.3e-5 at h = 0.1) with 6 instead of 14 points per tetrahedron.
        # Displacement: 2k (with 2k - 1 the nearly incompressible P2 path stalled before P_max).
        if self.quadrature_degree:
            return self.quadrature_degree
        return max(2 * self.degree - 1, 1) if self.kind == "mixed" else 2 * self.degree

    @property
    def surface_degree(self) -> int:
        return self.surface_quadrature_degree or 2 * self.degree + 2


@dataclass(frozen=True)
class ResidualContext:
    """What an ``extra_residual`` hook of :class:`CavityProblem` may build its form from.

    Attributes:
        space: The (possibly mixed) space of the state.
        state: The state Function (u, or (u, p_s) for the mixed formulation).
        u: The displacement part of the state (UFL).
        test: The test function of ``space``.
        d_energy: dPi_s/du . test (UFL form, before the extra term is added).
        dx: The volume measure with the formulation's quadrature degree.
        material: The material on the mesh (moduli as Constants, region stiffness applied).
        thickness: The shell's thickness (a Constant; None for a solid): ``dx`` is then an
            area measure, and the state's components 3, 4 are the director's rotation.
        shell_kinematics: The shell's mid-surface deformation gradient grad phi = P + grad u
            and director d (UFL, in the state); None for a solid.
    """

    space: object
    state: object
    u: object
    test: object
    d_energy: object
    dx: object
    material: object
    thickness: object = None
    shell_kinematics: tuple | None = None


class CavityProblem:
    """Equilibrium of a hyperelastic body loaded through one air cavity.

    Args:
        comm: Communicator of ``mesh``.
        mesh: The body (curved cells allowed).
        facet_tags: Facet markers of ``mesh``.
        material: Hyperelastic material (floats become ``fem.Constant``).
        wetted_tags: Facet tags of the surface the air wets.
        dirichlet: ``[(facet_tag, components), ...]``: those displacement components are zero on
            those facets (symmetry planes: the normal component; clamp: all three).
        control: The loading device (:mod:`workbench.cavity`); can be swapped later.
        formulation: Discretisation.
        wall_volume: Constant contribution of rigid walls to the model's cavity volume (mm^3).
        symmetry_factor: Device volume / model volume (octant: 8, half: 2).
        snes_options: Scene-level PETSc options for this solver.
        jit_options: Form-compiler JIT options.
        name: Label used in the PETSc options prefix.
        cell_tags: Cell markers of ``mesh`` (needed with ``region_stiffness``).
        region_stiffness: ``{cell_tag: factor}``: mu and kappa are multiplied by the factor in
            those cells (e.g. the tip disc under a glued pillar). A cell-wise (DG0) field, so a
            sweep can change it without recompiling.
        extra_residual: Optional ``f(ResidualContext) -> ufl.Form``, a form linear in the test
            function that is added to dPi_s/du . v before the Jacobian is derived (inertia and
            damping of :mod:`workbench.dynamics`). None (default): forms and cost unchanged.
    """

    mirror_odd_kinds = (1,)
    """State entries (3 x sub-field + component, :func:`workbench.mirror.owned_dof_coordinates`)
    that change sign under the mirror y -> -y: u_y."""

    def __init__(
        self,
        comm: MPI.Comm,
        mesh,
        facet_tags,
        material: NeoHookean,
        wetted_tags: list[int],
        dirichlet: list[tuple[int, list[int]]],
        control,
        formulation: Formulation | None = None,
        wall_volume: float = 0.0,
        symmetry_factor: float = 1.0,
        snes_options: dict | None = None,
        jit_options: dict | None = None,
        name: str = "cavity",
        cell_tags=None,
        region_stiffness: dict[int, float] | None = None,
        extra_residual=None,
    ):
        self.comm = comm
        self.mesh = mesh
        self.formulation = formulation or Formulation()
        self.material = material.on(mesh)
        self.stiffness = None
        if region_stiffness:
            if cell_tags is None:
                raise ValueError("region_stiffness needs cell_tags")
            self.stiffness = fem.Function(fem.functionspace(mesh, ("DG", 0)), name="stiffness")
            self.stiffness.x.array[:] = 1.0
            for tag, factor in region_stiffness.items():
                self.stiffness.x.array[cell_tags.find(int(tag))] = float(factor)
            self.stiffness.x.scatter_forward()
            self._base_material = self.material
            self.material = replace(
                self.material,
                mu=self.material.mu * self.stiffness,
                kappa=self.material.kappa * self.stiffness,
            )
        else:
            self._base_material = self.material
        self.control = control
        self.wall_volume = float(wall_volume)
        self.symmetry_factor = float(symmetry_factor)
        self.pressure = fem.Constant(mesh, 0.0)
        energy, volume, d_energy, d_volume, jacobian = self._discretise(
            facet_tags, wetted_tags, extra_residual
        )

        jit = self.jit_options = jit_options or DEFAULT_JIT_OPTIONS
        self._energy = fem.form(energy, jit_options=jit)
        self._volume = fem.form(volume, jit_options=jit)
        self._d_energy = fem.form(d_energy, jit_options=jit)
        self._d_volume = fem.form(d_volume, jit_options=jit)
        self._jacobian = fem.form(jacobian, jit_options=jit)

        self._extra_residual = extra_residual
        fdim = mesh.topology.dim - 1
        mesh.topology.create_connectivity(fdim, mesh.topology.dim)
        self.bcs = []
        for tag, components in dirichlet:
            facets = facet_tags.find(int(tag))
            for c in components:
                sub = self._component_space(c)
                dofs = fem.locate_dofs_topological(sub, fdim, facets)
                self.bcs.append(fem.dirichletbc(PETSc.ScalarType(0.0), dofs, sub))

        # Absolute residual floor (N): a guess that is already close must not be asked for a
        # relative decrease below round-off. Scale: mu L^2, L the size of the body.
        coords = mesh.geometry.x
        extent = np.array(
            [
                comm.allreduce(coords[:, i].max(), op=MPI.MAX)
                - comm.allreduce(coords[:, i].min(), op=MPI.MIN)
                for i in range(mesh.geometry.dim)
            ]
        )
        mu = float(self._base_material.mu.value)
        defaults = {"snes_atol": 1e-11 * mu * float(np.max(extent)) ** 2}
        self.system = BorderedSystem(
            comm, self.space, self._jacobian, self.bcs, name, {**defaults, **(snes_options or {})}
        )
        self.system.update_state = self._update_state
        self.system.evaluate_residual = self._evaluate_residual
        self.system.evaluate_jacobian = self._evaluate_jacobian
        self.system.jacobian_is_symmetric = self._jacobian_is_symmetric
        self.system.jacobian_kind = self._jacobian_kind
        self._b = fem_petsc.create_vector(self.space)
        self._dv = fem_petsc.create_vector(self.space)
        self._cache_key = None
        self._cache: tuple[np.ndarray, np.ndarray, float] | None = None
        n = self.system.n_owned
        self._x_seen = np.full(n + (1 if self.system.owns_multiplier else 0), np.nan)

    def _discretise(self, facet_tags, wetted_tags, extra_residual):
        """The space, state and forms of the solid: (Pi_s, V, dPi_s, dV, Jacobian) in UFL.

        Sets ``space``, ``state``, ``u_ufl`` and ``displacement_dofs_owned``. A model with other
        unknowns (:class:`workbench.shell.ShellCavityProblem`) overrides this and
        :meth:`_component_space`.
        """
        mesh = self.mesh
        fm = self.formulation
        gdim = mesh.geometry.dim
        cell = mesh.basix_cell()
        el_u = basix.ufl.element("Lagrange", cell, fm.degree, shape=(gdim,))
        if fm.kind == "mixed":
            if fm.pressure_element == "P0":
                el_p = basix.ufl.element("DG", cell, 0)
            else:
                el_p = basix.ufl.element("Lagrange", cell, fm.degree - 1)
            space = fem.functionspace(mesh, basix.ufl.mixed_element([el_u, el_p]))
            displacement_space = space.sub(0)
        else:
            space = fem.functionspace(mesh, el_u)
            displacement_space = space
        self.space = space
        # Owned local indices of the displacement dofs (all dofs unless mixed).
        n_owned = space.dofmap.index_map.size_local * space.dofmap.index_map_bs
        if fm.kind == "mixed":
            parent = np.asarray(space.sub(0).collapse()[1])
            self.displacement_dofs_owned = parent[parent < n_owned]
        else:
            self.displacement_dofs_owned = np.arange(n_owned)
        self.state = fem.Function(space, name="state")
        if fm.kind == "mixed":
            u, solid_pressure = ufl.split(self.state)
        else:
            u, solid_pressure = self.state, None
        self.u_ufl = u
        self._displacement_space = displacement_space

        dx = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": fm.volume_degree})
        ds = ufl.Measure(
            "ds",
            domain=mesh,
            subdomain_data=facet_tags,
            metadata={"quadrature_degree": fm.surface_degree},
        )
        ds_wetted = ds(tuple(int(t) for t in wetted_tags))

        # Deformation: F = I + grad u, C = F^T F.
        F = ufl.Identity(gdim) + ufl.grad(u)
        C = F.T * F
        # Stored energy Pi_s = \int W dX (mixed: perturbed Lagrangian in p_s).
        J = ufl.det(F)
        if solid_pressure is None:
            energy_density = self.material.strain_energy(C, J)
        else:
            energy_density = self.material.mixed_energy(C, solid_pressure, J)
        energy = energy_density * dx
        # Cavity volume of the model part, without the rigid-wall constant.
        volume = cavity_volume_form(u, ds_wetted)
        return self._residual_forms(energy, volume, u, dx, extra_residual)

    def _residual_forms(
        self, energy, volume, u, dx, extra_residual, thickness=None, shell_kinematics=None
    ):
        """(Pi_s, V, dPi_s/du . v (+ the extra term), dV/du . v, Jacobian of dPi_s - p dV)."""
        v = ufl.TestFunction(self.space)
        d_energy = ufl.derivative(energy, self.state, v)
        if extra_residual is not None:
            d_energy = d_energy + extra_residual(
                ResidualContext(
                    self.space,
                    self.state,
                    u,
                    v,
                    d_energy,
                    dx,
                    self.material,
                    thickness,
                    shell_kinematics,
                )
            )
        d_volume = ufl.derivative(volume, self.state, v)
        jacobian = ufl.derivative(
            d_energy - self.pressure * d_volume, self.state, ufl.TrialFunction(self.space)
        )
        return energy, volume, d_energy, d_volume, jacobian

    def _component_space(self, component: int):
        """The subspace of a Dirichlet component (0, 1, 2: the displacement's)."""
        return self._displacement_space.sub(component)

    # -- state ------------------------------------------------------------------------------

    def _update_state(self, x: PETSc.Vec) -> None:
        n = self.system.n_owned
        arr = x.getArray(readonly=True)
        self.state.x.array[:n] = arr[:n]
        self.state.x.scatter_forward()
        self.pressure.value = self.system.multiplier(x)

    def invalidate(self) -> None:
        """Forget the cached residual pieces (after changing coefficients other than the state)."""
        self._cache_key = None

    def get_state(self) -> np.ndarray:
        """A copy of this rank's part of the bordered solution vector."""
        return self.system.x.getArray(readonly=True).copy()

    def max_displacement(self, x: np.ndarray) -> float:
        """Largest displacement entry of a field vector (mm, max norm; collective).

        ``x`` is indexed like the state's array (owned entries first).
        """
        dofs = self.displacement_dofs_owned
        local = float(np.max(np.abs(x[dofs]))) if len(dofs) else 0.0
        return self.comm.allreduce(local, op=MPI.MAX)

    def max_displacement_change(self, x_a: np.ndarray, x_b: np.ndarray) -> float:
        """Largest displacement difference between two states (mm, max norm; collective)."""
        return self.max_displacement(x_a - x_b)

    def set_state(self, values: np.ndarray) -> None:
        """Set the bordered solution vector (this rank's part) and the fields from it."""
        self.system.x.setArray(values)
        self._update_state(self.system.x)

    # -- assembly ---------------------------------------------------------------------------

    def _assemble_vector(self, vec: PETSc.Vec, form: fem.Form) -> np.ndarray:
        with vec.localForm() as local:
            local.set(0.0)
        fem_petsc.assemble_vector(vec, form)
        vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        arr = vec.getArray(readonly=True)[: self.system.n_owned].copy()
        arr[self.system.bc_owned] = 0.0
        return arr

    def _model_volume(self) -> float:
        local = fem.assemble_scalar(self._volume)
        return self.comm.allreduce(local, op=MPI.SUM) + self.wall_volume

    def state_key(self) -> tuple[int, float]:
        """A key of the current state: equal keys, the same state (this rank's part).

        From the field values and the pressure; for caches of what is computed from them.
        """
        return self.state.x.array.tobytes().__hash__(), float(self.pressure.value)

    def _pieces(self) -> tuple[np.ndarray, np.ndarray, float]:
        """dPi_s/du, dV/du (owned, BC rows zeroed) and the total volume at the current state."""
        key = self.state_key()
        if key != self._cache_key:
            d_energy = self._assemble_vector(self._b, self._d_energy)
            d_volume = self._assemble_vector(self._dv, self._d_volume)
            self._cache = (d_energy, d_volume, self.symmetry_factor * self._model_volume())
            self._cache_key = key
        return self._cache

    def _evaluate_residual(self, F: PETSc.Vec) -> None:
        d_energy, d_volume, volume = self._pieces()
        p = float(self.pressure.value)
        arr = F.getArray()
        n = self.system.n_owned
        arr[:n] = d_energy - p * d_volume
        if getattr(self.control, "hyperplane", False):  # arc length (collective)
            g = self.control.residual_state(self.state.x.array[:n], p, self.comm)
        else:
            g = self.control.residual(volume, p, self.symmetry_factor)
        if self.system.owns_multiplier:
            arr[n] = g

    def _evaluate_jacobian(self, A: PETSc.Mat) -> None:
        _, d_volume, volume = self._pieces()
        p = float(self.pressure.value)
        constants = fem.pack_constants(self._jacobian)
        coefficients = fem.pack_coefficients(self._jacobian)
        self.system.assemble_field_block(A, constants, coefficients)
        if getattr(self.control, "hyperplane", False):  # arc length: [w t_u^T, w_p t_p]
            row = self.system.gather_to_owner(self.control.row())
            corner = self.control.corner()
        else:
            g_volume, corner = self.control.partials(volume, p, self.symmetry_factor)
            full = self.system.gather_to_owner(d_volume)
            row = None if full is None else g_volume * self.symmetry_factor * full
        # A device may decouple the pressure from the field (antisymmetric modes of a half
        # model do not change the device's volume): then the border column is zero as well.
        column = -d_volume if getattr(self.control, "couples_volume", True) else 0.0 * d_volume
        self.system.add_border(A, column, row, corner)

    def _jacobian_is_symmetric(self) -> bool:
        """Volume control's Jacobian [[K - p V'', -V'], [-V'^T, 0]] is symmetric.

        (K - p V'' is the Hessian of Pi_s - p V; the volume row -(V - V_t)/k gives -V'^T.) An
        extra residual term keeps it symmetric only if it says so (``symmetric_jacobian``).
        """
        extra = self._extra_residual
        return isinstance(self.control, VolumeControl) and (
            extra is None or getattr(extra, "symmetric_jacobian", False)
        )

    def _jacobian_kind(self) -> str | None:
        """The kind "volume" where the Jacobian is the volume probe's matrix.

        That is volume control with no extra term acting (a relaxation term at sigma = 0 is
        inactive); consulted for symmetric Jacobians only (:meth:`_jacobian_is_symmetric`).
        """
        extra = self._extra_residual
        acting = extra is not None and getattr(extra, "active", True)
        return "volume" if isinstance(self.control, VolumeControl) and not acting else None

    # -- quantities of interest -------------------------------------------------------------

    def cavity_volume(self) -> float:
        """Total cavity volume of the device (mm^3) at the current state."""
        return self.symmetry_factor * self._model_volume()

    def cavity_pressure(self) -> float:
        """Gauge cavity pressure (MPa) at the current state."""
        return float(self.pressure.value)

    def strain_energy(self) -> float:
        """Stored energy of the whole device (mJ) at the current state."""
        local = fem.assemble_scalar(self._energy)
        return self.symmetry_factor * self.comm.allreduce(local, op=MPI.SUM)

    def num_dofs(self) -> int:
        """Global number of unknowns, the multiplier included."""
        return self.system.n_global + 1

    def solve(self) -> SolveResult:
        """Newton (SNES) from the current state for the current control target."""
        return self.system.solve()

r"""A large-strain, incompressible neo-Hookean shell around an air cavity (mid-surface model).

The body is its mid-surface S (6-node triangles in 3D) with a thickness t; a point of the shell
space is X + zeta N, zeta in [-t/2, t/2], N the unit normal of S (a continuous P2 field: the
cells' normals averaged at the nodes). Unknowns: the mid-surface displacement u (P2, 3
components) and the director's rotation theta (P2, 2 components in a nodal tangent frame
T1 = a x N / |a x N|, T2 = N x T1, a the frame axis): with the rotation vector
Theta = theta_1 T1 + theta_2 T2 (tangent to S, so no drilling mode),

    d = R(Theta) N = cos|Theta| N + sin|Theta| / |Theta| (Theta x N)       (Rodrigues),
    x(X + zeta N) = X + u + zeta d                                          (Reissner-Mindlin).

Deformation gradient at each zeta, from the maps of the shell space (nc: the cell normal,
grad: the tangential gradient on S, P = grad X = I - nc nc):

    A_Psi = P + zeta grad N + N (x) nc,     A_chi = P + grad u + zeta grad d + d (x) nc,
    F = A_chi A_Psi^-1,                     dV = det(A_Psi) dA dzeta.

The material is incompressible: the fibre d is stretched by alpha = 1/det F, so that
F~ = (A_chi + (alpha - 1) d (x) nc) A_Psi^-1 has det F~ = 1 (the thickness follows the in-plane
stretch, the plane-stress condition of an incompressible sheet: the reduced energy has no
work-conjugate of the through-thickness stress), and

    Pi_s = \int_S sum_k w_k mu/2 (F~ : F~ - 3) det A_Psi |_{zeta_k} dA,

Gauss-Legendre in zeta. Transverse shear enters through alpha (a tilted fibre lowers det F: for
a small tilt gamma, mu/2 gamma^2, the simple-shear energy). The neo-Hookean solid of the 3D model,
mu/2 (tr C - 3 - 2 ln J) + ..., is this energy at J = 1: the shell is its incompressible limit
(kappa/mu = 200 against 1000 moved the solid's cycle QoIs by under 0.6 %).

The cavity volume: the material between the mid-surface (a material surface, zeta = 0) and the
wetted face is incompressible, so the cavity's volume is the volume the mid-surface encloses,
(1/3) \int x . n da with x = X + u (n da by the cross product of the tangent maps, oriented out
of the air), minus a constant: exact for every change of V, and continuous (a face offset by the
thickness stretch alpha, which jumps between cells, gave spurious volume that grew with
refinement). The constant makes V at rest the cavity's rest volume. The thickness t is a
``fem.Constant`` (a sweep over t compiles nothing new). Everything else (the bordered Newton
system, the devices, the QoIs) is :class:`workbench.problem.CavityProblem`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import basix.ufl
import numpy as np
import ufl
from dolfinx import fem, la
from mpi4py import MPI

from workbench.problem import CavityProblem

# sqrt(Theta . Theta + ROTATION_EPS^2): smooth at Theta = 0, an O(1e-16) change of d
ROTATION_EPS = 1e-8


def gauss_legendre(points: int, half_thickness: float) -> list[tuple[float, float]]:
    """(zeta_k, w_k) on [-half_thickness, half_thickness]."""
    x, w = np.polynomial.legendre.leggauss(points)
    return [
        (float(half_thickness * xi), float(half_thickness * wi))
        for xi, wi in zip(x, w, strict=True)
    ]


def section_mass(a, w, thickness):
    """The section's mass per unit area and density: t (a_u . w_u + t^2/12 a_th . w_th).

    ``a``, ``w``: shell state vectors (u: components 0-2, the director's rotation theta: 3, 4);
    translational plus rotary inertia (|d'| = |theta'| for small rotation rates; the first
    moment of a curved section, O(t^3 / R), is left out).
    """
    au, wu = ufl.as_vector([a[0], a[1], a[2]]), ufl.as_vector([w[0], w[1], w[2]])
    ar, wr = ufl.as_vector([a[3], a[4]]), ufl.as_vector([w[3], w[4]])
    return thickness * (ufl.dot(au, wu) + thickness**2 / 12.0 * ufl.dot(ar, wr))


def _unit_cell_normal(mesh):
    J = ufl.Jacobian(mesh)
    n = ufl.cross(J[:, 0], J[:, 1])
    return n / ufl.sqrt(ufl.dot(n, n))


def director_frame(
    space,
    orientation: Callable[[np.ndarray], np.ndarray],
    frame_axis=(0.0, 1.0, 0.0),
    symmetry_planes: list[tuple[np.ndarray, Sequence[float]]] = (),
):
    """Nodal unit normal N and tangent frame T1, T2 of the mesh's surface (P2 Functions).

    Args:
        space: A P2 vector space (3 components) on the surface mesh.
        orientation: Points (n, 3) -> vectors (n, 3) on the side N is to point to (each cell's
            normal is flipped to it at the cell's first node; the dome: towards its concave side).
        frame_axis: a in T1 = a x N / |a x N|; must not be parallel to N anywhere (a symmetry
            plane's normal: there T2 = a, and theta_1 = 0 keeps d in the plane).
        symmetry_planes: ``[(facets, plane normal), ...]``: the model's edges (local facet
            indices) on each of its symmetry planes. There N is the average over one side's
            cells only, which leans out of the plane by O(h^2); it is projected into it, so
            that N is the mirrored full model's normal (the two sides' average) and d stays in
            the plane.

    Raises:
        ValueError: a is (nearly) parallel to N somewhere (|a x N| < 0.1).
    """
    mesh = space.mesh
    comm = mesh.comm
    points = space.element.interpolation_points
    num_cells = mesh.topology.index_map(mesh.topology.dim).size_local
    cells = np.arange(num_cells, dtype=np.int32)
    nc = fem.Expression(_unit_cell_normal(mesh), points, comm=comm).eval(mesh, cells)
    nc = nc.reshape(num_cells, len(points), 3)
    X = fem.Expression(ufl.SpatialCoordinate(mesh), points, comm=comm).eval(mesh, cells)
    X = X.reshape(num_cells, len(points), 3)
    sign = np.sign(np.einsum("ij,ij->i", nc[:, 0], orientation(X[:, 0])))
    nc *= sign[:, None, None]
    # sum of the owned cells' normals at each node, then over ranks (scatter_reverse: add)
    N = fem.Function(space, name="normal")
    acc = N.x.array.reshape(-1, 3)
    np.add.at(acc, space.dofmap.list[:num_cells].ravel(), nc.reshape(-1, 3))
    N.x.scatter_reverse(la.InsertMode.add)
    fdim = mesh.topology.dim - 1
    mesh.topology.create_connectivity(fdim, mesh.topology.dim)
    for facets, plane_normal in symmetry_planes:
        # N - (N . m) m on the plane's nodes (m its unit normal; remote: every owner finds its)
        m = np.asarray(plane_normal, dtype=float) / np.linalg.norm(plane_normal)
        nodes = fem.locate_dofs_topological(space, fdim, np.asarray(facets, dtype=np.int32))
        acc[nodes] -= np.outer(acc[nodes] @ m, m)
    acc /= np.linalg.norm(acc, axis=1)[:, None]
    N.x.scatter_forward()
    acc = N.x.array.reshape(-1, 3)
    a = np.asarray(frame_axis, dtype=float)
    a = a / np.linalg.norm(a)
    t1 = np.cross(a, acc)
    size = np.linalg.norm(t1, axis=1)
    worst = comm.allreduce(float(size.min()) if len(size) else 1.0, op=MPI.MIN)
    if worst < 0.1:
        raise ValueError(
            f"the director frame axis {tuple(a)} is nearly parallel to the surface normal "
            f"(|a x N| = {worst:.3g} < 0.1): choose another shell frame axis"
        )
    t1 /= size[:, None]
    t2 = np.cross(acc, t1)
    T1, T2 = fem.Function(space, name="tangent_1"), fem.Function(space, name="tangent_2")
    T1.x.array[:] = t1.ravel()
    T2.x.array[:] = t2.ravel()
    return N, T1, T2


class ShellCavityProblem(CavityProblem):
    """A shell (mid-surface mesh) loaded through one air cavity; see the module docstring.

    Args (beyond :class:`workbench.problem.CavityProblem`'s, whose ``formulation`` and
    ``wetted_tags`` it does not use):
        thickness: t (mm).
        orientation: Side of the normal N (:func:`director_frame`).
        wetted_side: -1: the air is on the -N side, +1: on the +N side.
        frame_axis: Axis a of the nodal tangent frame (:func:`director_frame`).
        thickness_points: Gauss points through the thickness (the reference dome's cycle
            moved by 1-3.5 % from 2 to 3, its inflation to 40 mm^3 by < 2e-3 mbar).
        quadrature_degree: In-plane quadrature degree.
        rest_volume: The cavity's volume at rest (mm^3, the whole device): sets the constant
            of the volume (else ``wall_volume``, as for the solid, added to V_mid).
        symmetry_planes: ``{facet_tag: plane normal}``: the model's symmetry planes (the
            normal N is kept in them: :func:`director_frame`).

    Dirichlet components: 0, 1, 2 the displacement's, 3, 4 theta_1, theta_2 (a clamp: all
    five; a symmetry plane with normal a = frame_axis: the normal displacement and theta_1).
    """

    mirror_odd_kinds = (1, 3)
    """Odd under the mirror y -> -y: u_y and theta_1 (the rotation is a pseudovector:
    Theta' = -M Theta, and T1' = M T1, T2' = -M T2 at the image, M = diag(1, -1, 1))."""

    def __init__(
        self,
        comm,
        mesh,
        facet_tags,
        material,
        thickness: float,
        orientation: Callable[[np.ndarray], np.ndarray],
        dirichlet,
        control,
        wetted_side: int = -1,
        frame_axis=(0.0, 1.0, 0.0),
        thickness_points: int = 3,
        quadrature_degree: int = 4,
        rest_volume: float | None = None,
        symmetry_planes: dict[int, Sequence[float]] | None = None,
        **kwargs,
    ):
        self.thickness = float(thickness)
        self.symmetry_planes = dict(symmetry_planes or {})
        self._orientation = orientation
        self.wetted_side = int(wetted_side)
        self.frame_axis = frame_axis
        self.thickness_points = int(thickness_points)
        self.quadrature_degree = int(quadrature_degree)
        super().__init__(comm, mesh, facet_tags, material, [], dirichlet, control, **kwargs)
        if rest_volume is not None:  # the constant: V(rest) = the cavity's rest volume
            self.wall_volume = 0.0
            self.wall_volume = rest_volume / self.symmetry_factor - self._model_volume()

    def _discretise(self, facet_tags, wetted_tags, extra_residual):
        mesh = self.mesh
        self.thickness_constant = fem.Constant(mesh, self.thickness)
        cell = mesh.basix_cell()
        el_u = basix.ufl.element("Lagrange", cell, 2, shape=(3,))
        el_r = basix.ufl.element("Lagrange", cell, 2, shape=(2,))
        space = fem.functionspace(mesh, basix.ufl.mixed_element([el_u, el_r]))
        self.space = space
        self._displacement_space = space.sub(0)
        n_owned = space.dofmap.index_map.size_local * space.dofmap.index_map_bs
        parent = np.asarray(space.sub(0).collapse()[1])
        self.displacement_dofs_owned = parent[parent < n_owned]
        V3, _ = space.sub(0).collapse()
        planes = [(facet_tags.find(tag), m) for tag, m in self.symmetry_planes.items()]
        N, T1, T2 = director_frame(V3, self._orientation, self.frame_axis, planes)
        self.normal = N
        self.state = fem.Function(space, name="state")
        u, theta = ufl.split(self.state)
        self.u_ufl = u
        dx = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": self.quadrature_degree})

        # Director d = cos|Theta| N + sin|Theta|/|Theta| Theta x N, Theta = theta_i T_i.
        Theta = theta[0] * T1 + theta[1] * T2
        r = ufl.sqrt(ufl.dot(Theta, Theta) + ROTATION_EPS**2)
        d = ufl.cos(r) * N + ufl.sin(r) / r * ufl.cross(Theta, N)
        self.director_ufl = d
        # Cell normal nc, on N's side; P = I - nc nc = grad X on the surface.
        nc = _unit_cell_normal(mesh)
        nc = ufl.sign(ufl.dot(nc, N)) * nc
        P = ufl.Identity(3) - ufl.outer(nc, nc)
        grad_phi = P + ufl.grad(u)
        grad_N, grad_d = ufl.grad(N), ufl.grad(d)

        self.cell_normal = nc

        def stretch(A_psi, A_chi):
            # 1/det F, as exp(-ln det F): NaN (a rejected iterate) once a fibre turns through
            # the surface (det F <= 0), as ln J of the solid
            return ufl.exp(ufl.ln(ufl.det(A_psi)) - ufl.ln(ufl.det(A_chi)))

        def maps(zeta):
            # A_Psi = P + zeta grad N + N nc, A_chi = grad phi + zeta grad d + d nc
            A_psi = P + zeta * grad_N + ufl.outer(N, nc)
            A_chi = grad_phi + zeta * grad_d + ufl.outer(d, nc)
            return A_psi, A_chi, stretch(A_psi, A_chi)

        def stretched(A_psi, A_chi, alpha):
            # F~ = (A_chi + (alpha - 1) d nc) A_Psi^-1, det F~ = 1
            return (A_chi + (alpha - 1.0) * ufl.outer(d, nc)) * ufl.inv(A_psi)

        self.deformation_gradient = lambda zeta: stretched(*maps(zeta))
        mu = self.material.mu
        half = 0.5 * self.thickness_constant
        energy_density = 0
        for point, weight in gauss_legendre(self.thickness_points, 1.0):
            zeta, weight = point * half, weight * half
            # W = mu/2 (F~ : F~ - 3), dV = det A_Psi dA dzeta
            A_psi, A_chi, alpha = maps(zeta)
            F = stretched(A_psi, A_chi, alpha)
            energy_density += weight * 0.5 * mu * (ufl.inner(F, F) - 3.0) * ufl.det(A_psi)
        energy = energy_density * dx
        # the mid-surface's thickness stretch alpha_0 (the layers stay at zeta d: placing them at
        # zeta alpha_0 d, without grad alpha_0, moved the cycle's W_in from -4.5 to -8.6 % of
        # the solid's, measured)
        self.thickness_stretch_ufl = maps(0.0)[2]
        X = ufl.SpatialCoordinate(mesh)

        # Cavity volume. The material between the mid-surface (a material surface) and the
        # wetted face is incompressible, so V_cavity = V_mid(u) - its constant volume: the
        # volume enclosed by the mid-surface, V_mid = -s/3 \int x . n da, x = X + u,
        # n da = (A j0 x A j1) / |j0 x j1| dA with A = grad x, j0, j1 the cell's tangents
        # (oriented by N), s = wetted_side, fixes every change of V exactly (and is continuous:
        # a face offset by the thickness stretch, which jumps between cells, is not).
        x = X + u
        A = ufl.grad(x)
        J = ufl.Jacobian(mesh)
        j0, j1 = J[:, 0], J[:, 1]
        ref = ufl.cross(j0, j1)
        n_da = ufl.sign(ufl.dot(ref, N)) * ufl.cross(A * j0, A * j1) / ufl.sqrt(ufl.dot(ref, ref))
        volume = -self.wetted_side / 3.0 * ufl.dot(x, n_da) * dx

        return self._residual_forms(
            energy,
            volume,
            u,
            dx,
            extra_residual,
            thickness=self.thickness_constant,
            shell_kinematics=(grad_phi, d),
        )

    def _component_space(self, component: int):
        if component < 3:
            return self.space.sub(0).sub(component)
        return self.space.sub(1).sub(component - 3)

"""Thick-sphere octant for the solver verification (exact inflation solution).

One eighth of a hollow sphere, inner radius A, outer radius B, centred at the origin, in the
octant x, y, z >= 0. Physical groups (names and tags, module constants):

====================  ===  =======================================================
name                  tag  entity
====================  ===  =======================================================
``solid``             1    the volume (dim 3)
``inner``             1    r = A, the cavity surface (dim 2)
``outer``             2    r = B (dim 2)
``sym_x``             3    the plane x = 0 (dim 2)
``sym_y``             4    the plane y = 0 (dim 2)
``sym_z``             5    the plane z = 0 (dim 2)
====================  ===  =======================================================

The cavity volume enclosed by ``inner`` and the three planes is (1/8)(4/3) pi A^3
(:func:`octant_cavity_volume`). With ``order=2`` the mesh is curved (gmsh ``setOrder(2)``,
10-node tetrahedra whose edge mid-nodes lie on the spheres).

Usage::

    from geometry.sphere import sphere_octant_mesh, INNER
    mesh_data, info = sphere_octant_mesh(comm, 1.0, 1.5, size=0.1, order=2, layers=4)

or, with your own gmsh driver, ``dolfinx_mesh_from_gmsh(comm, lambda:
build_sphere_octant(1.0, 1.5, 0.1, 2))``.
"""

from __future__ import annotations

import math
from typing import Any

import gmsh
import numpy as np

from geometry.quality import quality_report
from workbench.config import SettingsError, check_choice, check_range

SOLID = 1
"""Physical tag of the volume ``solid``."""
INNER = 1
"""Physical tag of the inner (cavity) surface ``inner``."""
OUTER = 2
"""Physical tag of the outer surface ``outer``."""
SYM_X = 3
"""Physical tag of the symmetry plane x = 0 (``sym_x``)."""
SYM_Y = 4
"""Physical tag of the symmetry plane y = 0 (``sym_y``)."""
SYM_Z = 5
"""Physical tag of the symmetry plane z = 0 (``sym_z``)."""

FACET_TAGS = {"inner": INNER, "outer": OUTER, "sym_x": SYM_X, "sym_y": SYM_Y, "sym_z": SYM_Z}
"""Facet physical groups by name."""
CELL_TAGS = {"solid": SOLID}
"""Cell physical groups by name."""


def octant_cavity_volume(inner_radius: float) -> float:
    """Reference volume of the octant cavity, (1/8)(4/3) pi A^3."""
    return math.pi * inner_radius**3 / 6.0


def octant_solid_volume(inner_radius: float, outer_radius: float) -> float:
    """Material volume of the octant, (1/8)(4/3) pi (B^3 - A^3)."""
    return math.pi * (outer_radius**3 - inner_radius**3) / 6.0


def _validate(inner_radius, outer_radius, size, order, layers) -> None:
    a = check_range("sphere.inner_radius", inner_radius, 0.0, low_open=True)
    check_range("sphere.outer_radius", outer_radius, a, low_open=True)
    check_range("sphere.size", size, 0.0, outer_radius, low_open=True)
    check_choice("sphere.order", order, (1, 2))
    if layers is not None:
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
            raise SettingsError(f"sphere.layers = {layers!r} must be an integer >= 1 or None")


def build_sphere_octant(
    inner_radius: float,
    outer_radius: float,
    size: float,
    order: int = 2,
    layers: int | None = None,
) -> dict[str, Any]:
    """Build and mesh the thick-sphere octant in the current gmsh model.

    Initialises gmsh if it is not (the caller finalises). Replaces the current model.

    Args:
        inner_radius: A > 0.
        outer_radius: B > A.
        size: Characteristic element size (mm or whatever unit A, B are in).
        order: Geometry/element order, 1 (straight 4-node tets) or 2 (curved 10-node tets).
        layers: If given, the element size is capped at (B - A) / layers so that there are at
            least about ``layers`` elements through the wall.

    Returns:
        Info dict: ``cell_tags``, ``facet_tags`` (name -> tag), ``inner_radius``,
        ``outer_radius``, ``cavity_volume`` (exact), ``solid_volume`` (exact), ``size`` (the
        size used), ``order`` and ``quality`` (see :func:`geometry.quality.quality_report`).

    Raises:
        SettingsError: On invalid arguments (before any gmsh call).
    """
    _validate(inner_radius, outer_radius, size, order, layers)
    a, b = float(inner_radius), float(outer_radius)
    h = float(size) if layers is None else min(float(size), (b - a) / layers)
    if not gmsh.isInitialized():
        gmsh.initialize(interruptible=False)
        gmsh.option.setNumber("General.Terminal", 0)
    gmsh.model.add("sphere_octant")
    occ = gmsh.model.occ
    outer = occ.addSphere(0, 0, 0, b)
    inner = occ.addSphere(0, 0, 0, a)
    shell, _ = occ.cut([(3, outer)], [(3, inner)])
    box = occ.addBox(0, 0, 0, 2 * b, 2 * b, 2 * b)
    solid, _ = occ.intersect(shell, [(3, box)])
    occ.synchronize()
    vols = [t for d, t in solid if d == 3]
    if len(vols) != 1:
        raise RuntimeError(f"sphere octant: expected one volume, got {solid}")
    groups: dict[str, list[int]] = {k: [] for k in FACET_TAGS}
    tol = 1e-6 * b
    for _, s in gmsh.model.getBoundary([(3, vols[0])], oriented=False):
        bb = np.array(gmsh.model.getBoundingBox(2, s))
        if bb[3] - bb[0] < tol:
            groups["sym_x"].append(s)
        elif bb[4] - bb[1] < tol:
            groups["sym_y"].append(s)
        elif bb[5] - bb[2] < tol:
            groups["sym_z"].append(s)
        elif max(bb[3], bb[4], bb[5]) < 0.5 * (a + b):  # the patch reaches r on an axis
            groups["inner"].append(s)
        else:
            groups["outer"].append(s)
    for name, ents in groups.items():
        if len(ents) != 1:
            raise RuntimeError(f"sphere octant: surface group {name} has {ents}")
        gmsh.model.addPhysicalGroup(2, ents, FACET_TAGS[name], name=name)
    gmsh.model.addPhysicalGroup(3, vols, SOLID, name="solid")
    gmsh.option.setNumber("Mesh.MeshSizeMin", 0.5 * h)
    gmsh.option.setNumber("Mesh.MeshSizeMax", h)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 1)
    gmsh.model.mesh.generate(3)
    if order == 2:
        gmsh.model.mesh.setOrder(2)
    return {
        "cell_tags": dict(CELL_TAGS),
        "facet_tags": dict(FACET_TAGS),
        "inner_radius": a,
        "outer_radius": b,
        "cavity_volume": octant_cavity_volume(a),
        "solid_volume": octant_solid_volume(a, b),
        "size": h,
        "order": int(order),
        "quality": quality_report(3),
    }


def sphere_octant_mesh(
    comm,
    inner_radius: float,
    outer_radius: float,
    size: float,
    order: int = 2,
    layers: int | None = None,
    rank: int = 0,
):
    """Build the octant with gmsh on ``rank`` and return ``(mesh_data, info)`` on all ranks.

    Arguments as :func:`build_sphere_octant`; ``mesh_data`` is a ``dolfinx.io.gmsh.MeshData``
    with ``facet_tags`` valued by :data:`FACET_TAGS` and ``cell_tags`` by :data:`CELL_TAGS`.
    Validation errors are raised on every rank.
    """
    from workbench.mesh_io import dolfinx_mesh_from_gmsh

    _validate(inner_radius, outer_radius, size, order, layers)
    return dolfinx_mesh_from_gmsh(
        comm,
        lambda: build_sphere_octant(inner_radius, outer_radius, size, order, layers),
        rank=rank,
        gdim=3,
    )

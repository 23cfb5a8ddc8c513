r"""The dome's mid-surface as a curved triangle mesh in 3D, for the shell model.

The same exact mid-surface as the solid's (:mod:`geometry.shape`, the rational Bezier patch of
the ``"cap"`` profile, base circle z = 0 to apex (s, 0, -h)), meshed as a surface in gmsh (OCC)
with 6-node triangles on the exact surface::

    z = 0  ===+=======================+=== clamp (the base circle: a curve here)
                \\                   //
                  \\__[ tip r < d/2 ]_//     the tip region: the surface inside the
                                             cylinder r = d/2 about the tip axis

Cells ``shell`` (flank) and ``tip`` (the tip region, where the pillar is glued); facets (curves)
``clamp`` (the base circle) and ``symmetry`` (y = 0, half variant). The in-plane size is
``mesh.size``, refined to ``refine_factor * size`` at the clamp and the tip edge as the solid's
(:func:`geometry.dome._size_fields`), so a shell and a solid of the same ``mesh.size`` have the
same in-plane resolution. Only the ``"cap"`` profile, the rigid pillar and no extra tip thickness
are offered (the reference scene); the rest is rejected before any gmsh call.
"""

from __future__ import annotations

import time
from typing import Any

import gmsh
import numpy as np

from geometry.dome import (
    CLAMP,
    SHELL,
    SYMMETRY,
    TIP,
    _patch,
    _remove_orphans,
    _size_fields,
    finish_full_model,
    validate,
)
from geometry.params import DomeGeometry, MeshOptions, SettingsError
from geometry.quality import quality_report

SHELL_VARIANTS = ("half", "full")


def validate_midsurface(geometry: DomeGeometry, mesh: MeshOptions, variant: str) -> None:
    """Reject what the shell model does not offer (before any gmsh call)."""
    if variant not in SHELL_VARIANTS:
        raise SettingsError(f"model.variant = {variant!r} must be one of {SHELL_VARIANTS} (shell)")
    if geometry.profile != "cap":
        raise SettingsError(f"geometry.profile = {geometry.profile!r} must be 'cap' (shell)")
    if geometry.pillar != "rigid":
        raise SettingsError(f"geometry.pillar = {geometry.pillar!r} must be 'rigid' (shell)")
    if geometry.clamp != "normal":
        raise SettingsError(
            f"geometry.clamp = {geometry.clamp!r} must be 'normal' (shell: its clamped edge is the "
            "section along the mid-surface's normals)"
        )
    if geometry.tip_cut != "normal":
        raise SettingsError(
            f"geometry.tip_cut = {geometry.tip_cut!r} must be 'normal' (shell: its tip region "
            "ends at the mid-surface's distance d/2 from the axis, along the normals)"
        )
    if geometry.tip_extra_thickness != 0.0:
        raise SettingsError(
            f"geometry.tip_extra_thickness = {geometry.tip_extra_thickness!r} must be 0 (shell)"
        )
    if geometry.imperfection != 0.0:
        raise SettingsError(f"geometry.imperfection = {geometry.imperfection!r} must be 0 (shell)")
    if mesh.order != 2:
        raise SettingsError(f"mesh.order = {mesh.order!r} must be 2 (shell: curved triangles)")
    validate(geometry, mesh, "full" if variant == "full" else "half")  # the general ranges


def build_midsurface_model(geometry: DomeGeometry, mesh: MeshOptions, variant: str) -> dict:
    """Build and mesh the mid-surface in the current gmsh session; return an info dict.

    The full variant with ``mesh.mirror`` (the scene's default) is the half's mesh plus its
    mirror image, as the solid's (:func:`geometry.dome.finish_full_model`): a mirror-symmetric
    mesh, which the mirror follower's state map needs.
    """
    if variant != "full" or not mesh.mirror:
        return _mesh_midsurface(geometry, mesh, variant)
    info = _mesh_midsurface(geometry, mesh, "half")
    finish_full_model(info, mirror=True)
    return info


def _mesh_midsurface(geometry: DomeGeometry, mesh: MeshOptions, variant: str) -> dict:
    """The mid-surface of the variant meshed freely (the full one without a mirror plane)."""
    t0 = time.perf_counter()
    g = geometry
    occ = gmsh.model.occ
    gmsh.model.add(f"midsurface_{variant}")
    gmsh.option.setNumber("General.NumThreads", 1)
    gmsh.option.setNumber("Geometry.Tolerance", 1e-9 * g.D)
    gmsh.option.setNumber("Geometry.ToleranceBoolean", 1e-9 * g.D)
    P, w = g.mid_surface.control_net(1.0)
    faces = [_patch(P, w)]
    if variant == "full":
        image = occ.copy([(2, faces[0])])
        occ.mirror(image, 0.0, 1.0, 0.0, 0.0)
        faces.append(image[0][1])
    # split by the tip cylinder r = d/2 about the tip axis (its volume pieces are dropped)
    cyl = occ.addCylinder(g.s, 0.0, -g.h - g.t, 0.0, 0.0, g.h + 2 * g.t, g.a)
    _, pieces = occ.fragment([(2, f) for f in faces], [(3, cyl)])
    occ.synchronize()
    kept = sorted({t for piece in pieces[: len(faces)] for d, t in piece if d == 2})
    _remove_orphans(2, kept)  # the cylinder's volume and faces
    groups: dict[int, list[int]] = {SHELL: [], TIP: []}
    for _, f in gmsh.model.getEntities(2):
        c = occ.getCenterOfMass(2, f)
        groups[TIP if np.hypot(c[0] - g.s, c[1]) < g.a else SHELL].append(f)
    tol = 1e-7 * g.D
    curves: dict[int, list[int]] = {CLAMP: [], SYMMETRY: []}
    for _, c in gmsh.model.getEntities(1):
        lo, hi = gmsh.model.getParametrizationBounds(1, c)
        pts = np.asarray(gmsh.model.getValue(1, c, list(np.linspace(lo[0], hi[0], 9))))
        pts = pts.reshape(-1, 3)
        if np.all(np.abs(pts[:, 2]) < tol):
            curves[CLAMP].append(c)
        elif variant == "half" and np.all(np.abs(pts[:, 1]) < tol):
            curves[SYMMETRY].append(c)
    t_cad = time.perf_counter()
    _size_fields(g, mesh, 3)
    gmsh.option.setNumber("Mesh.Algorithm", 6)
    gmsh.option.setNumber("Mesh.Optimize", 1)
    gmsh.model.mesh.generate(2)
    gmsh.model.mesh.setOrder(2)
    t_mesh = time.perf_counter()
    gmsh.model.addPhysicalGroup(2, groups[SHELL], SHELL, name="shell")
    gmsh.model.addPhysicalGroup(2, groups[TIP], TIP, name="tip")
    gmsh.model.addPhysicalGroup(1, curves[CLAMP], CLAMP, name="clamp")
    if curves[SYMMETRY]:
        gmsh.model.addPhysicalGroup(1, curves[SYMMETRY], SYMMETRY, name="symmetry")
    if not groups[TIP] or not groups[SHELL] or not curves[CLAMP]:
        raise RuntimeError(f"mid-surface groups: faces {groups}, curves {curves}")
    return {
        "variant": variant,
        "gdim": 3,
        "tdim": 2,
        "cell_tags": {"shell": SHELL, "tip": TIP},
        "facet_tags": {"clamp": CLAMP, **({"symmetry": SYMMETRY} if curves[SYMMETRY] else {})},
        "geometry": g.to_dict(),
        "mesh": mesh.to_dict(),
        "derived": g.derived(),
        "quality": quality_report(2, raise_on_invalid=True),
        "timing": {"cad": t_cad - t0, "mesh": t_mesh - t_cad, "total": time.perf_counter() - t0},
    }


def build_midsurface_mesh(
    comm, geometry: DomeGeometry, mesh: MeshOptions, variant: str = "half", rank: int = 0
) -> tuple[Any, dict]:
    """Mesh the mid-surface on ``rank``; return ``(mesh_data, info)`` on all ranks (collective).

    ``mesh_data.mesh`` has tdim 2 and gdim 3 (6-node triangles), ``cell_tags`` the shell and
    tip regions, ``facet_tags`` the clamp and symmetry curves.
    """
    from workbench.mesh_io import dolfinx_mesh_from_gmsh

    validate_midsurface(geometry, mesh, variant)
    return dolfinx_mesh_from_gmsh(
        comm, lambda: build_midsurface_model(geometry, mesh, variant), rank=rank, gdim=3
    )

r"""Parametric eccentric snapping dome in gmsh (OpenCASCADE): construction, groups, meshing.

Two mid-surface profiles (``DomeGeometry.profile``, see :mod:`geometry.shape`)::

    "cap" (default)     z = 0 ====+==================================+==== clamp plane
                         shallow    \\                              //  steep
                         flank        \\__                      __//    flank
                                          \\___[ tip region ]__//       apex (s, 0, -h),
                                                |<--- d --->|           horizontal tangent
    "tangent_torus"     z = 0 ====+==================================+====
                                    \\                              ||
                                     \\_                          _//
                                        \\______[ tip disc ]______//    flat, z = -h
                                                |<--- d --->|

    chamber (air) below; floor z = -chamber_depth; rigid wall r = D/2 + clearance (not meshed)

1. Mid-surface: two rational Bezier patches (the y >= 0 half and its mirror image; degree
   2 x 3 for the torus, 3 x 3 for the cap), see :mod:`geometry.shape`. Every horizontal
   section is a circle; the base circle (radius D/2, centre 0, z = 0) is exact. Torus: the
   tip edge circle (radius d/2, centre (s, 0, -h)) is exact and the shell is tangent to the
   flat tip disc along it. Cap: row 0 is a degenerate circle (a pole) at the apex; for s = 0
   the patches are exactly the spherical cap of radius (R^2 + h^2)/(2h).
2. The mid-surface, the tip disc (torus) and a cap in z = z_c close a solid; OCC
   ``addThickSolid`` (exact offset surfaces, BRepOffset) with the cap removed gives the
   material between the mid-surface and its offset at distance o, for o = +-t/2 and the
   interior layer levels o_k = t (k/n - 1/2). Torus: z_c = 0, the offsets are trimmed by the
   clamp plane. Cap: the patches are the mid-surface continued (same rational surface) up to
   z_c = t, and the layers are cut by z = 0 afterwards, because OCC extends an offset face
   past its basis surface only approximately (2.5e-4 mm off at the clamp otherwise). Either
   way the clamp ring face is the shell's section by z = 0 (``clamp = "normal"``: the cap's
   section along the mid-surface's normals at the base circle instead, a loft through
   normal segments; ``tip_cut = "normal"`` cuts the tip region likewise, not by the cylinder
   of step 3). Layers are differences/unions
   of these thick solids, so n layers need no element-size trick and 1 layer has no
   internal face.
3. A cylinder r = d/2 around the tip axis splits every layer into the tip (own volume group)
   and the flank. Torus: because the shell is tangent to the disc, the offsets of the tip
   edge are vertical and this cut is the exact thickness cross-section; a thicker tip adds a
   cylinder on the disc's upper face. Cap: the tip region is the curved central part of the
   shell (the cut is oblique to the shell); a thicker tip is its upper face extruded along
   +z; a soft pillar is the upper face within the pillar radius (split off by a second
   cylinder) extruded by H (extrusions share their base faces: no further boolean).
4. Variants: ``full``; ``half`` = the same solids cut by y = 0 (y >= 0 kept; the eccentricity
   lies in the mirror plane); ``axisymmetric`` (s = 0 only) = the section of the 3D solids by
   the half-plane y = 0, x >= 0, rotated into the (x, y) plane: x = r, y = z.
5. Mesh: tetrahedra (triangles for the meridian) of size ``mesh.size``, refined to
   ``refine_factor * size`` at the clamp edges and the tip edge (the curves on the tip
   cylinder), growing back over ``refine_distance``; ``setOrder(2)`` for curved 10-node
   tetrahedra (6-node triangles).

Physical groups (names and tags are module constants; facets are surfaces in 3D and curves in
the meridian): cells ``shell`` (flank), ``tip`` (tip region), ``pillar`` (soft pillar only);
facets ``clamp`` (section by z = 0, or along the normals), ``wetted`` (lower, convex face incl.
the tip's lower face: the cavity surface), ``outer`` (upper, concave face, to the atmosphere; a
thicker tip's step side), ``tip_top`` (the tip's upper face, flat for the torus, curved for the
cap, where the pillar is glued), ``symmetry`` (y = 0, half variant), ``axis`` (r = 0, meridian),
``pillar_surface`` (soft pillar's free surface).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import gmsh
import numpy as np

from geometry.params import VARIANTS, DomeGeometry, MeshOptions
from geometry.quality import quality_report
from workbench.config import SettingsError, check_choice

SHELL = 1
"""Cell tag of the flank (``shell``)."""
TIP = 2
"""Cell tag of the tip disc (``tip``)."""
PILLAR = 3
"""Cell tag of the soft pillar (``pillar``)."""

CLAMP = 1
"""Facet tag of the clamp ring face in z = 0 (``clamp``)."""
WETTED = 2
"""Facet tag of the wetted (cavity, lower) surface (``wetted``)."""
OUTER = 3
"""Facet tag of the outer (upper, atmosphere) surface (``outer``)."""
TIP_TOP = 4
"""Facet tag of the tip disc's upper face (``tip_top``)."""
SYMMETRY = 5
"""Facet tag of the mirror plane y = 0 in the half variant (``symmetry``)."""
AXIS = 6
"""Facet tag of the symmetry axis r = 0 in the meridian variant (``axis``)."""
PILLAR_SURFACE = 7
"""Facet tag of the soft pillar's free surface (``pillar_surface``)."""

CELL_TAGS = {"shell": SHELL, "tip": TIP, "pillar": PILLAR}
FACET_TAGS = {
    "clamp": CLAMP,
    "wetted": WETTED,
    "outer": OUTER,
    "tip_top": TIP_TOP,
    "symmetry": SYMMETRY,
    "axis": AXIS,
    "pillar_surface": PILLAR_SURFACE,
}


def validate(geometry: DomeGeometry, mesh: MeshOptions, variant: str) -> None:
    """All checks that must pass before gmsh is called."""
    check_choice("mesh.variant", variant, VARIANTS)
    geometry.validate()
    mesh.validate(geometry)
    if geometry.imperfection and variant != "full":
        raise SettingsError(
            f"geometry.imperfection = {geometry.imperfection!r} breaks the mirror symmetry: "
            f"it needs the full variant, not {variant!r}"
        )
    if variant == "axisymmetric":
        if geometry.s != 0:
            raise SettingsError(
                f"geometry.s = {geometry.s!r} must be 0 for the axisymmetric variant"
            )
        if geometry.pillar == "soft":
            raise SettingsError(
                "geometry.pillar = 'soft' is not available in the axisymmetric variant"
            )


# ---------------------------------------------------------------------------------------
def _patch(P: np.ndarray, w: np.ndarray) -> int:
    occ = gmsh.model.occ
    tags, ws = [], []
    for j in range(P.shape[1]):
        for i in range(P.shape[0]):
            tags.append(occ.addPoint(*map(float, P[i, j])))
            ws.append(float(w[i, j]))
    surf = occ.addBSplineSurface(
        tags,
        P.shape[0],
        degreeU=P.shape[0] - 1,
        degreeV=3,
        weights=ws,
        knotsU=[0.0, 1.0],
        knotsV=[0.0, 1.0],
        multiplicitiesU=[P.shape[0], P.shape[0]],
        multiplicitiesV=[4, 4],
    )
    occ.remove([(0, p) for p in tags])  # control points are not part of the surface
    return surf


def _remove_orphans(top_dim: int, keep: list[int]) -> None:
    """Remove every entity that is not in the closure of the ``keep`` entities of top_dim."""
    closure: set[tuple[int, int]] = set()
    frontier = {(top_dim, v) for v in keep}
    while frontier:
        closure |= frontier
        nxt = set()
        for e in frontier:
            if e[0] > 0:
                for d, t in gmsh.model.getBoundary([e], combined=False, oriented=False):
                    nxt.add((d, abs(t)))
        frontier = nxt - closure
    for d in range(3, -1, -1):  # highest dimension first: a bound sub-shape is not removed
        orphans = [e for e in gmsh.model.getEntities(d) if e not in closure]
        if orphans:
            gmsh.model.occ.remove(orphans)
            gmsh.model.occ.synchronize()
    left = [e for d in range(4) for e in gmsh.model.getEntities(d) if e not in closure]
    if left:
        raise RuntimeError(f"could not remove stray CAD entities {left}")


def _mid_solid(g: DomeGeometry) -> tuple[int, int]:
    """Closed solid bounded by the mid-surface, the tip disc and the cap z = 0: (vol, cap).

    Cap profile: no tip disc; the two patches meet the apex in degenerate (pole) edges. The
    patches are the mid-surface continued up to z = t (u_end > 1, the same rational surface),
    closed by a cap in z = t: OCC extends an offset face beyond its basis surface only
    approximately (polynomial extension, 2.5e-4 mm off the exact offset sphere at the clamp
    for s = 0), so the thick solids are built from this taller surface and then cut by z = 0
    (in the main fragment of :func:`_build_solids`), where the offsets are still exact.
    """
    occ = gmsh.model.occ
    mid = g.mid_surface
    z_cap = g.t if g.profile == "cap" else 0.0
    P, w = mid.control_net(mid.height_parameter(z_cap) if z_cap else 1.0)
    s1 = _patch(P, w)
    s2 = occ.copy([(2, s1)])
    occ.mirror(s2, 0.0, 1.0, 0.0, 0.0)
    occ.fragment([(2, s1)], s2)
    occ.synchronize()
    faces = [t for _, t in gmsh.model.getEntities(2)]
    tip_edges, base_edges = [], []
    tol = 1e-6 * g.D
    for _, c in gmsh.model.getBoundary([(2, f) for f in faces], combined=True, oriented=False):
        bb = gmsh.model.getBoundingBox(1, c)
        if bb[5] < -g.h + tol:
            tip_edges.append(c)
        elif bb[2] > z_cap - tol:
            base_edges.append(c)
    if g.profile == "cap":  # the apex: two degenerate edges (points), no tip disc face
        if len(base_edges) != 2:
            raise RuntimeError(f"mid-surface edges: base {base_edges}")
        tip_faces = []
    else:
        if len(tip_edges) != 2 or len(base_edges) != 2:
            raise RuntimeError(f"mid-surface edges: tip {tip_edges}, base {base_edges}")
        tip_faces = [occ.addPlaneSurface([occ.addCurveLoop(tip_edges)])]
    cap = occ.addPlaneSurface([occ.addCurveLoop(base_edges)])
    vol = occ.addVolume([occ.addSurfaceLoop(faces + tip_faces + [cap])])
    occ.synchronize()
    return vol, cap


def _layers(g: DomeGeometry, n: int) -> list[int]:
    """Volumes of the n layers through the thickness (outermost on the wetted side last)."""
    occ = gmsh.model.occ
    vmid, cap = _mid_solid(g)
    eps = 1e-12 * g.t
    levels = [g.t * (k / n - 0.5) for k in range(n + 1)]
    levels = [0.0 if abs(o) < eps else o for o in levels]
    thick = {}  # T(o): material between the mid-surface and its offset at distance o
    for o in levels:
        if o != 0.0:
            out = occ.addThickSolid(vmid, [cap], o)
            if len(out) != 1:
                raise RuntimeError(f"addThickSolid({o}) gave {out}")
            thick[o] = out[0][1]
    occ.synchronize()
    layers = []
    for k in range(n):
        lo, hi = levels[k], levels[k + 1]
        keep = {"removeObject": False, "removeTool": False}
        if lo < 0.0 < hi:  # straddles the mid-surface: T(lo) union T(hi), no internal face
            res, _ = occ.fuse([(3, thick[lo])], [(3, thick[hi])], **keep)
        elif hi == 0.0 or lo == 0.0:  # touches the mid-surface
            res = occ.copy([(3, thick[lo if hi == 0.0 else hi])])
        elif hi < 0.0:  # outer (concave) side: T(lo) minus T(hi)
            res, _ = occ.cut([(3, thick[lo])], [(3, thick[hi])], **keep)
        else:  # wetted side: T(hi) minus T(lo)
            res, _ = occ.cut([(3, thick[hi])], [(3, thick[lo])], **keep)
        if len(res) != 1:
            raise RuntimeError(f"layer {k}: boolean gave {res}")
        layers.append(res[0][1])
    occ.remove([(3, v) for v in thick.values()] + [(3, vmid)], recursive=True)
    occ.synchronize()
    return layers


def _fragment_keep(objects: list[int], tools: list[int]):
    """Fragment volumes; return (map object index -> list of piece tags, tool piece sets)."""
    occ = gmsh.model.occ
    _, omap = occ.fragment([(3, v) for v in objects], [(3, v) for v in tools])
    occ.synchronize()
    obj_pieces = [[t for d, t in m if d == 3] for m in omap[: len(objects)]]
    tool_pieces = [{t for d, t in m if d == 3} for m in omap[len(objects) :]]
    return obj_pieces, tool_pieces


def _outward_z(g: DomeGeometry, face: int, vol: int) -> tuple[float, np.ndarray]:
    """Z component of the outward unit normal of ``face`` of ``vol``, and the sample point.

    The sample is taken inside the face, away from the cap's pole (OCC evaluates an offset
    surface at the pole on the wrong side of its basis surface).
    """
    lo, hi = gmsh.model.getParametrizationBounds(2, face)
    for fu, fv in ((0.5, 0.5), (0.3, 0.5), (0.7, 0.5), (0.5, 0.3), (0.5, 0.7), (0.2, 0.2)):
        par = [lo[0] + fu * (hi[0] - lo[0]), lo[1] + fv * (hi[1] - lo[1])]
        if gmsh.model.isInside(2, face, par, parametric=True):
            break
    x = np.asarray(gmsh.model.getValue(2, face, par))
    n = np.asarray(gmsh.model.getNormal(face, par))
    n = n / np.linalg.norm(n)
    if gmsh.model.isInside(3, vol, list(x + 0.05 * g.t * n)):
        n = -n
    return float(n[2]), x


def _tip_top_faces(g: DomeGeometry, tip_vols: list[int], radius: float) -> list[int]:
    """The cap's tip top faces within ``radius`` of the tip axis.

    They are the free faces of the tip volumes whose outward normal points up.
    """
    owners: dict[int, list[int]] = {}
    for _, v in gmsh.model.getEntities(3):
        for _, f in gmsh.model.getBoundary([(3, v)], oriented=False):
            owners.setdefault(abs(f), []).append(v)
    top = []
    for f, vs in sorted(owners.items()):
        if len(vs) == 1 and vs[0] in tip_vols:
            nz, x = _outward_z(g, f, vs[0])
            if nz > 0.5 and math.hypot(x[0] - g.s, x[1]) < radius:
                top.append(f)
    if not top:
        raise RuntimeError("could not find the tip's upper face")
    return top


NORMAL_SECTIONS = 33
"""Normal segments a half through which each cutting surface of a normal section is lofted."""


def _near_base_circle(g: DomeGeometry, X: np.ndarray, dim: int) -> np.ndarray:
    """Points within 0.8 t of the base circle (r = D/2, z = 0); the meridian's y is z."""
    r, z = (X[:, 0], X[:, 1]) if dim == 1 else (np.hypot(X[:, 0], X[:, 1]), X[:, 2])
    return np.hypot(r - g.R, z) < 0.8 * g.t


def _on_tip_edge(g: DomeGeometry, r: np.ndarray, z: np.ndarray) -> bool:
    """Whether points (distance r from the tip axis, height z) lie on the tip region's edge."""
    if g.tip_cut == "normal":  # the section along the normals: within t/2 of the mid edge
        return bool(np.all(np.abs(r - g.a) < 0.6 * g.t) and np.all(z < -0.5 * g.h))
    return bool(np.all(np.abs(r - g.a) < 1e-6 * g.D))


def _on_clamp(g: DomeGeometry, X: np.ndarray, dim: int) -> bool:
    """Whether the points of a boundary entity (dim 2 in 3D, 1 in the meridian) are the clamp's."""
    if g.clamp == "normal":
        return bool(np.all(_near_base_circle(g, X, dim)))
    return bool(np.all(np.abs(X[:, 2 if dim == 2 else 1]) < 1e-7 * g.D))


def _normal_loft(g: DomeGeometry, u: np.ndarray, v: np.ndarray) -> list[tuple[int, int]]:
    """The surface of the mid-surface's normals along the curve (u(v), v), |e| <= 0.8 t.

    A loft through the normal segments at the given points (each contained exactly) of the
    y >= 0 half, and its mirror image.
    """
    occ = gmsh.model.occ
    X, N = g.mid_surface.point(u, v), g.mid_surface.normal(u, v)
    wires = []
    for lo, hi in zip(X - 0.8 * g.t * N, X + 0.8 * g.t * N, strict=True):
        wires.append(occ.addWire([occ.addLine(occ.addPoint(*lo), occ.addPoint(*hi))]))
    loft = [e for e in occ.addThruSections(wires, makeSolid=False, makeRuled=False) if e[0] == 2]
    image = occ.copy(loft)
    occ.mirror(image, 0.0, 1.0, 0.0, 0.0)
    return loft + image


def _cut_by_normal_sections(g: DomeGeometry, layers: list[int]) -> tuple[list[int], set[int]]:
    """The cap's layers (continued up to z = t) cut along the mid-surface's normals.

    Clamp "normal": at the base circle (the rim band beyond it, the piece whose centre of mass
    lies above z = -t/2, is dropped); tip_cut "normal": at the mid-surface's distance d/2 from
    the tip axis (the piece holding the apex is the tip). Returns the volumes and the tip's
    among them (empty unless tip_cut is "normal").
    """
    occ = gmsh.model.occ
    v = np.linspace(0.0, 1.0, NORMAL_SECTIONS)
    cutters = []
    if g.clamp == "normal":
        cutters += _normal_loft(g, np.ones_like(v), v)
    if g.tip_cut == "normal":
        cutters += _normal_loft(g, g.mid_surface.radius_parameter(v, 0.0, g.a), v)
    occ.synchronize()
    _, omap = occ.fragment([(3, layer) for layer in layers], cutters)
    occ.synchronize()
    kept, tip = [], set()
    for pieces in omap[: len(layers)]:
        vols = [t for d, t in pieces if d == 3]
        com = {w: occ.getCenterOfMass(3, w) for w in vols}
        if g.clamp == "normal":  # the rim band beyond the clamp's section (up to z = t):
            # the one piece whose centre of mass lies above z = -t/2 (the band spans about
            # -t/2 < z < t, the flank and the tip reach down to the apex)
            beyond = [w for w in vols if com[w][2] > -0.5 * g.t]
            occ.remove([(3, w) for w in beyond], recursive=True)
            vols = [w for w in vols if w not in beyond]
        kept += vols
        if g.tip_cut == "normal":  # the piece holding the apex (s, 0, -h) of the mid-surface
            tip |= {w for w in vols if gmsh.model.isInside(3, w, [g.s, 0.0, -g.h])}
    occ.synchronize()
    _remove_orphans(3, kept)  # the cutters' pieces outside the layers
    return kept, tip


def _build_solids(g: DomeGeometry, m: MeshOptions, half: bool) -> dict[int, list[int]]:
    """Build the meshed solids; return {cell tag: [volume tags]}."""
    occ = gmsh.model.occ
    cap = g.profile == "cap"
    layers = _layers(g, m.layers)
    plane_cut = cap and g.clamp == "plane"  # the continued layers cut by z = 0 (else: normals)
    tip_objects: set[int] = set()
    if cap and (g.clamp == "normal" or g.tip_cut == "normal"):
        layers, tip_objects = _cut_by_normal_sections(g, layers)
    vertical_tip = g.tip_cut == "vertical"
    objects = list(layers)
    if g.tip_extra_thickness > 0 and not cap:  # extra tip material on the upper (pillar) side
        z0 = -g.h + 0.5 * g.t
        objects.append(occ.addCylinder(g.s, 0.0, z0, 0.0, 0.0, g.tip_extra_thickness, g.a))
    big = 4.0 * (g.D + g.chamber_clearance + g.h + g.H)
    zlo = -g.h - g.t
    # the tip cylinder must reach above the tip region's upper face (cap: the steep flank's
    # tip edge); it meets the shell only along the tip edge (|s| + a <= R - 2 t)
    zhi = (g.tip_top_z_max - g.tip_extra_thickness if cap else g.tip_top_z) + 0.5 * g.t
    tools = [occ.addCylinder(g.s, 0.0, zlo, 0.0, 0.0, zhi - zlo, g.a)] if vertical_tip else []
    rp = 0.5 * g.pillar_diameter
    if cap and g.pillar == "soft" and rp < g.a - 1e-6 * g.D:  # splits the tip top at r_p
        tools.append(occ.addCylinder(g.s, 0.0, zlo, 0.0, 0.0, zhi - zlo, rp))
    above = len(tools)  # cap: the layers of the taller cap (up to z = t), cut by z = 0
    if plane_cut:
        tools.append(occ.addBox(-big, -big, 0.0, 2 * big, 2 * big, big))
    if half:
        tools.append(occ.addBox(-big, 0.0, -big, 2 * big, big, 2 * big))
    occ.synchronize()
    pieces, tool_sets = _fragment_keep(objects, tools)
    kept = set().union(*map(set, pieces))
    if plane_cut:
        kept -= tool_sets[above]
    drop = set().union(*tool_sets, *map(set, pieces)) - kept
    if half:
        for v in list(kept):
            if occ.getCenterOfMass(3, v)[1] < 0.0:
                kept.discard(v)
                drop.add(v)
    occ.remove([(3, v) for v in drop], recursive=True)
    occ.synchronize()
    if vertical_tip:  # (the pillar cylinder's pieces lie inside the tip cylinder)
        tip_set = tool_sets[0]
    else:  # the fragments of the tip pieces cut along the normals
        tip_set = set().union(
            *(set(p) for v, p in zip(objects, pieces, strict=True) if v in tip_objects)
        )
    groups: dict[int, list[int]] = {SHELL: [], TIP: []}
    for v in sorted(kept):
        groups[TIP if v in tip_set else SHELL].append(v)
    if cap:
        return _cap_tip_additions(g, groups)
    if g.pillar == "soft":
        z0 = g.tip_top_z
        pil = occ.addCylinder(g.s, 0.0, z0, 0.0, 0.0, g.H, 0.5 * g.pillar_diameter)
        if half:
            cutter = occ.addBox(-big, -big, -big, 2 * big, big, 3 * big)
            occ.cut([(3, pil)], [(3, cutter)])
        occ.synchronize()
        allv = groups[SHELL] + groups[TIP]
        _, omap = occ.fragment([(3, v) for v in allv], [(3, pil)])
        occ.synchronize()
        new = {SHELL: [], TIP: []}
        for v, mm in zip(allv, omap[: len(allv)], strict=True):
            new[SHELL if v in groups[SHELL] else TIP] += [t for d, t in mm if d == 3]
        new[PILLAR] = [t for d, t in omap[len(allv)] if d == 3]
        groups = new
    return groups


def _cap_tip_additions(g: DomeGeometry, groups: dict[int, list[int]]) -> dict[int, list[int]]:
    """Cap profile: the thicker tip and the soft pillar on the curved tip top, by extrusion.

    The extra tip material is the tip's upper face extruded by tip_extra_thickness along +z
    (vertical walls on the tip cylinder); the soft pillar is the part of the (new) upper face
    within the pillar radius (split off by the pillar cylinder in the main fragment) extruded
    by H: a vertical cylinder of length H everywhere, whose lower face is the curved tip top
    and whose free end is that face translated by H. Extrusions share their base faces, so
    no further boolean is needed (fragmenting offset-surface pieces is slow in OCC).
    """
    occ = gmsh.model.occ
    if g.tip_extra_thickness > 0:
        top = _tip_top_faces(g, groups[TIP], math.inf)
        out = occ.extrude([(2, f) for f in top], 0.0, 0.0, g.tip_extra_thickness)
        occ.synchronize()
        groups[TIP] = groups[TIP] + [t for d, t in out if d == 3]
    if g.pillar == "soft":
        top = _tip_top_faces(g, groups[TIP], 0.5 * g.pillar_diameter + 1e-6 * g.D)
        out = occ.extrude([(2, f) for f in top], 0.0, 0.0, g.H)
        occ.synchronize()
        groups[PILLAR] = [t for d, t in out if d == 3]
    return groups


# ---------------------------------------------------------------------------------------
def _outward_normal(dim: int, ent: int, cell: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample point and outward unit normal of boundary entity ``ent`` (dim 2 or 1) of ``cell``.

    The sample is the centroid of the entity's mesh element nearest to the mean of its nodes,
    projected onto the CAD entity; the normal's sign is fixed by an inside test.
    """
    tags, coords, _ = gmsh.model.mesh.getNodes(dim, ent, includeBoundary=True)
    where = {int(t): i for i, t in enumerate(tags)}
    X = np.asarray(coords).reshape(-1, 3)
    etypes, _, enodes = gmsh.model.mesh.getElements(dim, ent)
    if len(etypes) == 0:
        raise RuntimeError(f"entity ({dim}, {ent}) has no mesh elements")
    nn = gmsh.model.mesh.getElementProperties(etypes[0])[3]
    conn = np.asarray(enodes[0], dtype=np.int64).reshape(-1, nn)[:, : dim + 1]
    corners = X[np.vectorize(where.__getitem__)(conn)]
    cents = corners.mean(axis=1)
    k = int(np.argmin(np.linalg.norm(cents - X.mean(axis=0), axis=1)))
    x, _ = gmsh.model.getClosestPoint(dim, ent, list(cents[k]))
    x = np.asarray(x)
    # The normal from the (linear) mesh element, not from the CAD parametrisation: the latter
    # is degenerate (zero derivative) at the cap's apex, which made the orientation test random.
    if dim == 2:
        a, b, c = corners[k]
        n = np.cross(b - a, c - a)
    else:  # segment in the (x, y) plane: normal = tangent rotated by -90 degrees
        d = corners[k][1] - corners[k][0]
        n = np.array([d[1], -d[0], 0.0])
    n = n / np.linalg.norm(n)
    if gmsh.model.isInside(dim + 1, cell, list(x + eps * n)):
        n = -n
    return x, n


def _node_coords(dim: int, tag: int) -> np.ndarray:
    _, coords, _ = gmsh.model.mesh.getNodes(dim, tag, includeBoundary=True)
    return np.asarray(coords).reshape(-1, 3)


def _classify_boundary(
    g: DomeGeometry, groups: dict[int, list[int]], dim: int
) -> dict[int, list[int]]:
    """Facet groups of the boundary entities (dim 2 in 3D, dim 1 for the meridian).

    Uses the nodes of the (already generated) facet mesh, which lie exactly on the CAD.
    """
    tol = 1e-7 * g.D
    owner: dict[int, list[tuple[int, int]]] = {}
    for ctag, vols in groups.items():
        for v in vols:
            for _, f in gmsh.model.getBoundary([(dim + 1, v)], oriented=False):
                owner.setdefault(abs(f), []).append((ctag, v))
    facets: dict[int, list[int]] = {k: [] for k in FACET_TAGS.values()}
    ztop = g.tip_top_z
    cap = g.profile == "cap"
    zc = 2 if dim == 2 else 1  # meridian: y is z
    for f, owners in sorted(owner.items()):
        X = _node_coords(dim, f)
        ctags = {c for c, _ in owners}
        if len(owners) > 1:  # interior: only the tip/pillar interface is tagged
            if ctags == {TIP, PILLAR}:
                facets[TIP_TOP].append(f)
            continue
        ctag, cell = owners[0]
        if _on_clamp(g, X, dim):
            facets[CLAMP].append(f)
        elif dim == 2 and np.all(np.abs(X[:, 1]) < tol):
            facets[SYMMETRY].append(f)
        elif dim == 1 and np.all(np.abs(X[:, 0]) < tol):
            facets[AXIS].append(f)
        elif ctag == PILLAR:
            facets[PILLAR_SURFACE].append(f)
        elif not cap and ctag == TIP and np.all(np.abs(X[:, zc] - ztop) < tol):
            facets[TIP_TOP].append(f)
        else:
            _, n = _outward_normal(dim, f, cell, 0.05 * g.t)
            if cap and ctag == TIP and n[zc] > 1e-3:  # the curved upper face of the tip
                facets[TIP_TOP].append(f)
            else:
                facets[WETTED if n[zc] < -1e-3 else OUTER].append(f)
    return facets


def _size_fields(g: DomeGeometry, m: MeshOptions, dim: int) -> None:
    """Background size: refine_factor * size at the clamp and tip edges, size far away."""
    picked = []
    if dim == 3:
        for _, c in gmsh.model.getEntities(1):
            pts = np.asarray(gmsh.model.getValue(1, c, list(_curve_params(c)))).reshape(-1, 3)
            r = np.hypot(pts[:, 0] - g.s, pts[:, 1])
            if _on_clamp(g, pts, 2) or _on_tip_edge(g, r, pts[:, 2]):
                picked.append(c)
    else:
        for _, c in gmsh.model.getEntities(0):
            x = np.asarray(gmsh.model.getValue(0, c, []))
            if _on_clamp(g, x[None, :], 1) or _on_tip_edge(g, x[:1], x[1:2]):
                picked.append(c)
    f = gmsh.model.mesh.field
    dist = f.add("Distance")
    f.setNumbers(dist, "CurvesList" if dim == 3 else "PointsList", picked)
    if dim == 3:
        f.setNumber(dist, "Sampling", 200)
    thr = f.add("Threshold")
    f.setNumber(thr, "InField", dist)
    f.setNumber(thr, "SizeMin", m.refine_factor * m.size)
    f.setNumber(thr, "SizeMax", m.size)
    f.setNumber(thr, "DistMin", 0.5 * g.t)
    f.setNumber(thr, "DistMax", 0.5 * g.t + m.refine_distance)
    f.setAsBackgroundMesh(thr)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MeshSizeMax", m.size)


def _curve_params(c: int, n: int = 9) -> np.ndarray:
    lo, hi = gmsh.model.getParametrizationBounds(1, c)
    return np.linspace(lo[0], hi[0], n)


def _meridian_section(groups: dict[int, list[int]], g: DomeGeometry) -> dict[int, list[int]]:
    """Cut the (full) 3D solids by the half-plane y = 0, x >= 0; rotate into the (x, y) plane."""
    occ = gmsh.model.occ
    big = 2.0 * (g.D + g.h + g.H)
    out: dict[int, list[int]] = {k: [] for k in groups}
    for ctag, vols in groups.items():
        for v in vols:
            rect = occ.addRectangle(0.0, -big, 0.0, big, 2 * big)
            occ.rotate([(2, rect)], 0, 0, 0, 1, 0, 0, math.pi / 2)  # into the plane y = 0
            res, _ = occ.intersect([(3, v)], [(2, rect)], removeObject=True, removeTool=True)
            out[ctag] += [t for d, t in res if d == 2]
    occ.synchronize()
    allf = [(2, t) for vols in out.values() for t in vols]
    _, omap = occ.fragment(allf, [])
    occ.synchronize()
    new: dict[int, list[int]] = {k: [] for k in out}
    for (_, t), mm in zip(allf, omap, strict=True):
        ctag = next(k for k, v in out.items() if t in v)
        new[ctag] += [tt for d, tt in mm if d == 2]
    occ.rotate([(2, t) for v in new.values() for t in v], 0, 0, 0, 1, 0, 0, -math.pi / 2)
    occ.synchronize()
    return new


def _build_cad(geometry: DomeGeometry, mesh: MeshOptions, variant: str) -> tuple[dict, int]:
    """New gmsh model with the variant's solids (or meridian faces): ({cell tag: tags}, dim)."""
    gmsh.model.add(f"dome_{variant}")
    gmsh.option.setNumber("General.NumThreads", 1)
    gmsh.option.setNumber("Geometry.Tolerance", 1e-9 * geometry.D)
    gmsh.option.setNumber("Geometry.ToleranceBoolean", 1e-9 * geometry.D)
    groups = _build_solids(geometry, mesh, half=(variant == "half"))
    dim = 3
    if variant == "axisymmetric":
        groups = _meridian_section(groups, geometry)
        dim = 2
    _remove_orphans(dim, [v for vols in groups.values() for v in vols])
    return groups, dim


def measure_thickness(
    geometry: DomeGeometry, variant: str = "full", size: float | None = None
) -> dict:
    """Measure the built shell's thickness on the gmsh CAD (current gmsh session).

    Builds the variant's solids in a new gmsh model, meshes the surfaces only, and for every
    surface-mesh node on the wetted surface (torus: outside the tip disc; cap: the tip region
    included, unless the tip is thicker) computes the distance to the closest point of the
    outer surface (incl. the cap's tip top), and vice versa. For parallel (offset) surfaces this is
    the thickness measured normal to them. Nodes within t of the clamp plane are skipped: their
    normal projection falls beyond the trimmed face (above z = 0), where OCC's closest-point
    search stops at the face boundary.

    Returns:
        ``{"n": samples, "min": ..., "max": ..., "mean": ..., "t": geometry.t}``.
    """
    m = MeshOptions(size=size or 2.0 * geometry.t, layers=1, refine_factor=1.0)
    groups, dim = _build_cad(geometry, m, variant)
    if dim != 3:
        raise ValueError("measure_thickness needs a 3D variant")
    _size_fields(geometry, m, 3)
    gmsh.model.mesh.generate(2)
    facets = _classify_boundary(geometry, groups, 2)
    # cap (no thicker tip): the tip region is part of the same offset surfaces, measured too
    whole = geometry.profile == "cap" and geometry.tip_extra_thickness == 0
    upper = facets[OUTER] + (facets[TIP_TOP] if whole else [])
    dist = []
    for src, dst in ((facets[WETTED], upper), (upper, facets[WETTED])):
        for f in src:
            for x in _node_coords(2, f):
                r = math.hypot(x[0] - geometry.s, x[1])
                if (r <= geometry.a + 1e-6 and not whole) or x[2] > -geometry.t:
                    continue  # tip disc, and the band within t of the clamp plane (see above)
                if r < 1e-9 * geometry.D:
                    continue  # the cap's apex node: OCC projects it onto the pole wrongly
                best = math.inf
                for e in dst:
                    y, par = gmsh.model.getClosestPoint(2, e, list(x))
                    # only projections inside the trimmed face count (the underlying offset
                    # surface continues past the face's edges)
                    if gmsh.model.isInside(2, e, list(par), parametric=True):
                        best = min(best, float(np.linalg.norm(np.asarray(y) - x)))
                if math.isfinite(best):
                    dist.append(best)
    dist = np.asarray(dist)
    gmsh.model.remove()
    return {
        "n": int(dist.size),
        "min": float(dist.min()),
        "max": float(dist.max()),
        "mean": float(dist.mean()),
        "t": geometry.t,
    }


def build_dome_model(
    geometry: DomeGeometry,
    mesh: MeshOptions,
    variant: str = "full",
    msh_path: str | None = None,
    validate_first: bool = True,
) -> dict[str, Any]:
    """Build and mesh the actuator in the current gmsh model (gmsh must be initialised).

    Args:
        geometry: The dome parameters.
        mesh: Mesh options.
        variant: ``"full"``, ``"half"`` or ``"axisymmetric"``. The full variant with
            ``mesh.mirror`` is the half model's mesh plus its mirror image; with
            ``geometry.imperfection`` its nodes are then sheared.
        msh_path: If given, write the mesh there (gmsh .msh 4.1).
        validate_first: Run :func:`validate` (skip only if already done).

    Returns:
        Info dict: ``variant``, ``gdim``, ``cell_tags`` / ``facet_tags`` (name -> tag, only
        non-empty groups), ``geometry`` and ``mesh`` (resolved parameters), ``derived``
        (:meth:`DomeGeometry.derived`), ``quality`` (:func:`geometry.quality.quality_report`)
        and ``timing`` (s).
    """
    if validate_first:
        validate(geometry, mesh, variant)
    if variant == "full" and (mesh.mirror or geometry.imperfection):
        perfect = replace(geometry, imperfection=0.0)
        info = build_dome_model(
            perfect, mesh, "half" if mesh.mirror else "full", validate_first=False
        )
        finish_full_model(
            info,
            mesh.mirror,
            (lambda: _shear_nodes(geometry)) if geometry.imperfection else None,
        )
        info.update(geometry=geometry.to_dict(), derived=geometry.derived())
        if msh_path is not None:
            gmsh.write(str(msh_path))
        return info
    t0 = time.perf_counter()
    groups, dim = _build_cad(geometry, mesh, variant)
    t_cad = time.perf_counter()
    _size_fields(geometry, mesh, dim)
    gmsh.option.setNumber("Mesh.Algorithm", 6)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)
    gmsh.option.setNumber("Mesh.Optimize", 1)
    gmsh.option.setNumber("Mesh.OptimizeNetgen", 1 if (mesh.optimize and dim == 3) else 0)
    gmsh.model.mesh.generate(dim - 1)
    facets = _classify_boundary(geometry, groups, dim - 1)
    gmsh.model.mesh.generate(dim)
    if mesh.order == 2:
        gmsh.model.mesh.setOrder(2)
    t_mesh = time.perf_counter()
    q = quality_report(dim, raise_on_invalid=False)
    if mesh.order == 2 and q["n_inverted"] and mesh.optimize:
        gmsh.option.setNumber("Mesh.HighOrderOptimize", 2)
        gmsh.model.mesh.optimize("HighOrder")
        q = quality_report(dim, raise_on_invalid=False)
    for ctag, vols in groups.items():
        if vols:
            name = next(k for k, v in CELL_TAGS.items() if v == ctag)
            gmsh.model.addPhysicalGroup(dim, vols, ctag, name=name)
    for ftag, ents in facets.items():
        if ents:
            name = next(k for k, v in FACET_TAGS.items() if v == ftag)
            gmsh.model.addPhysicalGroup(dim - 1, ents, ftag, name=name)
    q = quality_report(dim, raise_on_invalid=True)
    if msh_path is not None:
        gmsh.write(str(msh_path))
    cell_names = {k: v for k, v in CELL_TAGS.items() if groups.get(v)}
    facet_names = {k: v for k, v in FACET_TAGS.items() if facets.get(v)}
    return {
        "variant": variant,
        "gdim": dim,
        "cell_tags": cell_names,
        "facet_tags": facet_names,
        "geometry": geometry.to_dict(),
        "mesh": mesh.to_dict(),
        "derived": geometry.derived(),
        "quality": q,
        "cad_volumes": {k: len(groups.get(v, [])) for k, v in CELL_TAGS.items() if groups.get(v)},
        "timing": {"cad": t_cad - t0, "mesh": t_mesh - t_cad, "total": time.perf_counter() - t0},
    }


# Node orders of the mirror image of a gmsh element (vertices 1 and 2 swapped, so that the
# image is positively oriented again; tet10 edge nodes 4-9 on edges 01 12 02 03 23 13).
_MIRRORED_NODE_ORDER = {
    4: [0, 2, 1, 3],  # tet4
    11: [0, 2, 1, 3, 6, 5, 4, 7, 9, 8],  # tet10
    2: [0, 2, 1],  # tri3
    9: [0, 2, 1, 5, 4, 3],  # tri6 (edge nodes 3-5 on edges 01 12 20)
    1: [0, 1],  # line2 (the facets of a mirrored surface mesh)
    8: [0, 1, 2],  # line3
}


def finish_full_model(info: dict, mirror: bool, deform: Callable[[], None] | None = None) -> None:
    """Turn the model in the gmsh session into the full variant; update its info in place.

    Args:
        info: The session model's info dict (``gdim``, ``tdim`` if not ``gdim``, groups,
            ``timing``); with ``mirror``, of the half model.
        mirror: Add the half model's mirror image (:func:`_mirror_half_model`): the groups
            lose "symmetry", the CAD volumes double.
        deform: Then move the nodes (the solid's imperfection shear), timed with the mirror.
    """
    t0 = time.perf_counter()
    dim = info.get("tdim", info["gdim"])
    if mirror:
        _mirror_half_model(dim)
        if "cad_volumes" in info:
            info["cad_volumes"] = {k: 2 * n for k, n in info["cad_volumes"].items()}
        info["facet_tags"].pop("symmetry", None)
    if deform is not None:
        deform()
    info.update(variant="full", mirrored=mirror, quality=quality_report(dim, raise_on_invalid=True))
    info["timing"]["mirror"] = time.perf_counter() - t0
    info["timing"]["total"] += info["timing"]["mirror"]


def _mirror_half_model(dim: int) -> None:
    """Replace the current meshed half model by itself plus its mirror image in y = 0.

    Every entity of a physical group (the ``symmetry`` facets excepted, which become interior)
    gets a discrete copy holding its elements and one holding their mirror images, in the same
    physical groups; the nodes on y = 0 are shared (their y is set to 0 exactly). The result is
    a new current model with discrete entities only, ready for ``model_to_mesh``.
    """
    half = gmsh.model.getCurrent()
    node_tags, coords, _ = gmsh.model.mesh.getNodes()
    node_tags = np.asarray(node_tags, dtype=np.int64)
    coords = np.asarray(coords).reshape(-1, 3).copy()
    extent = float(np.ptp(coords, axis=0).max())
    on_plane = np.abs(coords[:, 1]) <= 1e-9 * extent
    coords[on_plane, 1] = 0.0
    # New node tags 1..n (model_to_mesh wants them contiguous), the images n + 1, n + 2, ...
    n = node_tags.size
    images = ~on_plane
    renumber = np.zeros(int(node_tags.max()) + 1, dtype=np.int64)
    renumber[node_tags] = np.arange(1, n + 1)
    image = np.zeros_like(renumber)
    image[node_tags] = renumber[node_tags]
    image[node_tags[images]] = n + 1 + np.arange(int(images.sum()))
    # Entity -> (its physical groups, its element blocks); an entity may be in several groups.
    entities: dict[tuple[int, int], list[int]] = {}
    names: dict[tuple[int, int], str] = {}
    for d, ptag in gmsh.model.getPhysicalGroups():
        if d == dim - 1 and ptag == SYMMETRY:
            continue
        names[(d, ptag)] = gmsh.model.getPhysicalName(d, ptag)
        for ent in gmsh.model.getEntitiesForPhysicalGroup(d, ptag):
            entities.setdefault((d, int(ent)), []).append(ptag)
    blocks = {
        key: [
            (int(etype), np.asarray(nodes, np.int64))
            for etype, nodes in zip(*gmsh.model.mesh.getElements(*key)[::2], strict=True)
        ]
        for key in entities
    }
    gmsh.model.add(f"{half}_mirrored")
    members: dict[tuple[int, int], list[int]] = {key: [] for key in names}
    new_entities = []
    for (d, ent), ptags in entities.items():
        for mirrored in (False, True):
            tag = gmsh.model.addDiscreteEntity(d)
            new_entities.append((d, tag, ent, mirrored))
            for ptag in ptags:
                members[(d, ptag)].append(tag)
    holder = next(tag for d, tag, _, _ in new_entities if d == dim)
    gmsh.model.mesh.addNodes(
        dim,
        holder,
        np.concatenate([renumber[node_tags], image[node_tags[images]]]),
        np.concatenate([coords, coords[images] * [1.0, -1.0, 1.0]]).ravel(),
    )
    for d, tag, ent, mirrored in new_entities:
        for etype, nodes in blocks[(d, ent)]:
            if mirrored:
                order = _MIRRORED_NODE_ORDER[etype]
                nodes = image[nodes].reshape(-1, len(order))[:, order].ravel()
            else:
                nodes = renumber[nodes]
            gmsh.model.mesh.addElementsByType(tag, etype, [], nodes)
    for (d, ptag), tags in members.items():
        gmsh.model.addPhysicalGroup(d, tags, ptag, name=names[(d, ptag)])
    new = gmsh.model.getCurrent()
    gmsh.model.setCurrent(half)
    gmsh.model.remove()
    gmsh.model.setCurrent(new)


def _shear_nodes(geometry: DomeGeometry) -> None:
    """Move every node of the current model by the imperfection's shear (see DomeGeometry)."""
    tags, coords, _ = gmsh.model.mesh.getNodes()
    x = np.asarray(coords).reshape(-1, 3)
    y = geometry.sheared_y(x[:, 2], x[:, 1])
    for tag, xi, yi, zi in zip(tags, x[:, 0], y, x[:, 2], strict=True):
        gmsh.model.mesh.setNode(int(tag), [xi, yi, zi], [])


_MESH_CACHE: list[Path] = []


@contextmanager
def mesh_cache(folder: str | Path):
    """Within the block, :func:`build_actuator_mesh` reuses meshes from ``folder``.

    A mesh is keyed by a hash of its geometry, mesh options and variant; the first build writes
    ``<key>.msh`` and ``<key>.json`` (its info dict) atomically, later builds (other points of a
    sweep with the same geometry, e.g. a material or loading sweep) read them back instead of
    running the CAD and the mesher again.
    """
    _MESH_CACHE.append(Path(folder))
    try:
        yield
    finally:
        _MESH_CACHE.pop()


def _cached_build(geometry: DomeGeometry, mesh: MeshOptions, variant: str, msh_path):
    """The gmsh build of :func:`build_actuator_mesh`, through the active mesh cache if any."""
    if not _MESH_CACHE or msh_path is not None:
        return build_dome_model(geometry, mesh, variant, msh_path, validate_first=False)
    key = json.dumps([asdict(geometry), asdict(mesh), variant], sort_keys=True)
    stem = _MESH_CACHE[-1] / hashlib.sha1(key.encode()).hexdigest()[:16]
    msh, meta = stem.with_suffix(".msh"), stem.with_suffix(".json")
    if msh.exists() and meta.exists():
        t0 = time.perf_counter()
        gmsh.open(str(msh))
        info = json.loads(meta.read_text())
        info["timing"] = {**info["timing"], "cached": True, "read": time.perf_counter() - t0}
        return info
    info = build_dome_model(geometry, mesh, variant, None, validate_first=False)
    stem.parent.mkdir(parents=True, exist_ok=True)
    tmp = stem.with_name(f"{stem.name}.{os.getpid()}.tmp.msh")
    gmsh.write(str(tmp))
    tmp.replace(msh)
    tmp_meta = stem.with_name(f"{stem.name}.{os.getpid()}.tmp.json")
    tmp_meta.write_text(json.dumps(info, default=_json_scalar))
    tmp_meta.replace(meta)
    return info


def _json_scalar(obj):
    return obj.item() if isinstance(obj, np.generic) else str(obj)


def build_actuator_mesh(
    comm,
    geometry: DomeGeometry,
    mesh: MeshOptions,
    variant: str = "full",
    rank: int = 0,
    msh_path: str | None = None,
):
    """Build the actuator with gmsh on ``rank`` and return ``(mesh_data, info)`` on all ranks.

    Validation runs on every rank first (so a SettingsError is raised everywhere, before any
    gmsh call). ``mesh_data`` is a ``dolfinx.io.gmsh.MeshData`` (``.mesh``, ``.cell_tags``,
    ``.facet_tags``); ``info`` as :func:`build_dome_model`. The meridian variant has
    ``gdim = 2`` with x = r, y = z.
    """
    from workbench.mesh_io import dolfinx_mesh_from_gmsh

    validate(geometry, mesh, variant)
    gdim = 2 if variant == "axisymmetric" else 3
    return dolfinx_mesh_from_gmsh(
        comm,
        lambda: _cached_build(geometry, mesh, variant, msh_path),
        rank=rank,
        gdim=gdim,
    )

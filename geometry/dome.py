r"""Parametric eccentric snapping dome in gmsh (OpenCASCADE): construction, groups, meshing.

Construction (all exact, no fitting)::

            z = 0  clamp plane                        +z (pillar axis, atmosphere above)
    -x  ======+=========================================+======  +x
     shallow   \\  mid-surface X(u, v)                 ||   steep flank
     flank      \\                                    //
                 \\_                                _//
      chamber      \\__________[ tip disc ]________//          z = -h (tip mid-plane)
      (air)                  |<---- d ---->|                   tip centre at (s, 0, -h)
                             :      :                          z = -chamber_depth (floor)
    _________________________:______:__________________________
    |<-------------------- 2 (D/2 + clearance) ---------------->| rigid chamber (not meshed)

1. Mid-surface: two rational Bezier patches (degree 2 x 3; the y >= 0 half and its mirror
   image), see :mod:`geometry.shape`. Every horizontal section is a circle; the tip edge
   circle (radius d/2, centre (s, 0, -h)) and the base circle (radius D/2, centre 0, z = 0)
   are exact, and the shell is tangent to the flat tip disc along the tip edge.
2. The mid-surface, the tip disc and a cap in z = 0 close a solid; OCC ``addThickSolid``
   (exact offset surfaces, BRepOffset) with the cap removed gives the material between the
   mid-surface and its offset at distance o, for o = +-t/2 and the interior layer levels
   o_k = t (k/n - 1/2). The offset faces are trimmed by the clamp plane z = 0, so the clamp
   ring face is the shell's section by z = 0. Layers are differences/unions of these thick
   solids, so n layers need no element-size trick and 1 layer has no internal face.
3. A cylinder r = d/2 around the tip axis splits every layer into the tip disc (own volume
   group) and the flank; because the shell is tangent to the disc, the offsets of the tip
   edge are vertical and this cut is the exact thickness cross-section. A thicker tip adds a
   cylinder on the disc's upper face.
4. Variants: ``full``; ``half`` = the same solids cut by y = 0 (y >= 0 kept; the eccentricity
   lies in the mirror plane); ``axisymmetric`` (s = 0 only) = the section of the 3D solids by
   the half-plane y = 0, x >= 0, rotated into the (x, y) plane: x = r, y = z.
5. Mesh: tetrahedra (triangles for the meridian) of size ``mesh.size``, refined to
   ``refine_factor * size`` at the clamp edges and the tip edge, growing back over
   ``refine_distance``; ``setOrder(2)`` for curved 10-node tetrahedra (6-node triangles).

Physical groups (names and tags are module constants; facets are surfaces in 3D and curves in
the meridian): cells ``shell`` (flank), ``tip`` (tip disc), ``pillar`` (soft pillar only);
facets ``clamp`` (section by z = 0), ``wetted`` (lower, convex face incl. the tip disc's
lower face: the cavity surface), ``outer`` (upper, concave face, to the atmosphere),
``tip_top`` (tip disc upper face, where the pillar is glued), ``symmetry`` (y = 0, half
variant), ``axis`` (r = 0, meridian), ``pillar_surface`` (soft pillar's free surface).
"""

from __future__ import annotations

import math
import time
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
        degreeU=2,
        degreeV=3,
        weights=ws,
        knotsU=[0.0, 1.0],
        knotsV=[0.0, 1.0],
        multiplicitiesU=[3, 3],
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
    """Closed solid bounded by the mid-surface, the tip disc and the cap z = 0: (vol, cap)."""
    occ = gmsh.model.occ
    P, w = g.mid_surface.control_net()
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
        elif bb[2] > -tol:
            base_edges.append(c)
    if len(tip_edges) != 2 or len(base_edges) != 2:
        raise RuntimeError(f"mid-surface edges: tip {tip_edges}, base {base_edges}")
    tip = occ.addPlaneSurface([occ.addCurveLoop(tip_edges)])
    cap = occ.addPlaneSurface([occ.addCurveLoop(base_edges)])
    vol = occ.addVolume([occ.addSurfaceLoop(faces + [tip, cap])])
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


def _build_solids(g: DomeGeometry, m: MeshOptions, half: bool) -> dict[int, list[int]]:
    """Build the meshed solids; return {cell tag: [volume tags]}."""
    occ = gmsh.model.occ
    layers = _layers(g, m.layers)
    objects = list(layers)
    if g.tip_extra_thickness > 0:  # extra tip material on the upper (pillar) side
        z0 = -g.h + 0.5 * g.t
        objects.append(occ.addCylinder(g.s, 0.0, z0, 0.0, 0.0, g.tip_extra_thickness, g.a))
    big = 4.0 * (g.D + g.chamber_clearance + g.h + g.H)
    zlo = -g.h - g.t
    tip_tool = occ.addCylinder(g.s, 0.0, zlo, 0.0, 0.0, g.tip_top_z + 0.5 * g.t - zlo, g.a)
    tools = [tip_tool]
    if half:
        tools.append(occ.addBox(-big, 0.0, -big, 2 * big, big, 2 * big))
    occ.synchronize()
    pieces, tool_sets = _fragment_keep(objects, tools)
    kept = set().union(*map(set, pieces))
    drop = set().union(*tool_sets) - kept
    if half:
        for v in list(kept):
            if occ.getCenterOfMass(3, v)[1] < 0.0:
                kept.discard(v)
                drop.add(v)
    occ.remove([(3, v) for v in drop], recursive=True)
    occ.synchronize()
    tip_set = tool_sets[0]
    groups: dict[int, list[int]] = {SHELL: [], TIP: []}
    for v in sorted(kept):
        groups[TIP if v in tip_set else SHELL].append(v)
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
    cents = X[np.vectorize(where.__getitem__)(conn)].mean(axis=1)
    c = cents[int(np.argmin(np.linalg.norm(cents - X.mean(axis=0), axis=1)))]
    x, par = gmsh.model.getClosestPoint(dim, ent, list(c))
    x = np.asarray(x)
    if dim == 2:
        n = np.asarray(gmsh.model.getNormal(ent, list(par)))
    else:  # curve in the (x, y) plane: normal = tangent rotated by -90 degrees
        d = np.asarray(gmsh.model.getDerivative(1, ent, list(par)))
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
    zc = 2 if dim == 2 else 1  # meridian: y is z
    for f, owners in sorted(owner.items()):
        X = _node_coords(dim, f)
        ctags = {c for c, _ in owners}
        if len(owners) > 1:  # interior: only the tip/pillar interface is tagged
            if ctags == {TIP, PILLAR}:
                facets[TIP_TOP].append(f)
            continue
        ctag, cell = owners[0]
        if np.all(np.abs(X[:, zc]) < tol):
            facets[CLAMP].append(f)
        elif dim == 2 and np.all(np.abs(X[:, 1]) < tol):
            facets[SYMMETRY].append(f)
        elif dim == 1 and np.all(np.abs(X[:, 0]) < tol):
            facets[AXIS].append(f)
        elif ctag == PILLAR:
            facets[PILLAR_SURFACE].append(f)
        elif ctag == TIP and np.all(np.abs(X[:, zc] - ztop) < tol):
            facets[TIP_TOP].append(f)
        else:
            _, n = _outward_normal(dim, f, cell, 0.05 * g.t)
            facets[WETTED if n[zc] < -1e-3 else OUTER].append(f)
    return facets


def _size_fields(g: DomeGeometry, m: MeshOptions, dim: int) -> None:
    """Background size: refine_factor * size at the clamp and tip edges, size far away."""
    tol = 1e-7 * g.D
    picked = []
    if dim == 3:
        for _, c in gmsh.model.getEntities(1):
            pts = np.asarray(gmsh.model.getValue(1, c, list(_curve_params(c)))).reshape(-1, 3)
            r = np.hypot(pts[:, 0] - g.s, pts[:, 1])
            if np.all(np.abs(pts[:, 2]) < tol) or np.all(np.abs(r - g.a) < 1e-6 * g.D):
                picked.append(c)
    else:
        for _, c in gmsh.model.getEntities(0):
            x = np.asarray(gmsh.model.getValue(0, c, []))
            if abs(x[1]) < tol or abs(x[0] - g.a) < 1e-6 * g.D:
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
    surface-mesh node on the wetted flank (outside the tip disc) computes the distance to the
    closest point of the outer surface, and vice versa. For parallel (offset) surfaces this is
    the thickness measured normal to them. Nodes within t of the clamp plane are skipped: their
    normal projection falls beyond the trimmed face (above z = 0), where OCC's closest-point
    search stops at the face boundary.

    Returns:
        ``{"n": samples, "min": ..., "max": ..., "mean": ..., "t": geometry.t}``.
    """
    m = MeshOptions(size=size or 2.0 * geometry.t, order=1, layers=2, refine_factor=1.0)
    groups, dim = _build_cad(geometry, m, variant)
    if dim != 3:
        raise ValueError("measure_thickness needs a 3D variant")
    _size_fields(geometry, m, 3)
    gmsh.model.mesh.generate(2)
    facets = _classify_boundary(geometry, groups, 2)
    dist = []
    for src, dst in ((WETTED, OUTER), (OUTER, WETTED)):
        for f in facets[src]:
            for x in _node_coords(2, f):
                if math.hypot(x[0] - geometry.s, x[1]) <= geometry.a + 1e-6 or x[2] > -geometry.t:
                    continue  # tip disc, and the band within t of the clamp plane (see above)
                best = math.inf
                for e in facets[dst]:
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
        variant: ``"full"``, ``"half"`` or ``"axisymmetric"``.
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
        lambda: build_dome_model(geometry, mesh, variant, msh_path, validate_first=False),
        rank=rank,
        gdim=gdim,
    )

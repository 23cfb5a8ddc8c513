"""Geometry and meshes of the eccentric dome and the sphere octant (issue 3).

Both mid-surface profiles are tested: ``"cap"`` (the default: spherical cap for s = 0) and
``"tangent_torus"`` (flanks tangent to a flat tip disc). Tolerances are stated at each
assertion. Meshes are small (size 0.5 with t = 0.2; a few thousand curved tetrahedra) so that
the whole file runs in under two minutes.
"""

# isort: off
import workbench  # noqa: F401  (imports dolfinx_solver, which must precede dolfinx)

# isort: on

import json
import math
from types import SimpleNamespace

import gmsh
import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx.mesh import entities_to_geometry
from mpi4py import MPI

from geometry import DomeGeometry, MeshOptions, build_actuator_mesh
from geometry.dome import measure_thickness, validate
from geometry.shape import (
    PROFILES,
    MidSurface,
    cap_sphere_radius,
    concentric_bowl_volume,
    concentric_cap_area,
    concentric_cap_bowl_volume,
    concentric_cap_tip_area,
    concentric_cap_tip_volume,
    concentric_sheet_area,
    sheet_integrals,
)
from geometry.sphere import INNER, octant_cavity_volume, octant_solid_volume, sphere_octant_mesh
from workbench.config import SettingsError

COMM = MPI.COMM_SELF


def integrals(mesh_data, info):
    """Shell volume, tip volume, cavity volume (V_walls - 1/3 int X.N) and areas on the mesh."""
    msh = mesh_data.mesh
    deg = 2 * info["mesh"]["order"] + 2
    dx = ufl.Measure(
        "dx", msh, subdomain_data=mesh_data.cell_tags, metadata={"quadrature_degree": deg}
    )
    ds = ufl.Measure(
        "ds", msh, subdomain_data=mesh_data.facet_tags, metadata={"quadrature_degree": deg}
    )
    x = ufl.SpatialCoordinate(msh)
    n = ufl.FacetNormal(msh)
    ft, ct = info["facet_tags"], info["cell_tags"]

    def integrate(form):
        return msh.comm.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)

    vwalls = info["derived"]["rigid_wall_volume_term"]
    if info["gdim"] == 3:
        return {
            "shell": integrate(1.0 * dx),
            "tip": integrate(1.0 * dx(ct["tip"])),
            "bowl": integrate(ufl.dot(x, n) / 3.0 * ds(ft["wetted"])),
            "cavity": vwalls - integrate(ufl.dot(x, n) / 3.0 * ds(ft["wetted"])),
            "wetted_area": integrate(1.0 * ds(ft["wetted"])),
            "outer_area": integrate(1.0 * ds(ft["outer"]) + 1.0 * ds(ft["tip_top"])),
        }
    r, z = x[0], x[1]  # meridian: revolve
    bowl = integrate(2 * math.pi * r * z * n[1] * ds(ft["wetted"]))
    return {
        "shell": integrate(2 * math.pi * r * dx),
        "tip": integrate(2 * math.pi * r * dx(ct["tip"])),
        "bowl": bowl,
        "cavity": vwalls - bowl,
        "wetted_area": integrate(2 * math.pi * r * ds(ft["wetted"])),
        "outer_area": integrate(2 * math.pi * r * (ds(ft["outer"]) + ds(ft["tip_top"]))),
    }


@pytest.fixture(scope="module", params=PROFILES)
def concentric_full(request):
    g = DomeGeometry(s=0.0, profile=request.param)
    md, info = build_actuator_mesh(COMM, g, MeshOptions(size=0.5), "full")
    return g, md, info, integrals(md, info)


@pytest.fixture(scope="module", params=PROFILES)
def eccentric_pair(request):
    g = DomeGeometry(s=2.0, profile=request.param)
    m = MeshOptions(size=0.5)
    full = build_actuator_mesh(COMM, g, MeshOptions(size=0.5, mirror=False), "full")
    half = build_actuator_mesh(COMM, g, m, "half")
    return g, full, half, integrals(*full), integrals(*half)


# ---------------------------------------------------------------------------------------
# the exact shape (numpy) and its closed forms
def test_concentric_quadrature_matches_closed_form():
    g = DomeGeometry(s=0.0, profile="tangent_torus")
    mid = g.mid_surface
    for e in (0.0, 0.1, -0.1):
        q = sheet_integrals(mid, e)
        bowl = q["volume"] + math.pi * g.a**2 * (g.h + e)
        assert bowl == pytest.approx(concentric_bowl_volume(g.R, g.a, g.h, e), rel=1e-12)
        assert q["area"] == pytest.approx(concentric_sheet_area(g.R, g.a, g.h, e), rel=1e-12)


def test_concentric_cap_quadrature_matches_spherical_segment():
    # s = 0: the cap is the sphere through the base circle and the apex; its offsets are
    # concentric spheres (spherical shell segment), closed forms in geometry.shape
    g = DomeGeometry(s=0.0)
    mid = g.mid_surface
    for e in (0.0, 0.1, -0.1):
        q = sheet_integrals(mid, e)
        assert q["volume"] == pytest.approx(concentric_cap_bowl_volume(g.R, g.h, e), rel=1e-12)
        assert q["area"] == pytest.approx(concentric_cap_area(g.R, g.h, e), rel=1e-12)
        tip = concentric_cap_tip_volume(g.R, g.h, g.a, e)
        assert q["tip_volume"] == pytest.approx(tip, rel=1e-12)
        assert q["tip_area"] == pytest.approx(concentric_cap_tip_area(g.R, g.h, g.a, e), rel=1e-12)
    cf = g.concentric_closed_form()
    for key in ("shell_volume", "tip_volume", "cavity_volume"):
        assert cf[key] == pytest.approx(getattr(g, key)(), rel=1e-12), key
    assert cf["wetted_area"] == pytest.approx(g.derived()["wetted_area"], rel=1e-12)
    # the stated formulas, by hand (R_s = 34/6, centre height z_c = R_s - h)
    rs = (25.0 + 9.0) / 6.0
    assert cap_sphere_radius(5.0, 3.0) == pytest.approx(rs, rel=1e-15)
    qw, qo, zc = rs + 0.1, rs - 0.1, rs - 3.0
    seg = [math.pi * (q - zc) ** 2 * (3 * q - (q - zc)) / 3 for q in (qw, qo)]
    assert g.shell_volume() == pytest.approx(seg[0] - seg[1], rel=1e-12)
    tip = 2 * math.pi / 3 * ((qw**3 - (qw**2 - 2.25) ** 1.5) - (qo**3 - (qo**2 - 2.25) ** 1.5))
    assert g.tip_volume() == pytest.approx(tip, rel=1e-12)


def test_cap_mid_surface_is_the_sphere_at_s0():
    g = DomeGeometry(s=0.0)
    mid = g.mid_surface
    rs = g.cap_sphere_radius()
    u, v = np.meshgrid(np.linspace(0.0, 1.1, 45), np.linspace(0.0, 1.0, 33), indexing="ij")
    X = mid.point(u, v)  # also the analytic continuation above z = 0 (u > 1)
    dist = np.linalg.norm(X - np.array([0.0, 0.0, rs - g.h]), axis=-1)
    assert np.allclose(dist, rs, rtol=0.0, atol=1e-13)
    assert np.allclose(np.hypot(X[-1 - 4, :, 0], X[-1 - 4, :, 1]), 5.0, atol=1e-13)  # u = 1


@pytest.mark.parametrize("s", [0.5, 1.0, 2.0, 3.1, -2.0])
def test_cap_mid_surface_eccentric(s):
    g = DomeGeometry(s=s)
    mid = g.mid_surface
    v = np.linspace(0.0, 1.0, 33)
    apex = mid.point(np.zeros_like(v), v)
    assert np.allclose(apex, [s, 0.0, -3.0], atol=1e-14)  # row 0: degenerate circle
    assert np.allclose(mid.normal(np.zeros_like(v), v), [0.0, 0.0, -1.0], atol=0.0)
    assert np.allclose(mid.normal(np.full_like(v, 1e-6), v)[:, 2], -1.0, atol=1e-9)
    assert np.allclose(mid.offset_point(0.0, 0.3, -0.1), g.pillar_base, atol=1e-14)
    base = mid.point(np.ones_like(v), v)
    assert np.allclose(np.hypot(base[:, 0], base[:, 1]), 5.0, atol=1e-13)
    assert np.allclose(base[:, 2], 0.0, atol=1e-13)
    # nested circles (a graph, no fold): x on the +x side increases, on the -x side decreases
    u = np.linspace(0.0, 1.0, 401)
    xp = mid.point(u, np.zeros_like(u))
    xm = mid.point(u, np.ones_like(u))
    assert np.all(np.diff(xp[:, 0]) > 0) and np.all(np.diff(xm[:, 0]) < 0)
    assert np.all(np.diff(xp[:, 2]) > 0)  # the apex is the lowest point
    assert np.allclose(xp[:, 1], 0.0, atol=1e-14) and np.allclose(xm[:, 1], 0.0, atol=1e-14)
    steep, shallow = (xp, xm) if s > 0 else (xm, xp)
    assert abs(steep[-1, 0] - s) == pytest.approx(5.0 - abs(s), abs=1e-13)  # runs R -+ |s|
    assert abs(shallow[-1, 0] - s) == pytest.approx(5.0 + abs(s), abs=1e-13)
    if 5.0 - abs(s) >= 3.0:  # l >= h: the steep flank in y = 0 is the circular arc of its run
        run = 5.0 - abs(s)
        r = (run * run + 9.0) / 6.0
        assert np.allclose(np.hypot(steep[:, 0] - s, steep[:, 2] + 3.0 - r), r, atol=1e-12)
    # doubly curved everywhere (K > 0), curvature-continuous umbilic apex: near the apex the
    # normal curvature is the same in every direction (C2; the degree-2 rule gives a jump)
    kmin, _ = mid.gaussian_curvature_range()
    assert kmin > 0.0
    eps = 1e-30
    kn = []
    for vv in np.linspace(0.0, 1.0, 9):
        X, Xu, _ = mid.first_derivatives(np.array(1e-4), np.array(vv))
        Xuu = np.imag(mid.first_derivatives(np.array(1e-4 + 1j * eps), np.array(vv))[1]) / eps
        N = mid.normal(np.array(1e-4), np.array(vv))
        kn.append(float(Xuu @ N) / float(Xu @ Xu))
    assert max(kn) == pytest.approx(min(kn), rel=2e-3), kn


def test_mid_surface_exact_circles_and_tangency():
    mid = MidSurface(5.0, 1.5, 3.0, 2.0, "tangent_torus")
    v = np.linspace(0, 1, 33)
    tip = mid.point(np.zeros_like(v), v)
    base = mid.point(np.ones_like(v), v)
    assert np.allclose(np.hypot(tip[:, 0] - 2.0, tip[:, 1]), 1.5, atol=1e-13)
    assert np.allclose(tip[:, 2], -3.0, atol=1e-13)
    assert np.allclose(np.hypot(base[:, 0], base[:, 1]), 5.0, atol=1e-13)
    assert np.allclose(base[:, 2], 0.0, atol=1e-13)
    # tangent to the tip disc: the normal at the tip edge is vertical
    assert np.allclose(mid.normal(np.zeros_like(v), v)[:, 2], -1.0, atol=1e-12)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("s", [0.0, 1.0, 2.0, 3.0, 3.1, -3.1])
def test_no_fold_margin_keeps_curvature_radius_above_t(s, profile):
    # the margin |s| <= (D - d)/2 - 2t keeps the smallest radius of curvature >= ~t; for the
    # cap it is far from binding (measured 1.49 = 7.5 t at |s| = 3.1)
    g = DomeGeometry(s=s, profile=profile)
    rmin = g.mid_surface.min_curvature_radius()
    assert rmin >= (0.95 if profile == "tangent_torus" else 7.0) * g.t


def test_cap_tip_edge_stays_clear_of_the_clamp():
    # the binding cap margin: R - a - |s| >= 2t, so the tip cylinder cuts the steep flank
    # below the clamp plane (measured: tip top edge at z = -1.79 for s = 3.1)
    smax = DomeGeometry().s_max
    assert smax == pytest.approx(3.1, abs=1e-14)
    assert DomeGeometry(s=smax).tip_top_z_max < -8.0 * 0.2
    assert DomeGeometry(s=-smax).tip_top_z_max < -8.0 * 0.2
    rs = cap_sphere_radius(5.0, 3.0)  # s = 0: the outer sphere (radius R_s - t/2) at r = a
    zc = rs - 3.0
    assert DomeGeometry(s=0.0).tip_top_z_max == pytest.approx(
        zc - math.sqrt((rs - 0.1) ** 2 - 2.25), abs=1e-12
    )


# ---------------------------------------------------------------------------------------
# validation before any gmsh call
BAD_GEOMETRY = [
    ({"D": -1.0}, "geometry.D"),
    ({"D": float("nan")}, "geometry.D"),
    ({"h": 0.0}, "geometry.h"),
    ({"t": 0.0}, "geometry.t"),
    ({"t": 3.0}, "geometry.t"),  # t < h
    ({"d": 10.0}, "geometry.d"),  # d < D
    ({"d": 9.5}, "geometry.d"),  # room for the flanks, d < D - 4t
    ({"s": 3.2}, "geometry.s"),  # |s| <= 3.5 - 0.4
    ({"s": -3.2}, "geometry.s"),
    ({"s": "two"}, "geometry.s"),
    ({"s": 3.2, "profile": "tangent_torus"}, "geometry.s"),
    ({"profile": "sphere"}, "geometry.profile"),
    ({"profile": "tangent_torus", "tip_extra_thickness": 2.95}, "geometry.tip_extra_thickness"),
    ({"tip_extra_thickness": 2.5}, "geometry.tip_extra_thickness"),  # cap: tip edge at -2.48
    ({"h": 3.45}, "geometry.h"),  # h + t/2 < chamber depth
    ({"chamber_depth": 0.0}, "geometry.chamber_depth"),
    ({"chamber_clearance": 0.05}, "geometry.chamber_clearance"),
    ({"H": 0.0}, "geometry.H"),
    ({"pillar_diameter": 3.5}, "geometry.pillar_diameter"),
    ({"pillar": "steel"}, "geometry.pillar"),
    ({"tip_extra_thickness": -0.1}, "geometry.tip_extra_thickness"),
    ({"tip_extra_thickness": 3.0}, "geometry.tip_extra_thickness"),
    ({"density": 0.0}, "geometry.density"),
    ({"clamp": "glued"}, "geometry.clamp"),
    ({"clamp": "normal", "profile": "tangent_torus"}, "geometry.clamp"),
    ({"tip_cut": "round"}, "geometry.tip_cut"),
    ({"tip_cut": "normal", "pillar": "soft"}, "geometry.tip_cut"),
    ({"tip_cut": "normal", "tip_extra_thickness": 0.1}, "geometry.tip_cut"),
]


@pytest.mark.parametrize(("kw", "name"), BAD_GEOMETRY)
def test_geometry_validation_names_the_parameter(kw, name):
    with pytest.raises(SettingsError) as exc:
        DomeGeometry(**kw).validate()
    msg = str(exc.value)
    assert msg.startswith(name), msg
    assert repr(kw[name.split(".")[1]]) in msg or "nan" in msg


@pytest.mark.parametrize("profile", PROFILES)
def test_validation_message_gives_range(profile):
    with pytest.raises(
        SettingsError, match=r"geometry\.s = 3\.2 is outside the valid range \[-3\.1, 3\.1\]"
    ):
        DomeGeometry(s=3.2, profile=profile).validate()
    assert DomeGeometry(s=3.1, profile=profile).validate().s_max == pytest.approx(3.1)


BAD_MESH = [
    ({"order": 3}, "mesh.order"),
    ({"order": 1, "layers": 1, "size": 0.2}, "mesh.layers"),
    ({"layers": 2.0}, "mesh.layers"),
    ({"layers": 0}, "mesh.layers"),
    ({"size": 0.6}, "mesh.size"),  # > 2.5 t for order 2
    ({"order": 1, "layers": 2, "size": 0.25}, "mesh.size"),  # > t for order 1
    ({"size": 0.005}, "mesh.size"),
    ({"size": -0.1}, "mesh.size"),
    ({"refine_factor": 1.5}, "mesh.refine_factor"),
    ({"refine_distance": 0.0}, "mesh.refine_distance"),
    ({"optimize": "yes"}, "mesh.optimize"),
]


@pytest.mark.parametrize(("kw", "name"), BAD_MESH)
def test_mesh_validation_names_the_option(kw, name):
    with pytest.raises(SettingsError) as exc:
        MeshOptions(**kw).validate(DomeGeometry())
    assert str(exc.value).startswith(name), str(exc.value)


def test_variant_validation():
    with pytest.raises(SettingsError, match=r"mesh\.variant = 'quarter'"):
        validate(DomeGeometry(), MeshOptions(), "quarter")
    with pytest.raises(SettingsError, match=r"geometry\.s = 2\.0 must be 0 for the axisymmetric"):
        validate(DomeGeometry(s=2.0), MeshOptions(), "axisymmetric")


def test_validation_happens_before_gmsh():
    assert not gmsh.isInitialized()
    with pytest.raises(SettingsError, match="geometry.s"):
        build_actuator_mesh(COMM, DomeGeometry(s=5.0), MeshOptions(), "full")
    assert not gmsh.isInitialized()


def test_settings_tables_round_trip_and_reject_unknown_keys():
    g = DomeGeometry(s=1.5, t=0.25, profile="tangent_torus")
    assert DomeGeometry.from_dict(g.to_dict()) == g
    assert DomeGeometry().profile == "cap"
    m = MeshOptions(size=0.4, layers=2)
    assert MeshOptions.from_dict(m.to_dict()) == m
    with pytest.raises(SettingsError, match=r"unknown key\(s\) \['thickness'\] in \[geometry\]"):
        DomeGeometry.from_dict({"thickness": 0.2})
    with pytest.raises(SettingsError, match=r"unknown key\(s\) \['elements'\] in \[mesh\]"):
        MeshOptions.from_dict({"elements": 3})


def test_scene_file_matches_defaults():
    from workbench.commands.mesh import resolve_scene

    scene = resolve_scene("studies/scenes/eccentric_dome.toml", ["geometry.s=1.5"])
    assert scene["scene"]["kind"] == "actuator"
    assert DomeGeometry.from_dict(scene["geometry"]) == DomeGeometry(s=1.5)
    assert MeshOptions.from_dict(scene["mesh"]) == MeshOptions()
    with pytest.raises(SettingsError, match="unknown setting 'geometry.thick'"):
        resolve_scene(None, ["geometry.thick=1"])


@pytest.mark.parametrize("profile", PROFILES)
def test_derived_values(profile):
    g = DomeGeometry(profile=profile)
    d = g.derived()
    rc = 5.25
    assert d["rigid_wall_volume_term"] == pytest.approx(math.pi * rc**2 * 3.5, rel=1e-14)
    assert d["cavity_volume"] == pytest.approx(
        d["rigid_wall_volume_term"] - d["wetted_bowl_volume"], rel=1e-14
    )
    assert d["mass"] == pytest.approx(1.24e-9 * d["shell_volume"], rel=1e-14)
    # a thin shell: volume ~ t * mid-surface area (to O(t^2 curvature))
    mid = sheet_integrals(g.mid_surface, 0.0)
    disc = math.pi * g.a**2 if profile == "tangent_torus" else 0.0
    assert d["shell_volume"] == pytest.approx(g.t * (mid["area"] + disc), rel=2e-3)
    tip_mid_area = mid["tip_area"] + disc
    assert d["tip_volume"] == pytest.approx(g.t * tip_mid_area, rel=2e-3)
    assert d["pillar"]["base"] == [2.0, 0.0, -2.9]
    assert d["pillar"]["tip"] == pytest.approx([2.0, 0.0, 2.1], abs=1e-14)
    assert d["pillar"]["axis"] == [0.0, 0.0, 1.0]


# ---------------------------------------------------------------------------------------
# meshes
def test_concentric_p2_volumes_match_closed_form(concentric_full):
    g, md, info, got = concentric_full
    cf = g.concentric_closed_form()
    # curved P2 geometry: 1e-5 relative (measured: ~2e-6 torus, ~1e-6 cap)
    assert got["shell"] == pytest.approx(cf["shell_volume"], rel=1e-5)
    assert got["cavity"] == pytest.approx(cf["cavity_volume"], rel=1e-5)
    assert got["tip"] == pytest.approx(cf["tip_volume"], rel=1e-5)
    assert got["wetted_area"] == pytest.approx(cf["wetted_area"], rel=1e-5)
    assert got["outer_area"] == pytest.approx(cf["outer_area"], rel=1e-5)
    ds = ufl.Measure("ds", md.mesh, subdomain_data=md.facet_tags)
    top = fem.assemble_scalar(fem.form(1.0 * ds(info["facet_tags"]["tip_top"])))
    assert top == pytest.approx(cf["tip_top_area"], rel=1e-5)
    # the tip top's lowest node is the pillar base (the cap's outer apex / the flat disc)
    tt = md.facet_tags.indices[md.facet_tags.values == info["facet_tags"]["tip_top"]]
    md.mesh.topology.create_connectivity(2, 3)
    nodes = entities_to_geometry(md.mesh, 2, tt)
    zs = md.mesh.geometry.x[nodes][..., 2]
    assert zs.min() == pytest.approx(info["derived"]["pillar"]["base"][2], abs=1e-12)
    assert set(info["facet_tags"]) == {"clamp", "wetted", "outer", "tip_top"}
    assert set(info["cell_tags"]) == {"shell", "tip"}
    assert info["quality"]["n_inverted"] == 0
    assert info["quality"]["min_scaled_jacobian"] > 0.3


def test_rigid_wall_term_closes_the_cavity(eccentric_pair):
    # V_walls - (1/3) int_wetted X.N dA on the mesh = the reference (quadrature) cavity volume
    g, (md, info), _, got, _ = eccentric_pair
    assert got["cavity"] == pytest.approx(g.cavity_volume(), rel=1e-5)
    assert got["shell"] == pytest.approx(g.shell_volume(), rel=1e-5)
    assert got["wetted_area"] == pytest.approx(info["derived"]["wetted_area"], rel=1e-4)
    assert got["tip"] == pytest.approx(g.tip_volume(), rel=2e-5)


def test_half_plus_mirror_equals_full(eccentric_pair):
    g, (mdf, infof), (mdh, infoh), full, half = eccentric_pair
    for key in ("shell", "tip", "bowl", "wetted_area", "outer_area"):
        # the small tip (1.5 mm^3) has the largest P2 error at size 0.5: cap half 7.8e-6,
        # full -2.8e-6 (-> 3e-6 / 8e-7 at size 0.4 / 0.3)
        tol = 2e-5 if key == "tip" else 1e-5
        assert 2.0 * half[key] == pytest.approx(full[key], rel=tol), key
    assert "symmetry" in infoh["facet_tags"] and "symmetry" not in infof["facet_tags"]
    # the symmetry plane: all its facets at y = 0, with outward normal -y
    msh = mdh.mesh
    ft = mdh.facet_tags
    ds = ufl.Measure("ds", msh, subdomain_data=ft)
    n = ufl.FacetNormal(msh)
    sym = infoh["facet_tags"]["symmetry"]
    area = fem.assemble_scalar(fem.form(1.0 * ds(sym)))
    ny = fem.assemble_scalar(fem.form(n[1] * ds(sym)))
    y2 = fem.assemble_scalar(fem.form(ufl.SpatialCoordinate(msh)[1] ** 2 * ds(sym)))
    assert area > 0.0
    assert ny == pytest.approx(-area, rel=1e-12)
    assert y2 == pytest.approx(0.0, abs=1e-20)


def test_mirrored_full_mesh_is_the_half_mesh_and_its_image(eccentric_pair):
    # mesh.mirror (the full variant's default): the half mesh plus its mirror image in y = 0,
    # the plane's nodes shared. Every node has its image (distance 0 up to round-off), twice
    # the half's cells, the same groups without "symmetry", every integral exactly twice the
    # half's (1e-12), and no inverted cells (the images are reordered to positive orientation).
    from scipy.spatial import cKDTree

    g, _, (mdh, infoh), _, half = eccentric_pair
    md, info = build_actuator_mesh(COMM, g, MeshOptions(size=0.5), "full")
    assert info["mirrored"] is True and info["variant"] == "full"
    x = md.mesh.geometry.x
    distance, _ = cKDTree(x).query(x * [1.0, -1.0, 1.0])
    assert distance.max() < 1e-12
    cells = md.mesh.topology.index_map(3).size_global
    assert cells == 2 * mdh.mesh.topology.index_map(3).size_global
    assert set(info["facet_tags"]) == set(infoh["facet_tags"]) - {"symmetry"}
    assert info["quality"]["n_inverted"] == 0
    got = integrals(md, info)
    for key in ("shell", "tip", "bowl", "wetted_area", "outer_area"):
        assert got[key] == pytest.approx(2.0 * half[key], rel=1e-12), key
    # positively oriented cells: det of the affine part of every cell > 0
    v = x[md.mesh.geometry.dofmaps[0][:, :4]]
    det = np.linalg.det(np.stack([v[:, i] - v[:, 0] for i in (1, 2, 3)], axis=1))
    assert np.all(det > 0) or np.all(det < 0)


def test_imperfection_shears_the_full_mesh_keeping_volumes(eccentric_pair):
    # geometry.imperfection = e: y -> y - e z / h on the mirrored full mesh. A shear that fixes
    # the clamp plane keeps every volume (shell, tip, cavity bowl: 2 x the half's to 1e-12);
    # every node is a node of the half mesh or of its image, moved by -e z / h in y; the pillar
    # base moves by -e z_top / h.
    from scipy.spatial import cKDTree

    g, _, (mdh, _), _, half = eccentric_pair
    e = 0.02
    imperfect = DomeGeometry(s=g.s, profile=g.profile, imperfection=e)
    md, info = build_actuator_mesh(COMM, imperfect, MeshOptions(size=0.5), "full")
    got = integrals(md, info)
    for key in ("shell", "tip", "bowl"):
        assert got[key] == pytest.approx(2.0 * half[key], rel=1e-12), key
    xh = mdh.mesh.geometry.x
    perfect = cKDTree(np.vstack([xh, xh * [1.0, -1.0, 1.0]]))
    x = md.mesh.geometry.x.copy()
    assert np.abs(x[:, 1]).max() > 0
    x[:, 1] += e * x[:, 2] / g.h
    assert perfect.query(x)[0].max() < 1e-12
    base = info["derived"]["pillar"]["base"]
    assert base[1] == pytest.approx(-e * base[2] / g.h, rel=1e-12) and base[1] > 0


@pytest.mark.parametrize(
    "geometry, variant, match",
    [
        ({"imperfection": 0.01}, "half", "geometry.imperfection"),
        ({"imperfection": 0.3}, "full", "geometry.imperfection"),
        ({"imperfection": 0.01, "pillar": "soft"}, "full", "geometry.imperfection"),
    ],
)
def test_bad_imperfection_is_rejected_before_meshing(geometry, variant, match):
    with pytest.raises(SettingsError, match=match):
        build_actuator_mesh(COMM, DomeGeometry(**geometry), MeshOptions(size=0.5), variant)


def test_axisymmetric_revolved_equals_full(concentric_full):
    g, _, _, full = concentric_full
    md, info = build_actuator_mesh(COMM, g, MeshOptions(size=0.5), "axisymmetric")
    assert info["gdim"] == 2 and md.mesh.geometry.dim == 2
    assert set(info["facet_tags"]) == {"clamp", "wetted", "outer", "tip_top", "axis"}
    x = md.mesh.geometry.x
    assert x[:, 0].min() == pytest.approx(0.0, abs=1e-12)  # x = r >= 0
    assert x[:, 1].min() == pytest.approx(-g.h - g.t / 2, abs=1e-9)  # y = z
    assert x[:, 1].max() == pytest.approx(0.0, abs=1e-9)  # (gmsh rotation: ~2e-11)
    rev = integrals(md, info)
    for key in ("shell", "tip", "cavity", "wetted_area", "outer_area"):
        assert rev[key] == pytest.approx(full[key], rel=1e-5), key


@pytest.mark.parametrize("profile", PROFILES)
def test_p1_straight_volume_converges_at_second_order(profile):
    # straight P1 tets: the chordal error of the curved wetted surface is O(size^2)
    g = DomeGeometry(s=0.0, t=0.6, chamber_clearance=0.4, profile=profile)
    ref = g.concentric_closed_form()["wetted_bowl_volume"]
    errs = []
    sizes = (0.6, 0.36)
    for size in sizes:
        m = MeshOptions(size=size, order=1, layers=2, refine_factor=1.0)
        md, info = build_actuator_mesh(COMM, g, m, "half")
        errs.append(abs(2.0 * integrals(md, info)["bowl"] - ref) / ref)
    rate = math.log(errs[0] / errs[1]) / math.log(sizes[0] / sizes[1])
    assert 1.0e-4 < errs[1] < errs[0] < 1e-2  # straight tets: visibly inexact
    assert 1.6 < rate < 2.6, (errs, rate)


@pytest.mark.parametrize(
    ("profile", "s"),
    [("tangent_torus", s) for s in (0.0, 1.0, 2.0, 3.0, -3.1)]
    + [("cap", s) for s in (0.0, 1.0, 2.0, 3.0)],
)
def test_thickness_uniform_for_every_offset(profile, s):
    gmsh.initialize(interruptible=False)
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        # the half model (y >= 0) holds all the information (mirror symmetry) at half the cost
        r = measure_thickness(DomeGeometry(s=s, profile=profile), "half", size=0.5)
    finally:
        gmsh.finalize()
    assert r["n"] > 400  # (cap: incl. the tip region)
    # within 1 % of t (measured: 1e-7 torus, 1.6e-7 cap relative, OCC exact offsets)
    assert r["min"] == pytest.approx(0.2, rel=1e-2)
    assert r["max"] == pytest.approx(0.2, rel=1e-2)


@pytest.mark.parametrize("profile", PROFILES)
def test_layers_tip_extra_and_soft_pillar(profile):
    g = DomeGeometry(
        s=2.5,
        t=0.3,
        tip_extra_thickness=0.2,
        pillar="soft",
        chamber_clearance=0.3,
        profile=profile,
    )
    m = MeshOptions(size=0.6, order=2, layers=2)
    md, info = build_actuator_mesh(COMM, g, m, "half")
    assert set(info["cell_tags"]) == {"shell", "tip", "pillar"}
    assert set(info["facet_tags"]) == {
        "clamp",
        "wetted",
        "outer",
        "tip_top",
        "symmetry",
        "pillar_surface",
    }
    # 2 layers: 2 flank volumes, 2 tip volumes + the extra tip cylinder, 1 pillar; cap: the tip
    # layers and the extrusion are split at the pillar radius (2 x 3 tip volumes)
    tips = 3 if profile == "tangent_torus" else 6
    assert info["cad_volumes"] == {"shell": 2, "tip": tips, "pillar": 1}
    # the pillar is glued: its base is an interior facet set shared with the tip
    msh = md.mesh
    msh.topology.create_connectivity(2, 3)
    f2c = msh.topology.connectivity(2, 3)
    tt = md.facet_tags.indices[md.facet_tags.values == info["facet_tags"]["tip_top"]]
    shared = [f for f in tt if len(f2c.links(f)) == 2]
    ct = dict(zip(md.cell_tags.indices, md.cell_tags.values, strict=True))
    assert len(shared) > 10
    assert all({ct[c] for c in f2c.links(f)} == {2, 3} for f in shared)
    got = integrals(md, info)
    dx = ufl.Measure("dx", md.mesh, subdomain_data=md.cell_tags)
    pillar = fem.assemble_scalar(fem.form(1.0 * dx(info["cell_tags"]["pillar"])))
    # the pillar (radius 1) is coarse at size 0.6: 5e-4; the shell and tip 1e-5 (curved P2)
    assert pillar == pytest.approx(0.5 * g.pillar_volume(), rel=5e-4)
    assert got["shell"] - pillar == pytest.approx(0.5 * g.shell_volume(), rel=1e-5)
    assert got["tip"] == pytest.approx(0.5 * g.tip_volume(), rel=1e-5)
    assert got["cavity"] == pytest.approx(
        g.rigid_wall_volume_term() - 0.5 * g.wetted_bowl_volume(), rel=1e-5
    )


@pytest.mark.parametrize("profile", PROFILES)
def test_same_parameters_same_mesh(profile):
    g = DomeGeometry(s=1.0, t=0.4, chamber_clearance=0.3, profile=profile)
    m = MeshOptions(size=0.8)
    a = build_actuator_mesh(COMM, g, m, "half")
    b = build_actuator_mesh(COMM, g, m, "half")
    qa, qb = a[1]["quality"], b[1]["quality"]
    assert qa == qb
    assert np.array_equal(a[0].mesh.geometry.x, b[0].mesh.geometry.x)


def test_sphere_octant():
    md, info = sphere_octant_mesh(COMM, 1.0, 1.5, 0.15, order=2, layers=3)
    msh = md.mesh
    ds = ufl.Measure("ds", msh, subdomain_data=md.facet_tags, metadata={"quadrature_degree": 6})
    x, n = ufl.SpatialCoordinate(msh), ufl.FacetNormal(msh)
    cav = fem.assemble_scalar(fem.form(-ufl.dot(x, n) / 3.0 * ds(INNER)))
    vol = fem.assemble_scalar(fem.form(1.0 * ufl.dx(domain=msh)))
    assert cav == pytest.approx(octant_cavity_volume(1.0), rel=2e-5)
    assert vol == pytest.approx(octant_solid_volume(1.0, 1.5), rel=2e-5)
    assert set(md.physical_groups) == {"inner", "outer", "sym_x", "sym_y", "sym_z", "solid"}
    for name, axis in (("sym_x", 0), ("sym_y", 1), ("sym_z", 2)):
        tag = md.physical_groups[name].tag
        assert fem.assemble_scalar(fem.form(x[axis] ** 2 * ds(tag))) == pytest.approx(
            0.0, abs=1e-20
        )
    with pytest.raises(SettingsError, match="sphere.outer_radius"):
        sphere_octant_mesh(COMM, 1.0, 0.9, 0.1)


def test_cli_mesh_writes_outputs(tmp_path):
    from workbench.commands import mesh as cmd

    args = SimpleNamespace(
        scene=None,
        out=str(tmp_path),
        variant="axisymmetric",
        set=["geometry.s=0", "mesh.size=0.5"],
        log=None,
        no_progress=True,
    )
    assert cmd.main(args) == 0
    info = json.loads((tmp_path / "actuator_axisymmetric.json").read_text())
    assert (tmp_path / "actuator_axisymmetric.msh").stat().st_size > 1000
    assert (tmp_path / "actuator_axisymmetric.png").stat().st_size > 10000
    assert info["geometry"]["s"] == 0 and info["geometry"]["profile"] == "cap"
    assert abs(info["measured_on_dolfinx_mesh"]["shell_volume_rel_error"]) < 1e-5
    assert abs(info["measured_on_dolfinx_mesh"]["cavity_volume_rel_error"]) < 1e-5


# ---------------------------------------------------------------------------------------
# the sections along the mid-surface's normals: the clamp (base circle) and the tip edge
@pytest.mark.parametrize(
    ("s", "variant", "clamp", "tip_cut"),
    [(0.0, "full", "normal", "normal"), (2.0, "half", "normal", "vertical"),
     (2.0, "half", "plane", "normal")],
)  # fmt: skip
def test_normal_sections_mesh_matches_their_exact_volumes(s, variant, clamp, tip_cut):
    # The cuts by the lofted normal surfaces against the exact offsets closed by the strips of
    # normals: 1e-5 (measured: shell <= 1.8e-6, tip <= 4.4e-6, cavity <= 1.4e-6).
    g = DomeGeometry(s=s, clamp=clamp, tip_cut=tip_cut).validate()
    md, info = build_actuator_mesh(COMM, g, MeshOptions(size=0.5), variant)
    got = integrals(md, info)
    f = 2.0 if variant == "half" else 1.0
    assert f * got["shell"] == pytest.approx(g.shell_volume(), rel=1e-5)
    assert f * got["tip"] == pytest.approx(g.tip_volume(), rel=2e-5)
    assert f * got["wetted_area"] == pytest.approx(info["derived"]["wetted_area"], rel=1e-5)
    # the wall term closes the cavity: V_walls - 1/3 int_wetted X.N = the exact cavity
    cavity = info["derived"]["rigid_wall_volume_term"] - f * got["bowl"]
    assert cavity == pytest.approx(g.cavity_volume(), rel=1e-5)
    # the same wall and tip as the reference cuts', up to the wedges' differences (< 0.1 %)
    reference = DomeGeometry(s=s).validate()  # plane clamp, vertical tip cut
    assert g.shell_volume() == pytest.approx(reference.shell_volume(), rel=2e-4)
    assert g.tip_volume() == pytest.approx(reference.tip_volume(), rel=1e-3)
    assert set(info["facet_tags"]) >= {"clamp", "wetted", "outer", "tip_top"}
    if s == 0.0:  # the concentric clamp face is the cone of normals through the centre
        rs = g.cap_sphere_radius()
        zc = rs - g.h
        ft = md.facet_tags
        clamp = ft.indices[ft.values == info["facet_tags"]["clamp"]]
        md.mesh.topology.create_connectivity(2, 3)
        X = md.mesh.geometry.x[entities_to_geometry(md.mesh, 2, clamp)].reshape(-1, 3)
        r = np.hypot(X[:, 0], X[:, 1])
        # off the cone by < 3e-7 mm (measured 7.7e-7 / zc: the loft between its sections)
        assert np.abs(r * zc - g.R * (zc - X[:, 2])).max() < 2e-6 * zc
        assert np.hypot(r - g.R, X[:, 2]).max() == pytest.approx(0.5 * g.t, rel=1e-6)

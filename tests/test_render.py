"""3D pictures of an actuator run (postprocess/render.py) on a synthetic, realistic run.

The synthetic run is an eccentric dome (base radius 5 in z = 0, tip at (s, 0, -3), thickness
0.2, half model y >= 0, structured tetrahedral mesh) that everts from z to -z, the side x < 0
first, so the rigid pillar on its tip tilts towards +x and back; the p(V) path has a pressure
maximum and minimum, hence one jump per phase under pressure control.
"""

import json
import math

import numpy as np
import pytest
import xarray as xr
from PIL import Image

from postprocess import render

# --------------------------------------------------------------------------------------------
# Synthetic run
# --------------------------------------------------------------------------------------------

A, DEPTH, T, S, H_PILLAR = 5.0, 3.0, 0.2, 2.0, 5.0


def dome_mesh(n_rings=7, n_theta=14, half=True):
    """Structured tet mesh of an eccentric dome shell: one layer of prisms, 3 tets each."""
    theta = np.linspace(0.0, math.pi if half else 2 * math.pi, n_theta + 1)
    if not half:
        theta = theta[:-1]
    m = len(theta)
    rho = np.linspace(0.0, 1.0, n_rings + 1)[1:]
    # mid-surface parameters (rho, theta) per vertex; vertex 0 is the tip
    r_par = np.concatenate([[0.0], np.repeat(rho, m)])
    t_par = np.concatenate([[0.0], np.tile(theta, n_rings)])
    x = (1 - r_par) * S + r_par * A * np.cos(t_par)
    y = r_par * A * np.sin(t_par)
    if half:
        y = np.abs(y)
        y[np.abs(y) < 1e-12] = 0.0
    n = len(x)

    def ring(i, j):
        return 1 + i * m + (j % m)

    tris = []
    n_seg = n_theta if half else m
    for j in range(n_seg):
        tris.append((0, ring(0, j), ring(0, j + 1)))
    for i in range(n_rings - 1):
        for j in range(n_seg):
            a, b = ring(i, j), ring(i, j + 1)
            c, d = ring(i + 1, j), ring(i + 1, j + 1)
            tris += [(a, c, d), (a, d, b)]
    tets = []
    for tri in tris:
        v0, v1, v2 = sorted(tri)  # sorted: conforming diagonals on the prisms' quad faces
        b0, b1, b2, t0, t1, t2 = v0, v1, v2, v0 + n, v1 + n, v2 + n
        tets += [(b0, b1, b2, t0), (b1, b2, t0, t1), (b2, t0, t1, t2)]
    return x, y, r_par, np.array(tets, dtype=np.int64), np.array(tris, dtype=np.int64)


def _progress(lam, x):
    """Local eversion progress in [0, 1]: the side x = -A starts at lam = 0, x = +A at 0.35."""
    xi = (x + A) / (2 * A)
    g = np.clip((lam - 0.35 * xi) / 0.65, 0.0, 1.0)
    return 3 * g**2 - 2 * g**3


def _mid_z(lam, x, r_par):
    return -DEPTH * (1 - r_par**2) * np.cos(math.pi * _progress(lam, x))


def _up_normals(pts, tris):
    """Unit vertex normals (area-weighted, pointing up) of a triangulated surface z(x, y)."""
    a, b, c = (pts[tris[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)
    fn *= np.sign(fn[:, 2])[:, None]
    vn = np.zeros_like(pts)
    for i in range(3):
        np.add.at(vn, tris[:, i], fn)
    vn[pts[:, 1] == 0.0, 1] = 0.0  # mirror plane of a half model: normal in the plane
    return vn / np.linalg.norm(vn, axis=1)[:, None]


def _shell(mid, tris):
    """Bottom and top layers: the mid-surface offset by -t/2 and +t/2 along its up normal."""
    n = _up_normals(mid, tris)
    return np.concatenate([mid - 0.5 * T * n, mid + 0.5 * T * n])


def make_synthetic_run(out_dir, n_steps=15, half=True):
    """Write fields.nc, results.nc and summary.json of a synthetic actuator run.

    The material normal of the shell is carried along (offsets along the deformed surface's up
    normal), so the fully everted state is a rigid motion of the rest state, up to bending.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    x, y, r_par, tets, tris = dome_mesh(half=half)
    ref = _shell(np.c_[x, y, _mid_z(0.0, x, r_par)], tris)
    n_mid = len(x)
    lams = np.linspace(0.0, 1.0, n_steps)
    disp, tips, tilts, cmean = [], [], [], []
    for lam in lams:
        shift = 0.5 * math.sin(math.pi * lam) * (1 - r_par**2)
        cur = _shell(np.c_[x + shift, y, _mid_z(lam, x, r_par)], tris)
        disp.append(cur - ref)
        # the pillar stands on the tip's top vertex along its normal
        base = cur[n_mid]
        normal = _up_normals(cur[n_mid:], tris)[0]
        tilt = math.atan2(normal[0], normal[2])
        tips.append(base + H_PILLAR * np.array([math.sin(tilt), 0.0, math.cos(tilt)]))
        tilts.append(math.degrees(tilt))
        cmean.append(np.mean(np.cos(math.pi * _progress(lam, x)) * (1 - r_par**2)))
    disp = np.array(disp)
    tips = np.array(tips)
    v0 = 127.0
    volume = v0 + 0.5 * math.pi * A**2 * DEPTH * (cmean[0] - np.array(cmean)) / cmean[0]
    p_mbar = 600 * lams * (1 - lams) * (0.55 - lams) + 60 * lams**4 + 12 * lams

    fields = xr.Dataset(
        {
            "coordinates": (("vertex", "xyz"), ref),
            "cells": (("cell", "corner"), tets),
            "displacement": (("step", "vertex", "xyz"), disp),
            "cavity_volume": (("step",), volume),
            "pressure_mbar": (("step",), p_mbar),
        },
        attrs={"variant": "half" if half else "full"},
    )
    fields.to_netcdf(out_dir / "fields.nc", engine="h5netcdf")
    scene = {"geometry": {"D": 2 * A, "t": T, "s": S, "H": H_PILLAR, "pillar_diameter": 1.0}}
    results = xr.Dataset(
        {
            "cavity_volume": (("step",), volume),
            "pressure": (("step",), p_mbar * 1e-4),
            "pressure_mbar": (("step",), p_mbar),
            "volume_change": (("step",), volume - v0),
            "pillar_tip_x": (("step",), tips[:, 0]),
            "pillar_tip_y": (("step",), tips[:, 1]),
            "pillar_tip_z": (("step",), tips[:, 2]),
            "tilt_deg": (("step",), np.array(tilts)),
        },
        attrs={"rest_volume_mm3": v0, "scene": json.dumps(scene)},
    )
    results.to_netcdf(out_dir / "results.nc", engine="h5netcdf")

    # pressure control: snap-through at the pressure maximum, snap-back at the minimum
    k_max = int(np.argmax(p_mbar[: n_steps // 2]))
    k_min = k_max + int(np.argmin(p_mbar[k_max:]))
    up = k_max + 1 + int(np.argmax(p_mbar[k_max + 1 :] >= p_mbar[k_max]))
    down = int(np.nonzero(p_mbar[:k_max] <= p_mbar[k_min])[0][-1])
    jumps = [
        {
            "phase": "loading",
            "from_volume": float(volume[k_max]),
            "from_pressure": float(p_mbar[k_max] * 1e-4),
            "to_volume": float(volume[up]),
            "to_pressure": float(p_mbar[k_max] * 1e-4),
            "path_position": k_max,
        },
        {
            "phase": "unloading",
            "from_volume": float(volume[k_min]),
            "from_pressure": float(p_mbar[k_min] * 1e-4),
            "to_volume": float(volume[down]),
            "to_pressure": float(p_mbar[k_min] * 1e-4),
            "path_position": k_min,
        },
    ]
    summary = {
        "scene": "actuator",
        "primary_device": "pressure",
        "devices": {"pressure": {"jumps": jumps}, "volume": {"jumps": []}},
        "steps": n_steps,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return {"n_steps": n_steps, "jump_steps": (k_max, k_min), "n_vertex": len(ref)}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic_run")
    info = make_synthetic_run(out)
    return out, info


# --------------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------------


def cube_tets():
    """A unit cube's 8 corners, 6 tetrahedra around the diagonal (0, 7), plus a skewed copy."""
    corners = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=float)
    tets = [(0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7)]
    skewed = corners @ np.array([[1.0, 0.3, 0.0], [0.0, 0.8, 0.2], [0.1, 0.0, 1.2]]) + 2.0
    x = np.concatenate([corners, skewed])
    cells = np.array(tets + [tuple(v + 8 for v in t) for t in tets])
    return x, cells


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def test_max_principal_stretch_of_homogeneous_deformations():
    x, cells = cube_tets()
    cases = {
        "uniaxial 1.3": (np.diag([1.3, 1.0, 1.0]), 1.3),
        "rigid rotation": (rotation([1, 2, 3], 1.1), 1.0),
        "rotated stretch": (
            rotation([0, 1, 1], 0.7) @ np.diag([0.9, 1.3, 1.1]) @ rotation([1, 0, 2], -0.4),
            1.3,
        ),
    }
    for name, (f, expected) in cases.items():
        u = x @ (f - np.eye(3)).T + np.array([0.5, -0.2, 0.1])  # plus a translation
        lam = render.max_principal_stretch(x, cells, u)
        assert lam.shape == (len(cells),)
        assert np.max(np.abs(lam - expected)) < 1e-12, name
    # all three stretches, and a stack of states at once
    f = np.diag([1.3, 1.0, 1.0])
    u = np.stack([np.zeros_like(x), x @ (f - np.eye(3)).T])
    lam = render.principal_stretches(x, cells, u)
    assert lam.shape == (2, len(cells), 3)
    assert np.max(np.abs(lam[0] - 1.0)) < 1e-12
    assert np.max(np.abs(lam[1] - [1.0, 1.0, 1.3])) < 1e-12


def test_mirror_half_shares_plane_vertices_and_keeps_orientation():
    x, y, r_par, tets, _ = dome_mesh(n_rings=3, n_theta=6)
    pts = np.c_[x, y, -(1 - r_par**2)]
    pts = np.concatenate([pts, pts + [0, 0, 0.2]])
    on_plane = int(np.sum(pts[:, 1] == 0.0))
    u = np.random.default_rng(0).normal(scale=0.05, size=(2, len(pts), 3))
    u[:, pts[:, 1] == 0.0, 1] = 0.0  # symmetry: no normal displacement on the mirror plane
    fx, fc, fu = render.mirror_half(pts, tets, u)
    assert len(fx) == 2 * len(pts) - on_plane
    assert len(fc) == 2 * len(tets)
    assert fu.shape == (2, len(fx), 3)

    def signed_volumes(xx, cc):
        e = xx[cc[:, 1:]] - xx[cc[:, :1]]
        return np.linalg.det(e)

    assert np.allclose(
        np.sign(signed_volumes(fx, fc[len(tets) :])), np.sign(signed_volumes(pts, tets))
    )
    # the mirror image deforms like the original: same stretches cell by cell
    lam = render.max_principal_stretch(fx, fc, fu[1])
    assert np.allclose(lam[: len(tets)], lam[len(tets) :], atol=1e-12)


def test_load_run_and_default_steps(run_dir):
    out, info = run_dir
    run = render.load_run(out)
    assert run.variant == "half"
    assert run.n_steps == info["n_steps"]
    assert np.all(np.abs(run.points[:, 1]) <= A + T) and run.points[:, 1].min() < -A + T
    steps = render.default_steps(run)
    assert steps == sorted(set(steps))
    assert {0, info["n_steps"] - 1, *info["jump_steps"]} <= set(steps)
    # the pillar base from tip and tilt sits on the dome's top surface at the tip
    k = info["n_steps"] // 2
    tip_vertex = info["n_vertex"] // 2  # vertex 0 of the top layer
    assert np.allclose(
        run.pillar_base(k), run.points[tip_vertex] + run.displacement[k, tip_vertex], atol=1e-9
    )
    lo, hi, n_labels = render._color_range(
        run.color_values("max_principal_stretch"), "max_principal_stretch"
    )
    assert lo == 1.0 and hi > 1.0 and n_labels >= 2


# --------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------


def _not_blank(path):
    a = np.asarray(Image.open(path).convert("RGB")).astype(np.int64)
    packed = (a[..., 0] << 16) | (a[..., 1] << 8) | a[..., 2]
    return a.std() > 5.0 and len(np.unique(packed)) > 50


def test_render_frames(run_dir):
    out, info = run_dir
    paths = render.render_frames(out)
    run = render.load_run(out)
    expected = render.default_steps(run)
    assert [p.name for p in paths] == [f"frame_{k:03d}.png" for k in expected]
    for p in paths:
        assert p.parent == out / "frames" and p.stat().st_size > 10_000
        assert Image.open(p).size == render.FRAME_SIZE
    assert _not_blank(paths[-1])
    # the rest state and the last one differ
    a0 = np.asarray(Image.open(paths[0]).convert("RGB"), dtype=float)
    a1 = np.asarray(Image.open(paths[-1]).convert("RGB"), dtype=float)
    assert np.abs(a0 - a1).mean() > 1.0
    small = render.render_frames(out, steps=[3], color_by="displacement", window_size=(400, 300))
    assert Image.open(small[0]).size == (400, 300)
    plain = render.render_frames(out, steps=[2], color_by=None, window_size=(320, 240))
    smooth = render.render_frames(out, steps=[4], window_size=(320, 240), smooth=True)
    assert Image.open(plain[0]).size == Image.open(smooth[0]).size == (320, 240)


def test_render_gif(run_dir):
    out, info = run_dir
    path = render.render_gif(out, fps=10)
    assert path == out / "cycle.gif"
    im = Image.open(path)
    assert im.size == render.GIF_SIZE
    assert im.n_frames == 2 * info["n_steps"] - 1
    assert im.info.get("loop") == 0 and im.info.get("duration") == 100
    assert path.stat().st_size < 5e6
    im.seek(info["n_steps"] - 1)
    last = im.convert("RGB")
    im.seek(0)
    assert np.abs(np.asarray(last, float) - np.asarray(im.convert("RGB"), float)).mean() > 1.0


def test_render_section(run_dir):
    out, _ = run_dir
    path = render.render_section(out)
    assert path == out / "section.png" and path.stat().st_size > 20_000
    w, h = Image.open(path).size
    assert 800 < w < 3000 and 300 < h < 2000
    assert _not_blank(path)
    run = render.load_run(out)
    polys = render._section_polygons(run, 0)
    xz = np.concatenate(polys)
    # the cut y = 0 spans the base diameter and reaches the tip's depth
    assert xz[:, 0].min() == pytest.approx(-A, abs=0.15)
    assert xz[:, 0].max() == pytest.approx(A, abs=0.15)
    assert xz[:, 1].min() == pytest.approx(-DEPTH - T / 2, abs=0.01)
    assert np.ptp(xz[:, 1]) == pytest.approx(DEPTH + T, abs=0.1)


def test_jump_state_from_volume_without_path_position(tmp_path):
    info = make_synthetic_run(tmp_path, n_steps=9)
    summary = json.loads((tmp_path / "summary.json").read_text())
    for j in summary["devices"]["pressure"]["jumps"]:
        del j["path_position"]
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    run = render.load_run(tmp_path)
    assert [j.step for j in run.jumps] == list(info["jump_steps"])
    assert run.jump_labels(info["jump_steps"][0], "unloading") == []
    assert run.jump_labels(info["jump_steps"][0]) == ["jump start (pressure control, loading)"]


def test_render_all(tmp_path):
    info = make_synthetic_run(tmp_path / "run", n_steps=5)
    paths = render.render_all(tmp_path / "run")
    names = {p.name for p in paths}
    assert {"cycle.gif", "section.png"} <= names
    assert all(p.exists() for p in paths)
    assert Image.open(tmp_path / "run" / "cycle.gif").n_frames == 2 * info["n_steps"] - 1

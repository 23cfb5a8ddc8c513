"""Off-screen pyvista preview of the current gmsh mesh, coloured by physical group.

Reads the mesh straight from the gmsh model (so it runs on the gmsh rank only, before
gmsh is finalised). 3D: a cut-away (cells with centroid y >= 0) whose surface is coloured by
facet group, with the cut faces coloured by cell group, next to the section y = 0 zoomed on
the steep flank's tip edge and on the clamp, where the elements through the thickness show.
Meridian: the (r, z) mesh and the same two zooms.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gmsh
import numpy as np

FACET_COLOURS = {
    "wetted": "#4c78a8",
    "outer": "#f58518",
    "clamp": "#e45756",
    "tip_top": "#54a24b",
    "symmetry": "#bab0ac",
    "axis": "#bab0ac",
    "pillar_surface": "#b279a2",
}
CELL_COLOURS = {"shell": "#d9d9d9", "tip": "#eeca3b", "pillar": "#d4a6c8"}


def _nodes() -> tuple[np.ndarray, dict[int, int]]:
    tags, coords, _ = gmsh.model.mesh.getNodes()
    X = np.asarray(coords).reshape(-1, 3)
    return X, {int(t): i for i, t in enumerate(tags)}


def _elements(dim: int, tag: int, nprim: int, index: dict[int, int]) -> np.ndarray:
    out = []
    for etype, _, ntags in zip(*gmsh.model.mesh.getElements(dim, tag), strict=True):
        nn = gmsh.model.mesh.getElementProperties(etype)[3]
        conn = np.asarray(ntags, dtype=np.int64).reshape(-1, nn)[:, :nprim]
        out.append(np.vectorize(index.__getitem__)(conn) if conn.size else conn)
    return np.concatenate(out) if out else np.zeros((0, nprim), dtype=np.int64)


def _group_cells(dim: int, nprim: int, index: dict[int, int]) -> dict[str, np.ndarray]:
    res: dict[str, np.ndarray] = {}
    for d, ptag in gmsh.model.getPhysicalGroups(dim):
        name = gmsh.model.getPhysicalName(d, ptag)
        conns = [
            _elements(d, e, nprim, index) for e in gmsh.model.getEntitiesForPhysicalGroup(d, ptag)
        ]
        res[name] = np.concatenate(conns) if conns else np.zeros((0, nprim), dtype=np.int64)
    return res


def _steep_view(g: dict[str, Any]) -> tuple[tuple[float, float], float, float]:
    """Zoom on the steep (+x) flank's tip edge in y = 0: ((x, z) centre, height, tip edge z).

    Torus: as before, (s + a + 0.3 l+, -0.75 h). Cap: 0.45 mm up the mid-surface from the tip
    edge (whose height depends on s).
    """
    from geometry.params import DomeGeometry

    geo = DomeGeometry.from_dict(g)
    width = 0.8 + 0.5 * geo.h
    if geo.profile == "tangent_torus":
        return (geo.s + geo.a + 0.3 * (geo.R - geo.a - geo.s), -0.75 * geo.h), width, -geo.h
    mid = geo.mid_surface
    v0 = np.zeros(1)
    e0 = mid.point(mid.radius_parameter(v0, 0.0, geo.a), v0)[0]
    e1 = mid.point(mid.radius_parameter(v0, 0.0, geo.a + 0.3), v0)[0]
    d = (e1 - e0) / np.linalg.norm(e1 - e0)
    return (float(e0[0] + 0.45 * d[0]), float(e0[2] + 0.45 * d[2])), width, float(e0[2])


def write_preview(
    path: str | Path, info: dict[str, Any], window: tuple[int, int] = (2100, 800)
) -> None:
    """Render the current gmsh model's mesh to ``path`` (PNG)."""
    import pyvista as pv

    pv.OFF_SCREEN = True
    X, index = _nodes()
    g = info["geometry"]
    s, a, h, t = g["s"], 0.5 * g["d"], g["h"], g["t"]
    R = 0.5 * g["D"]
    profile = g.get("profile", "tangent_torus")
    steep_centre, steep_width, ze = _steep_view(g)
    widths = [
        window[0] * 4 // 10,
        window[0] * 3 // 10,
        window[0] - 2 * (window[0] * 3 // 10) - window[0] * 4 // 10,
    ]
    widths[2] = window[0] - widths[0] - widths[1]
    panels: list[np.ndarray] = []

    class _Panels:
        """One off-screen plotter per panel, stitched side by side (robust off-screen)."""

        def __init__(self) -> None:
            self.p = None

        def subplot(self, _row: int, col: int) -> None:
            self.flush()
            self.p = pv.Plotter(off_screen=True, window_size=(widths[col], window[1]))
            self.p.set_background("white")

        def flush(self) -> None:
            if self.p is not None:
                panels.append(self.p.screenshot(return_img=True))
                self.p.close()
                self.p = None

        def __getattr__(self, name: str):
            return getattr(self.p, name)

        def __setattr__(self, name: str, value) -> None:
            if name == "p":
                object.__setattr__(self, name, value)
            else:
                setattr(self.p, name, value)

    plotter = _Panels()
    if info["gdim"] == 3:
        cells = _group_cells(3, 4, index)
        facets = _group_cells(2, 3, index)
        conn = np.concatenate(list(cells.values()))
        cgroup = np.concatenate([np.full(len(c), i) for i, c in enumerate(cells.values())])
        cnames = list(cells)
        grid = pv.UnstructuredGrid(
            np.hstack([np.full((len(conn), 1), 4), conn]).ravel(),
            np.full(len(conn), pv.CellType.TETRA, dtype=np.uint8),
            X,
        )
        grid.cell_data["group"] = cgroup
        centroid_y = X[conn].mean(axis=1)[:, 1]
        cut = grid.extract_cells(np.nonzero(centroid_y >= 0.0)[0])
        surf = cut.extract_surface(algorithm="dataset_surface")
        orig = np.asarray(cut.point_data["vtkOriginalPointIds"])
        faces = surf.faces.reshape(-1, 4)[:, 1:]
        tri_key = {
            tuple(sorted(tr)): name for name, tris in facets.items() for tr in map(tuple, tris)
        }
        pid = np.asarray(surf.point_data["vtkOriginalPointIds"])
        labels = []
        for f, cg in zip(faces, surf.cell_data["group"], strict=True):
            key = tuple(sorted(int(orig[pid[i]]) for i in f))
            labels.append(tri_key.get(key, "cut:" + cnames[int(cg)]))
        labels = np.array(labels)
        plotter.subplot(0, 0)
        for name in sorted(set(labels)):
            sub = surf.extract_cells(np.nonzero(labels == name)[0])
            colour = CELL_COLOURS.get(name[4:]) if name.startswith("cut:") else FACET_COLOURS[name]
            label = f"{name[4:]} (cut)" if name.startswith("cut:") else name
            plotter.add_mesh(
                sub,
                color=colour,
                show_edges=True,
                edge_color="#555555",
                line_width=0.3,
                label=label,
            )
        plotter.add_legend(bcolor="white", size=(0.25, 0.2), loc="lower right", face="rectangle")
        plotter.add_text(
            f"{info['variant']} 3D, profile {profile}, s = {s:g}, t = {t:g}, "
            f"order {info['mesh']['order']}, "
            f"{info['quality']['n_cells']} cells",
            font_size=9,
        )
        plotter.view_vector((0.3, -1.0, 0.3), viewup=(0, 0, 1))
        plotter.reset_camera()
        plotter.camera.zoom(1.0)
        section = grid.slice(normal="y", origin=(0.0, 1e-9, 0.0))
        views = [
            (steep_centre, steep_width),
            ((-R + 0.35, -0.35), 0.9),
        ]
        for col, (centre, width) in enumerate(views, start=1):
            plotter.subplot(0, col)
            for i, name in enumerate(cnames):
                part = section.extract_cells(np.nonzero(section.cell_data["group"] == i)[0])
                if part.n_cells:
                    plotter.add_mesh(
                        part,
                        color=CELL_COLOURS[name],
                        show_edges=True,
                        edge_color="black",
                        line_width=0.6,
                        label=name,
                    )
            cx, cz = centre
            plotter.camera_position = [(cx, -50.0, cz), (cx, 0.0, cz), (0, 0, 1)]
            plotter.camera.parallel_projection = True
            plotter.camera.parallel_scale = 0.5 * width
            where = "steep flank (+x), tip edge" if col == 1 else "shallow flank (-x), clamp z = 0"
            plotter.add_text(
                f"section y = 0: {where}\ngrey: shell (flank), gold: tip, pink: pillar",
                font_size=9,
            )
    else:
        cells = _group_cells(2, 3, index)
        lines = _group_cells(1, 2, index)
        for col, (centre, width) in enumerate(
            [((0.5 * R, -0.5 * h), 1.2 * R), ((a + 0.4, ze + 0.3), 1.5), ((R, -0.3), 1.0)]
        ):
            plotter.subplot(0, col)
            for name, tris in cells.items():
                mesh = pv.PolyData(X, np.hstack([np.full((len(tris), 1), 3), tris]).ravel())
                plotter.add_mesh(
                    mesh,
                    color=CELL_COLOURS[name],
                    show_edges=True,
                    edge_color="black",
                    line_width=0.5,
                    label=name,
                )
            for name, segs in lines.items():
                mesh = pv.PolyData(X, lines=np.hstack([np.full((len(segs), 1), 2), segs]).ravel())
                plotter.add_mesh(mesh, color=FACET_COLOURS[name], line_width=4, label=name)
            cx, cy = centre
            plotter.camera_position = [(cx, cy, 50.0), (cx, cy, 0.0), (0, 1, 0)]
            plotter.camera.parallel_projection = True
            plotter.camera.parallel_scale = 0.5 * width
            if col == 0:
                plotter.add_text(
                    f"meridian (x = r, y = z), profile {profile}, "
                    f"{info['quality']['n_cells']} cells",
                    font_size=9,
                )
                plotter.add_legend(
                    bcolor="white", size=(0.22, 0.22), loc="upper left", face="rectangle"
                )
    plotter.flush()
    import matplotlib.image

    matplotlib.image.imsave(str(path), np.hstack(panels))

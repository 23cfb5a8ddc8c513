"""Mesh-quality report of the current gmsh model: scaled Jacobian, counts, dof estimates."""

from __future__ import annotations

from typing import Any

import gmsh
import numpy as np


class MeshQualityError(RuntimeError):
    """The mesh has inverted or degenerate elements (minimum scaled Jacobian <= 0)."""


def quality_report(dim: int = 3, raise_on_invalid: bool = True) -> dict[str, Any]:
    """Quality and size of the mesh of the current gmsh model.

    Args:
        dim: Dimension of the cells (3 for tetrahedra, 2 for a meridian mesh).
        raise_on_invalid: Raise :class:`MeshQualityError` if any cell has minSJ <= 0.

    Returns:
        Dict with ``min_scaled_jacobian``, ``p01_scaled_jacobian`` (1st percentile),
        ``mean_scaled_jacobian`` (minSJ is 1 for every straight-sided simplex, so it only
        detects inversion and high-order distortion), ``min_gamma`` / ``mean_gamma`` (inscribed
        over circumscribed radius, normalised: the shape measure of the corners), ``n_cells``,
        ``n_nodes`` (mesh nodes, including high-order ones), ``n_vertices`` (corner nodes),
        ``n_edges``, ``n_inverted`` (minSJ <= 0), and estimates of the number of
        vector dofs (``dofs_p1``, ``dofs_p2``: ``dim`` components per node of the P1 / P2
        Lagrange space, computed from the vertex and edge counts).
    """
    types, tags, node_tags = gmsh.model.mesh.getElements(dim)
    if len(types) == 0:
        raise MeshQualityError(f"no {dim}-dimensional elements in the gmsh model")
    all_tags = np.concatenate([np.asarray(t) for t in tags])
    q = np.asarray(gmsh.model.mesh.getElementQualities(all_tags, "minSJ"))
    gamma = np.asarray(gmsh.model.mesh.getElementQualities(all_tags, "gamma"))
    corner = []
    edges = set()
    for etype, ntags in zip(types, node_tags, strict=True):
        _, edim, _, nnodes, _, nprim = gmsh.model.mesh.getElementProperties(etype)
        conn = np.asarray(ntags, dtype=np.int64).reshape(-1, nnodes)[:, :nprim]
        corner.append(conn.ravel())
        if nprim == 4:  # tetrahedron
            pairs = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]
        else:  # triangle
            pairs = [(0, 1), (1, 2), (0, 2)]
        for a, b in pairs:
            e = np.sort(conn[:, [a, b]], axis=1)
            edges.update(map(tuple, e))
    n_vertices = int(np.unique(np.concatenate(corner)).size)
    node_tags_all, _, _ = gmsh.model.mesh.getNodes(
        dim, -1, includeBoundary=True, returnParametricCoord=False
    )
    n_nodes = int(np.unique(node_tags_all).size)
    n_inverted = int(np.count_nonzero(q <= 0.0))
    report = {
        "n_cells": int(all_tags.size),
        "n_nodes": n_nodes,
        "n_vertices": n_vertices,
        "n_edges": len(edges),
        "dofs_p1": dim * n_vertices,
        "dofs_p2": dim * (n_vertices + len(edges)),
        "min_scaled_jacobian": float(q.min()),
        "p01_scaled_jacobian": float(np.percentile(q, 1.0)),
        "mean_scaled_jacobian": float(q.mean()),
        "min_gamma": float(gamma.min()),
        "mean_gamma": float(gamma.mean()),
        "n_inverted": n_inverted,
    }
    if raise_on_invalid and n_inverted:
        raise MeshQualityError(
            f"{n_inverted} of {q.size} elements are inverted or degenerate "
            f"(min scaled Jacobian {q.min():.3g} <= 0)"
        )
    return report

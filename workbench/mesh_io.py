"""Bring a gmsh model into DOLFINx: gmsh runs on one rank, DOLFINx distributes the mesh.

The pattern is always the same: initialise gmsh on ``rank`` of ``comm`` only, let a ``build``
callable create and mesh the current gmsh model there and return an info dict (physical-group
tags, derived values, quality report, ...), convert with ``dolfinx.io.gmsh.model_to_mesh`` on
every rank (collective), broadcast the info dict, and finalise gmsh (if this call initialised
it; a caller that initialised gmsh itself keeps its session). A failure in ``build`` is raised
on every rank (the original exception on the gmsh rank), so no rank hangs in a collective.

``import workbench`` must precede this module's dolfinx imports (it does, through the package).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gmsh


def dolfinx_mesh_from_gmsh(
    comm, build: Callable[[], dict[str, Any]], rank: int = 0, gdim: int = 3
) -> tuple[Any, dict[str, Any]]:
    """Build a gmsh model on one rank and return it as a distributed DOLFINx mesh.

    Args:
        comm: MPI communicator the mesh lives on (collective over it).
        build: Called on ``rank`` only, with gmsh initialised; builds and meshes the current
            gmsh model and returns an info dict (must be picklable).
        rank: The rank of ``comm`` that runs gmsh.
        gdim: Geometric dimension of the mesh (3, or 2 for a meridian mesh).

    Returns:
        ``(mesh_data, info)``: the ``dolfinx.io.gmsh.MeshData`` (``.mesh``, ``.cell_tags``,
        ``.facet_tags``, ``.physical_groups``) and the info dict, identical on all ranks.
    """
    from dolfinx.io import gmsh as dgmsh

    info: dict[str, Any] | None = None
    error: str | None = None
    started_here = False
    if comm.rank == rank:
        if not gmsh.isInitialized():
            gmsh.initialize(interruptible=False)
            started_here = True
            gmsh.option.setNumber("General.Terminal", 0)
        try:
            info = build()
            _check_no_stray_nodes()
        except Exception as exc:  # re-raised on every rank below, so nobody hangs
            error = f"{type(exc).__name__}: {exc}"
            saved = exc
    error = comm.bcast(error, root=rank)
    if error is not None:
        if comm.rank == rank:
            if started_here:
                gmsh.finalize()
            raise saved
        raise RuntimeError(f"mesh build failed on rank {rank}: {error}")
    try:
        mesh_data = dgmsh.model_to_mesh(
            gmsh.model if comm.rank == rank else None, comm, rank, gdim=gdim
        )
    finally:
        if comm.rank == rank and started_here:
            gmsh.finalize()
    info = comm.bcast(info, root=rank)
    return mesh_data, info


def _check_no_stray_nodes() -> None:
    """Raise if the gmsh mesh has nodes that no cell uses (DOLFINx 0.11 aborts on them).

    Cells are the elements of the highest dimension present. Stray nodes come from CAD
    entities outside the meshed cells, e.g. the control points of a B-spline surface left in
    the model.
    """
    import numpy as np

    tdim = max(d for d in range(4) if len(gmsh.model.mesh.getElements(d)[0]))
    tags, _, _ = gmsh.model.mesh.getNodes()
    used = [np.asarray(n) for n in gmsh.model.mesh.getElements(tdim)[2]]
    used = np.unique(np.concatenate(used)) if used else np.zeros(0)
    if used.size != np.unique(tags).size:
        stray = [
            e
            for d in range(tdim)
            for e in gmsh.model.getEntities(d)
            if len(gmsh.model.mesh.getNodes(*e)[0])
            and not np.isin(gmsh.model.mesh.getNodes(*e)[0], used).all()
        ]
        raise RuntimeError(
            f"{np.unique(tags).size - used.size} mesh nodes are not in any {tdim}-cell "
            f"(stray entities {stray[:10]}); remove them before model_to_mesh"
        )

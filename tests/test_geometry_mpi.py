"""gmsh on rank 0, mesh distributed by DOLFINx: the same mesh as a serial build.

Run serially and as ``mpirun -n 2 python -m pytest -q -m mpi tests``. Global quantities are
compared with communicator reductions; the reference is the same build on ``COMM_SELF``
(every rank builds its own serial copy).
"""

# isort: off
import workbench  # noqa: F401  (imports dolfinx_solver, which must precede dolfinx)

# isort: on

import json

import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from geometry import DomeGeometry, MeshOptions, build_actuator_mesh
from geometry.sphere import INNER, octant_cavity_volume, sphere_octant_mesh


def _globals(mesh_data, info):
    msh = mesh_data.mesh
    comm = msh.comm
    tdim = msh.topology.dim
    dx = ufl.Measure(
        "dx", msh, subdomain_data=mesh_data.cell_tags, metadata={"quadrature_degree": 4}
    )
    ds = ufl.Measure(
        "ds", msh, subdomain_data=mesh_data.facet_tags, metadata={"quadrature_degree": 6}
    )
    x, n = ufl.SpatialCoordinate(msh), ufl.FacetNormal(msh)

    def integrate(form):
        return comm.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)

    local_tip = int(
        (mesh_data.cell_tags.values[: msh.topology.index_map(tdim).size_local] == 2).sum()
    )
    return {
        "cells": msh.topology.index_map(tdim).size_global,
        "nodes": msh.geometry.index_map().size_global,
        "tip_cells": comm.allreduce(local_tip, op=MPI.SUM),
        "volume": integrate(1.0 * dx),
        "bowl": integrate(ufl.dot(x, n) / 3.0 * ds(info["facet_tags"]["wetted"])),
    }


@pytest.mark.mpi
@pytest.mark.parametrize("profile", ["cap", "tangent_torus"])
def test_dome_mesh_distributed_equals_serial(profile):
    comm = MPI.COMM_WORLD
    g, m = DomeGeometry(s=2.0, profile=profile), MeshOptions(size=0.5)
    md, info = build_actuator_mesh(comm, g, m, "full")
    dist = _globals(md, info)
    # every rank got the same info dict (broadcast from the gmsh rank)
    assert len(set(comm.allgather(json.dumps(info["quality"], sort_keys=True)))) == 1
    serial = _globals(*build_actuator_mesh(MPI.COMM_SELF, g, m, "full"))
    assert dist["cells"] == serial["cells"] == info["quality"]["n_cells"]
    assert dist["nodes"] == serial["nodes"] == info["quality"]["n_nodes"]
    assert dist["tip_cells"] == serial["tip_cells"] > 0
    # same mesh, summed in a different order: 1e-12 relative
    assert dist["volume"] == pytest.approx(serial["volume"], rel=1e-12)
    assert dist["bowl"] == pytest.approx(serial["bowl"], rel=1e-12)
    # and both are the reference to 1e-5 (curved P2)
    assert dist["volume"] == pytest.approx(g.shell_volume(), rel=1e-5)
    assert g.rigid_wall_volume_term() - dist["bowl"] == pytest.approx(g.cavity_volume(), rel=1e-5)


@pytest.mark.mpi
def test_sphere_octant_distributed():
    comm = MPI.COMM_WORLD
    md, info = sphere_octant_mesh(comm, 1.0, 1.5, 0.2, order=2, layers=2)
    msh = md.mesh
    ds = ufl.Measure("ds", msh, subdomain_data=md.facet_tags, metadata={"quadrature_degree": 6})
    x, n = ufl.SpatialCoordinate(msh), ufl.FacetNormal(msh)
    cav = comm.allreduce(
        fem.assemble_scalar(fem.form(-ufl.dot(x, n) / 3.0 * ds(INNER))), op=MPI.SUM
    )
    assert cav == pytest.approx(octant_cavity_volume(1.0), rel=5e-5)
    assert msh.topology.index_map(3).size_global == info["quality"]["n_cells"]

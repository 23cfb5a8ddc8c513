"""Parametric geometry and meshes: the eccentric snapping dome and the thick-sphere octant.

Main entry points::

    from geometry import DomeGeometry, MeshOptions, build_actuator_mesh
    mesh_data, info = build_actuator_mesh(comm, DomeGeometry(s=2.0), MeshOptions(), "full")

    from geometry.sphere import sphere_octant_mesh, build_sphere_octant

Importing this package does not import dolfinx (only gmsh and numpy); ``import workbench``
first in any process that uses dolfinx.
"""

from geometry.dome import (
    AXIS,
    CELL_TAGS,
    CLAMP,
    FACET_TAGS,
    OUTER,
    PILLAR,
    PILLAR_SURFACE,
    SHELL,
    SYMMETRY,
    TIP,
    TIP_TOP,
    WETTED,
    build_actuator_mesh,
    build_dome_model,
    mesh_cache,
    validate,
)
from geometry.params import VARIANTS, DomeGeometry, MeshOptions
from geometry.quality import MeshQualityError, quality_report

__all__ = [
    "AXIS",
    "CELL_TAGS",
    "CLAMP",
    "FACET_TAGS",
    "OUTER",
    "PILLAR",
    "PILLAR_SURFACE",
    "SHELL",
    "SYMMETRY",
    "TIP",
    "TIP_TOP",
    "VARIANTS",
    "WETTED",
    "DomeGeometry",
    "MeshOptions",
    "MeshQualityError",
    "build_actuator_mesh",
    "build_dome_model",
    "mesh_cache",
    "quality_report",
    "validate",
]

"""``workbench mesh [SCENE.toml] [--set geometry.s=1.5 ...] [--variant half] --out DIR``.

Meshes the actuator of a scene (its ``[geometry]`` and ``[mesh]`` tables; defaults from
:class:`geometry.DomeGeometry` / :class:`geometry.MeshOptions` for keys the file does not set,
or for everything when no scene is given) and writes to DIR:

- ``actuator_<variant>.msh``: the gmsh mesh (physical groups, see :mod:`geometry.dome`);
- ``actuator_<variant>.json``: resolved parameters, derived values (reference cavity volume,
  V_walls, material volume, mass, pillar reference point and axis), physical-group tags,
  quality report, timing, and the volumes measured on the DOLFINx mesh against the
  reference values;
- ``actuator_<variant>.png``: a cut-away preview coloured by physical group.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from workbench.config import SettingsError, apply_overrides, check_keys, load_toml, parse_overrides

VARIANT_CHOICES = ("full", "half", "axisymmetric")


def add_parser(p) -> None:
    """Arguments of ``workbench mesh``."""
    p.add_argument("scene", nargs="?", default=None, help="scene TOML file (optional)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--variant",
        default="full",
        choices=VARIANT_CHOICES,
        help="full 3D, half 3D (y >= 0) or axisymmetric meridian (s = 0)",
    )


def resolve_scene(path: str | Path | None, overrides: list[str] | None) -> dict:
    """Scene dict with [geometry] and [mesh] completed from the dataclass defaults."""
    from geometry import DomeGeometry, MeshOptions

    scene = load_toml(path) if path is not None else {"scene": {"kind": "actuator"}}
    for table, cls in (("geometry", DomeGeometry), ("mesh", MeshOptions)):
        given = scene.get(table, {})
        if not isinstance(given, dict):
            raise SettingsError(f"[{table}] must be a table")
        defaults = cls().to_dict()
        check_keys(table, given, list(defaults))
        scene[table] = {**defaults, **given}
    return apply_overrides(scene, parse_overrides(overrides))


def _measure(mesh_data, info: dict, geometry) -> dict:
    """Volumes and areas integrated on the DOLFINx mesh, compared with the reference values."""
    import ufl
    from dolfinx import fem
    from mpi4py import MPI

    msh = mesh_data.mesh
    comm = msh.comm
    deg = 2 * info["mesh"]["order"] + 2
    dx = ufl.Measure("dx", msh, metadata={"quadrature_degree": deg})
    ds = ufl.Measure(
        "ds", msh, subdomain_data=mesh_data.facet_tags, metadata={"quadrature_degree": deg}
    )
    x = ufl.SpatialCoordinate(msh)
    n = ufl.FacetNormal(msh)
    wet = info["facet_tags"]["wetted"]

    def integrate(form):
        return comm.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)

    d = info["derived"]
    vw = geometry.rigid_wall_volume_term()
    if info["gdim"] == 3:
        # half variant: mirror (x 2); the wetted integral is symmetric
        scale = 2.0 if info["variant"] == "half" else 1.0
        shell = scale * integrate(1.0 * dx)
        bowl = scale * integrate(ufl.dot(x, n) / 3.0 * ds(wet))
        wet_area = scale * integrate(1.0 * ds(wet))
    else:  # meridian, x[0] = r, x[1] = z: revolve with 2 pi r (Pappus)
        r = x[0]
        shell = integrate(2.0 * math.pi * r * dx)
        # the 3D (1/3) int X . n dA of the wetted face revolved: X . n = r n_r + z n_z
        bowl = integrate(2.0 * math.pi * r * (r * n[0] + x[1] * n[1]) / 3.0 * ds(wet))
        wet_area = integrate(2.0 * math.pi * r * ds(wet))
    cavity = vw - bowl
    return {
        "shell_volume": shell,
        "shell_volume_rel_error": shell / d["shell_volume"] - 1.0,
        "cavity_volume": cavity,
        "cavity_volume_rel_error": cavity / d["cavity_volume"] - 1.0,
        "wetted_area": wet_area,
        "wetted_area_rel_error": wet_area / d["wetted_area"] - 1.0,
        "note": "V = V_walls - (1/3) int_wetted X.N dA; half variant mirrored (x 2), "
        "meridian revolved (2 pi r)",
    }


def main(args) -> int:
    """Mesh one actuator scene."""
    from mpi4py import MPI

    from geometry import DomeGeometry, MeshOptions
    from geometry.dome import build_dome_model, validate
    from workbench.log import info as log
    from workbench.log import setup_logging
    from workbench.mesh_io import dolfinx_mesh_from_gmsh

    comm = MPI.COMM_WORLD
    out = Path(args.out)
    scene = resolve_scene(args.scene, args.set)
    geometry = DomeGeometry.from_dict(scene["geometry"])
    mesh = MeshOptions.from_dict(scene["mesh"])
    variant = args.variant
    validate(geometry, mesh, variant)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    setup_logging(comm, args.log or out / "workbench.log")
    stem = out / f"actuator_{variant}"
    log(comm, f"mesh: variant {variant}, geometry {geometry.to_dict()}, mesh {mesh.to_dict()}")

    def build() -> dict:
        info = build_dome_model(
            geometry, mesh, variant, msh_path=f"{stem}.msh", validate_first=False
        )
        from geometry.preview import write_preview

        write_preview(f"{stem}.png", info)
        return info

    mesh_data, info = dolfinx_mesh_from_gmsh(comm, build, rank=0, gdim=info_gdim(variant))
    info["measured_on_dolfinx_mesh"] = _measure(mesh_data, info, geometry)
    info["mpi_ranks"] = comm.size
    info["files"] = {"msh": f"{stem}.msh", "png": f"{stem}.png", "json": f"{stem}.json"}
    if comm.rank == 0:
        Path(f"{stem}.json").write_text(json.dumps(info, indent=2) + "\n")
    q = info["quality"]
    meas = info["measured_on_dolfinx_mesh"]
    log(
        comm,
        f"mesh: {q['n_cells']} cells, {q['n_nodes']} nodes, ~{q['dofs_p2']} P2 / {q['dofs_p1']} P1 "
        f"vector dofs, min scaled Jacobian {q['min_scaled_jacobian']:.3f}, min gamma "
        f"{q['min_gamma']:.3f}; {info['timing']['total']:.1f} s",
    )
    log(
        comm,
        f"mesh: shell volume {meas['shell_volume']:.6f} mm^3 (rel. err. "
        f"{meas['shell_volume_rel_error']:.1e}), cavity {meas['cavity_volume']:.6f} mm^3 "
        f"(rel. err. {meas['cavity_volume_rel_error']:.1e}); wrote {stem}.msh/.json/.png",
    )
    return 0


def info_gdim(variant: str) -> int:
    """Geometric dimension of a variant's mesh."""
    return 2 if variant == "axisymmetric" else 3

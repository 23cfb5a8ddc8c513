"""3D pictures of an actuator run from ``fields.nc``, ``results.nc`` and ``summary.json``.

* ``frames/frame_XXX.png``: the deformed dome at chosen states (``XXX`` = state index, 0-based,
  the same numbering as the netCDF ``step`` dimension and the jumps' ``path_position``),
  coloured by the maximum principal stretch of each linear tetrahedron, with the reference
  shape as a translucent grey ghost, the rigid pillar, the pillar-tip trajectory and a label;
* ``cycle.gif``: all states forward (loading) then backward (unloading), same style, smaller;
* ``section.png``: the cut y = 0 (mirror plane) of the dome at a few states, x-z, with the
  pillar of each state.

A "half" model (y >= 0) is mirrored in y = 0 so the full dome shows. Units: mm, mbar, mm^3.
Off-screen (pyvista/VTK, no X needed); the GIF is written with Pillow.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

AZIMUTH_DEG = -35.0
ELEVATION_DEG = 20.0
VIEW_ANGLE_DEG = 30.0
FRAME_SIZE = (1200, 900)
GIF_SIZE = (640, 480)
CMAP = "viridis"
BACKGROUND = ("white", "#d7dee8")  # bottom, top of the gradient
PILLAR_COLOR = "#c8553d"
TRAJECTORY_COLOR = "#3d3d3d"
GHOST_COLOR = "#8a8f98"
JUMP_COLOR = "#b03a2e"
CLIP_PERCENTILE = 99.5

COLOR_BY = {  # colour field -> (scalar-bar title, where it lives)
    "max_principal_stretch": ("max. principal stretch", "cell"),
    "min_principal_stretch": ("min. principal stretch", "cell"),
    "displacement": ("displacement magnitude (mm)", "point"),
}


# --------------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------------


def principal_stretches(
    coordinates: np.ndarray, cells: np.ndarray, displacement: np.ndarray
) -> np.ndarray:
    """Principal stretches of each linear tetrahedron, ascending.

    The P1 displacement is linear in each tetrahedron, so ``F = I + grad u`` is constant there:
    with the edge matrices ``E_X = [X1 - X0, X2 - X0, X3 - X0]`` (columns) and likewise ``E_u``,
    ``grad u = E_u E_X^-1``. The principal stretches are the square roots of the eigenvalues
    of ``C = F^T F``.

    Args:
        coordinates: (n_vertex, 3) reference coordinates.
        cells: (n_cell, 4) vertex indices of the tetrahedra.
        displacement: (n_vertex, 3) vertex displacement, or (n_step, n_vertex, 3).

    Returns:
        (n_cell, 3), or (n_step, n_cell, 3) for a stack of displacements.
    """
    x = np.asarray(coordinates, dtype=float)
    c = np.asarray(cells, dtype=np.int64)
    u = np.asarray(displacement, dtype=float)
    single = u.ndim == 2
    if single:
        u = u[None]
    # E_u = grad_u E_X, i.e. E_X^T grad_u^T = E_u^T: one batched 3x3 solve per state
    ex_t = x[c[:, 1:]] - x[c[:, :1]]  # (cell, edge, component) = E_X^T
    out = np.empty((u.shape[0], c.shape[0], 3))
    eye = np.eye(3)
    for k, uk in enumerate(u):
        eu_t = uk[c[:, 1:]] - uk[c[:, :1]]  # (cell, 3 edges, 3 comps) = E_u^T
        grad_t = np.linalg.solve(ex_t, eu_t)  # (grad u)^T
        f = eye + grad_t.transpose(0, 2, 1)
        cauchy_green = np.einsum("cki,ckj->cij", f, f)
        ev = np.linalg.eigvalsh(cauchy_green)
        out[k] = np.sqrt(np.clip(ev, 0.0, None))
    return out[0] if single else out


def max_principal_stretch(
    coordinates: np.ndarray, cells: np.ndarray, displacement: np.ndarray
) -> np.ndarray:
    """Largest principal stretch per cell, see :func:`principal_stretches`."""
    return principal_stretches(coordinates, cells, displacement)[..., -1]


def mirror_half(
    coordinates: np.ndarray, cells: np.ndarray, displacement: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Mirror a y >= 0 half mesh in y = 0; vertices on the plane are shared, not duplicated.

    Args:
        coordinates: (n_vertex, 3).
        cells: (n_cell, 4).
        displacement: (..., n_vertex, 3) or None; its y component is reflected.

    Returns:
        Coordinates, cells (the mirrored copies follow the originals, reordered to keep their
        orientation) and displacement of the full mesh.
    """
    x = np.asarray(coordinates, dtype=float)
    n = len(x)
    tol = 1e-9 * max(float(np.ptp(x, axis=0).max()), 1.0)
    off = np.abs(x[:, 1]) > tol
    image = np.arange(n)
    image[off] = n + np.arange(int(off.sum()))
    xm = x[off] * (1.0, -1.0, 1.0)
    cm = image[np.asarray(cells)][:, [0, 2, 1, 3]]
    full_x = np.concatenate([x, xm])
    full_c = np.concatenate([np.asarray(cells), cm])
    full_u = None
    if displacement is not None:
        u = np.asarray(displacement, dtype=float)
        full_u = np.concatenate([u, u[..., off, :] * (1.0, -1.0, 1.0)], axis=-2)
    return full_x, full_c, full_u


# --------------------------------------------------------------------------------------------
# Run data
# --------------------------------------------------------------------------------------------


@dataclass
class Jump:
    """A jump of one device, located at the state nearest its start."""

    step: int
    device: str
    phase: str


@dataclass
class RunData:
    """What the pictures need from one run, the mesh already mirrored for a half model."""

    out_dir: Path
    variant: str
    points: np.ndarray  # (vertex, 3) full mesh
    cells: np.ndarray  # (cell, 4)
    displacement: np.ndarray  # (step, vertex, 3)
    volume_change: np.ndarray  # (step,) mm^3
    pressure_mbar: np.ndarray  # (step,)
    tip: np.ndarray  # (step, 3)
    tilt_deg: np.ndarray  # (step,)
    pillar_length: float
    pillar_radius: float
    jumps: list[Jump] = field(default_factory=list)
    primary: str = ""
    _color_cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_steps(self) -> int:
        return len(self.volume_change)

    def pillar_base(self, k: int) -> np.ndarray:
        """Base of the rigid pillar: tip minus its length along the axis (sin t, 0, cos t)."""
        t = math.radians(float(self.tilt_deg[k]))
        return self.tip[k] - self.pillar_length * np.array([math.sin(t), 0.0, math.cos(t)])

    def deformed(self, k: int) -> np.ndarray:
        return self.points + self.displacement[k]

    def color_values(self, color_by: str | None) -> np.ndarray | None:
        """(step, cell) or (step, vertex) values of the colour field for all states."""
        if color_by is None:
            return None
        if color_by not in self._color_cache:
            if color_by == "displacement":
                values = np.linalg.norm(self.displacement, axis=-1)
            elif color_by in ("max_principal_stretch", "min_principal_stretch"):
                ncell = len(self.cells)
                if self.variant == "half":  # stretch is mirror-invariant: compute on one half
                    half = ncell // 2
                    lam = principal_stretches(self.points, self.cells[:half], self.displacement)
                    lam = np.concatenate([lam, lam], axis=1)
                else:
                    lam = principal_stretches(self.points, self.cells, self.displacement)
                values = lam[..., -1] if color_by.startswith("max") else lam[..., 0]
            else:
                raise ValueError(f"color_by must be one of {sorted(COLOR_BY)} or None")
            self._color_cache[color_by] = values
        return self._color_cache[color_by]

    def jump_labels(self, k: int, phase: str | None = None) -> list[str]:
        """Labels of the jumps that start at state ``k`` (of one phase, if given)."""
        return [
            f"jump start ({j.device} control, {j.phase})"
            for j in self.jumps
            if j.step == k and (phase is None or j.phase == phase)
        ]


def _pillar_geometry(attrs: dict) -> tuple[float, float]:
    length, radius = 5.0, 0.5
    try:
        geometry = json.loads(attrs.get("scene", "{}")).get("geometry", {})
        length = float(geometry.get("H", length))
        radius = 0.5 * float(geometry.get("pillar_diameter", 2.0 * radius))
    except (TypeError, ValueError, AttributeError):
        pass
    return length, radius


def _as_run(out_dir: str | Path | RunData) -> RunData:
    return out_dir if isinstance(out_dir, RunData) else load_run(out_dir)


def load_run(out_dir: str | Path) -> RunData:
    """Read ``fields.nc``, ``results.nc`` and ``summary.json`` of a run directory.

    Args:
        out_dir: The run's ``--out`` directory.

    Returns:
        The mesh (mirrored for a half model), displacements, path quantities and jumps.
    """
    import xarray as xr

    out_dir = Path(out_dir)
    fields = xr.load_dataset(out_dir / "fields.nc", engine="h5netcdf")
    results = xr.load_dataset(out_dir / "results.nc", engine="h5netcdf")
    variant = str(fields.attrs.get("variant", "full"))
    x = fields["coordinates"].values.astype(float)
    c = fields["cells"].values.astype(np.int64)
    u = fields["displacement"].values.astype(float)
    if variant == "half":
        x, c, u = mirror_half(x, c, u)
    volume = fields["cavity_volume"].values.astype(float)
    pressure = fields["pressure_mbar"].values.astype(float)
    n = len(volume)
    tip = np.stack([results[f"pillar_tip_{a}"].values[:n] for a in "xyz"], axis=1)
    tilt = results["tilt_deg"].values[:n].astype(float)
    length, radius = _pillar_geometry(dict(results.attrs))

    jumps: list[Jump] = []
    primary = ""
    summary_path = out_dir / "summary.json"
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
        primary = summary.get("primary_device", "")
        for device, info in (summary.get("devices") or {}).items():
            for j in info.get("jumps") or []:
                pos = j.get("path_position")
                if pos is not None and float(pos).is_integer() and 0 <= int(pos) < n:
                    k = int(pos)
                else:
                    k = int(np.argmin(np.abs(volume - float(j["from_volume"]))))
                jumps.append(Jump(k, device, str(j.get("phase", ""))))
    return RunData(
        out_dir=out_dir,
        variant=variant,
        points=x,
        cells=c,
        displacement=u,
        volume_change=volume - volume[0],
        pressure_mbar=pressure,
        tip=tip,
        tilt_deg=tilt,
        pillar_length=length,
        pillar_radius=radius,
        jumps=jumps,
        primary=primary,
    )


def default_steps(run: RunData, count: int = 6) -> list[int]:
    """About ``count`` evenly spaced states plus the state at each jump start, sorted."""
    even = np.linspace(0, run.n_steps - 1, min(count, run.n_steps)).round().astype(int)
    return sorted({int(k) for k in even} | {j.step for j in run.jumps})


# --------------------------------------------------------------------------------------------
# 3D scene
# --------------------------------------------------------------------------------------------


def _fmt(value: float, digits: int) -> str:
    """Fixed-point text without a negative zero."""
    return f"{round(float(value), digits) + 0.0:.{digits}f}"


def _nice_step(span: float) -> float:
    step = 10.0 ** math.floor(math.log10(max(span, 1e-9) / 5))
    for m in (1, 2, 2.5, 5, 10):
        if span / (m * step) <= 6:
            return m * step
    return 10 * step


def _color_range(values: np.ndarray, color_by: str) -> tuple[float, float, int]:
    """Fixed colour range over all states, rounded outward to a nice step; and label count.

    The range is anchored at the rest value (1 for the stretches, 0 for the displacement) and
    its other end is the ``CLIP_PERCENTILE`` of all values of all states (a few peak cells
    would otherwise squeeze the colours of the rest); values beyond show in the end colour.
    """
    lo = float(np.percentile(values, 100.0 - CLIP_PERCENTILE))
    hi = float(np.percentile(values, CLIP_PERCENTILE))
    if color_by == "max_principal_stretch":
        lo, hi = 1.0, max(hi, 1.0 + 1e-3)
    elif color_by == "min_principal_stretch":
        lo, hi = min(lo, 1.0 - 1e-3), 1.0
    else:
        lo, hi = 0.0, max(hi, 1e-3)
    step = _nice_step(hi - lo)
    lo = math.floor(lo / step + 1e-9) * step
    hi = max(math.ceil(hi / step - 1e-9) * step, lo + step)
    return lo, hi, int(round((hi - lo) / step)) + 1


class _Scene:
    """One off-screen plotter reused for every state (fixed camera, fixed colour range)."""

    def __init__(
        self,
        run: RunData,
        color_by: str | None,
        window_size,
        font_scale: float,
        gradient: bool = True,
        smooth: bool = False,
    ):
        import pyvista as pv

        pv.OFF_SCREEN = True
        self.pv = pv
        self.run = run
        self.color_by = color_by
        self.values = run.color_values(color_by)
        self.clim = None if self.values is None else _color_range(self.values, color_by)
        self.grid = pv.UnstructuredGrid({pv.CellType.TETRA: run.cells}, run.points.copy())
        self.font = font_scale
        self.smooth = smooth
        p = pv.Plotter(off_screen=True, window_size=list(window_size))
        if gradient:
            p.set_background(BACKGROUND[0], top=BACKGROUND[1])
        else:
            p.set_background("white")
        p.enable_anti_aliasing("ssaa")
        p.enable_depth_peeling(number_of_peels=6)
        self.plotter = p

        ghost = self._surface(run.points)
        actor = p.add_mesh(
            ghost, color=GHOST_COLOR, opacity=0.16, specular=0.0, name="ghost", render=False
        )
        # Push the ghost behind coincident parts of the deformed dome (rim, rest state).
        actor.mapper.SetResolveCoincidentTopologyToPolygonOffset()
        actor.mapper.SetRelativeCoincidentTopologyPolygonOffsetParameters(4.0, 40.0)
        trajectory = pv.lines_from_points(run.tip)
        p.add_mesh(
            trajectory,
            color=TRAJECTORY_COLOR,
            line_width=2.5 * max(font_scale, 0.6),
            name="traj",
            render=False,
        )
        legend = "grey: reference shape   red: rigid pillar   dark line: pillar-tip path"
        if self.values is not None:
            kmax = int(np.argmax(self.values.max(axis=1)))
            legend += (
                f"\ncolour range fixed for all states (clipped at the {CLIP_PERCENTILE:g}th "
                f"percentile); min {self.values.min():.3f}, "
                f"max {self.values[kmax].max():.3f} (state {kmax})"
            )
        p.add_text(
            legend,
            position="lower_left",
            font_size=max(int(round(8.5 * self.font)), 7),
            color="#555555",
            name="legend",
            render=False,
        )
        self._set_camera()

    def _surface(self, points: np.ndarray, values: np.ndarray | None = None):
        g = self.grid.copy(deep=False)
        g.points = points
        if values is not None:
            if COLOR_BY[self.color_by][1] == "cell":
                g.cell_data["c"] = values
                if self.smooth:
                    g = g.cell_data_to_point_data()
            else:
                g.point_data["c"] = values
        s = g.extract_surface(pass_pointid=False, pass_cellid=False, algorithm=None)
        return s.compute_normals(
            cell_normals=False, split_vertices=True, feature_angle=45.0, auto_orient_normals=True
        )

    def _pillar(self, k: int):
        base, tip = self.run.pillar_base(k), self.run.tip[k]
        axis = tip - base
        cyl = self.pv.Cylinder(
            center=0.5 * (base + tip),
            direction=axis,
            radius=self.run.pillar_radius,
            height=float(np.linalg.norm(axis)),
            resolution=48,
            capping=True,
        )
        return cyl

    def _set_camera(self):
        """Fixed perspective camera that frames every state's dome and pillar."""
        run = self.run
        pts = [run.points[None] + run.displacement]
        r = run.pillar_radius
        offsets = np.vstack([np.zeros(3), r * np.eye(3), -r * np.eye(3)])
        for k in range(run.n_steps):
            for end in (run.tip[k], run.pillar_base(k)):
                pts.append((end + offsets)[None])
        q_all = np.concatenate([a.reshape(-1, 3) for a in pts])
        az, el = math.radians(AZIMUTH_DEG), math.radians(ELEVATION_DEG)
        d = np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
        right = np.cross(np.array([0.0, 0.0, 1.0]), d)
        right /= np.linalg.norm(right)
        up = np.cross(d, right)
        w, h = self.plotter.window_size
        tv = math.tan(math.radians(VIEW_ANGLE_DEG) / 2)
        th = tv * w / h
        # screen window (normalised device coordinates) left free of labels and scalar bar
        x0, x1, y0, y1 = -0.9, 0.9, -0.62, 0.66
        focus = 0.5 * (q_all.min(axis=0) + q_all.max(axis=0))
        dist = 3.0 * float(np.ptp(q_all, axis=0).max())
        for _ in range(40):
            q = q_all - focus
            depth = dist - q @ d
            sx = (q @ right) / depth / th
            sy = (q @ up) / depth / tv
            scale = max((sx.max() - sx.min()) / (x1 - x0), (sy.max() - sy.min()) / (y1 - y0))
            mx = 0.5 * (sx.max() + sx.min()) - 0.5 * (x0 + x1)
            my = 0.5 * (sy.max() + sy.min()) - 0.5 * (y0 + y1)
            focus = focus + mx * th * dist * right + my * tv * dist * up
            dist *= scale
            if abs(scale - 1) < 1e-4 and abs(mx) < 1e-4 and abs(my) < 1e-4:
                break
        cam = self.plotter.camera
        cam.focal_point = tuple(focus)
        cam.position = tuple(focus + dist * d)
        cam.up = tuple(up)
        cam.view_angle = VIEW_ANGLE_DEG
        depth = dist - (q_all - focus) @ d
        cam.clipping_range = (0.8 * float(depth.min()), 1.25 * float(depth.max()))

    def show_state(self, k: int, phase: str | None = None):
        run, p, f = self.run, self.plotter, self.font
        values = None if self.values is None else self.values[k]
        surf = self._surface(run.deformed(k), values)
        style = {"specular": 0.12, "specular_power": 12, "ambient": 0.18, "diffuse": 0.85}
        if values is None:
            p.add_mesh(surf, color="#6fa8dc", name="dome", render=False, **style)
        else:
            title, _ = COLOR_BY[self.color_by]
            lo, hi, n_labels = self.clim
            p.add_mesh(
                surf,
                scalars="c",
                cmap=CMAP,
                clim=(lo, hi),
                name="dome",
                render=False,
                show_scalar_bar=True,
                scalar_bar_args={
                    "title": title,
                    "vertical": False,
                    "position_x": 0.3,
                    "position_y": 0.035,
                    "width": 0.4,
                    "height": 0.075,
                    "label_font_size": int(round(18 * f)),
                    "n_labels": n_labels,
                    "fmt": "%.2f",
                    "unconstrained_font_size": True,
                    "color": "#222222",
                    "font_family": "arial",
                },
                **style,
            )
            bar = p.scalar_bars[title]
            bar.SetTextPositionToPrecedeScalarBar()
            bar.SetTitle("")
            bar.GetLabelTextProperty().SetFontSize(max(int(round(18 * f)), 8))
            w, h = p.window_size
            self._text(
                title,
                (int(0.29 * w), int(0.035 * h + 0.068 * h)),
                11,
                "#222222",
                "bar_title",
                right=True,
            )
        cyl = self._pillar(k)
        p.add_mesh(
            cyl,
            color=PILLAR_COLOR,
            specular=0.4,
            smooth_shading=True,
            name="pillar",
            render=False,
        )
        head = f"state {k} / {run.n_steps - 1}" + (f"   {phase}" if phase else "")
        body = (
            f"V − V0 = {_fmt(run.volume_change[k], 2)} mm³\n"
            f"p = {_fmt(run.pressure_mbar[k], 2)} mbar\n"
            f"tilt = {_fmt(run.tilt_deg[k], 1)}°"
        )
        w, h = p.window_size
        margin = int(round(18 * f))
        y_body = h - margin - int(round(31 * f))
        self._text(head, (margin, h - margin), 16, "#111111", "head", bold=True)
        self._text(body, (margin, y_body), 12, "#333333", "body")
        self._text(
            "\n".join(run.jump_labels(k, phase)),
            (w - margin, h - margin),
            12,
            JUMP_COLOR,
            "jump",
            right=True,
        )
        p.render()

    def _text(self, text, pos, size, color, name, bold=False, right=False):
        actor = self.plotter.add_text(
            text,
            position=pos,
            font_size=max(int(round(size * self.font)), 5),
            color=color,
            font="arial",
            name=name,
            render=False,
        )
        prop = actor.GetTextProperty()
        prop.SetVerticalJustificationToTop()
        prop.SetBold(bold)
        prop.SetLineSpacing(1.25)
        if right:
            prop.SetJustificationToRight()

    def screenshot(self, path=None):
        """The current image as an (h, w, 3) array, or written to ``path`` as PNG."""
        img = np.asarray(self.plotter.screenshot(None, return_img=True))[..., :3]
        if path is None:
            return img
        from PIL import Image

        Image.fromarray(img).save(path, compress_level=3)
        return None

    def close(self):
        self.plotter.close()


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def render_frames(
    out_dir: str | Path | RunData,
    steps: list[int] | None = None,
    color_by: str | None = "max_principal_stretch",
    window_size: tuple[int, int] = FRAME_SIZE,
    smooth: bool = False,
) -> list[Path]:
    """Write ``frames/frame_XXX.png`` for chosen states of a run.

    Existing frames of other states in ``frames/`` are left alone.

    Args:
        out_dir: The run's directory (with ``fields.nc``, ``results.nc``, ``summary.json``),
            or its :class:`RunData`.
        steps: State indices (0-based); default :func:`default_steps` (6 evenly spaced states
            plus the state at each jump start of every device).
        color_by: ``"max_principal_stretch"``, ``"min_principal_stretch"`` (per cell),
            ``"displacement"`` (magnitude, per vertex) or None (plain colour). The colour range
            is fixed over all states of the run.
        window_size: Image size in pixels (width, height).
        smooth: Show the per-cell field averaged to the vertices (smoother, less exact).

    Returns:
        The paths of the written frames, in state order.
    """
    run = _as_run(out_dir)
    steps = default_steps(run) if steps is None else sorted({int(k) for k in steps})
    if any(k < 0 or k >= run.n_steps for k in steps):
        raise IndexError(f"steps must be in [0, {run.n_steps - 1}]")
    frames = run.out_dir / "frames"
    frames.mkdir(exist_ok=True)
    scene = _Scene(run, color_by, window_size, font_scale=window_size[0] / 1000, smooth=smooth)
    paths = []
    try:
        for k in steps:
            scene.show_state(k)
            path = frames / f"frame_{k:03d}.png"
            scene.screenshot(path)
            paths.append(path)
    finally:
        scene.close()
    return paths


def render_gif(
    out_dir: str | Path | RunData,
    fps: float = 8,
    color_by: str | None = "max_principal_stretch",
    window_size: tuple[int, int] = GIF_SIZE,
    smooth: bool = False,
) -> Path:
    """Write ``cycle.gif``: every state forward (loading), then backward (unloading).

    The GIF has ``2 n - 1`` frames for ``n`` states (the last state once), loops forever,
    has a plain white background and one palette for all frames (no colour flicker).

    Args:
        out_dir: The run's directory, or its :class:`RunData`.
        fps: Frames per second.
        color_by: As in :func:`render_frames`.
        window_size: Image size in pixels (width, height).
        smooth: As in :func:`render_frames`.

    Returns:
        The path of the GIF.
    """
    from PIL import Image

    run = _as_run(out_dir)
    n = run.n_steps
    order = [(k, "loading") for k in range(n)] + [(k, "unloading") for k in range(n - 2, -1, -1)]
    scene = _Scene(
        run, color_by, window_size, font_scale=window_size[0] / 900, gradient=False, smooth=smooth
    )
    images = []
    try:
        for k, phase in order:
            scene.show_state(k, phase)
            images.append(Image.fromarray(scene.screenshot()))
    finally:
        scene.close()
    frames = _quantize(images, scene_cmap=CMAP if color_by else None)
    path = run.out_dir / "cycle.gif"
    frames[0].save(
        path,
        save_all=True,
        append_images=frames[1:],
        duration=int(round(1000 / fps)),
        loop=0,
        optimize=False,
        disposal=1,
    )
    return path


def _quantize(images: list, scene_cmap: str | None) -> list:
    """Quantize RGB frames to one shared palette (no colour flicker between frames).

    The palette holds fixed entries (the colour map, the pillar and label colours) and
    adaptive ones fitted to a sample of the frames (shading, background, text).
    """
    import matplotlib
    from PIL import Image, ImageColor

    fixed = [ImageColor.getrgb(c) for c in (PILLAR_COLOR, JUMP_COLOR, TRAJECTORY_COLOR)]
    fixed += [(0, 0, 0), (255, 255, 255)]
    if scene_cmap is not None:
        rgb = matplotlib.colormaps[scene_cmap](np.linspace(0, 1, 48))[:, :3]
        fixed += [tuple(int(round(255 * v)) for v in c) for c in rgb]
    n_adaptive = 256 - len(fixed)
    sample = images[:: max(1, len(images) // 8)]
    strip = Image.fromarray(np.concatenate([np.asarray(im) for im in sample], axis=0))
    adaptive = strip.quantize(colors=n_adaptive, method=Image.Quantize.MEDIANCUT)
    entries = list(adaptive.getpalette()[: 3 * n_adaptive])
    entries += [v for c in fixed for v in c]
    palette = Image.new("P", (1, 1))
    palette.putpalette(entries + [0] * (768 - len(entries)))
    return [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]


def _section_polygons(run: RunData, k: int) -> list[np.ndarray]:
    """Polygons (x, z) of the cut of the deformed mesh with the plane y = 0."""
    import pyvista as pv

    grid = pv.UnstructuredGrid({pv.CellType.TETRA: run.cells}, run.deformed(k))
    # Just off the plane: vertices exactly on y = 0 would make the cut degenerate.
    eps = 1e-7 * float(np.ptp(run.points, axis=0).max())
    cut = grid.slice(normal=(0.0, 1.0, 0.0), origin=(0.0, eps, 0.0))
    if cut.n_cells == 0:
        return []
    pts = cut.points[:, [0, 2]]
    return [pts[np.asarray(f)] for f in cut.irregular_faces]


def section_steps(run: RunData, count: int = 6) -> list[int]:
    """States of the section plot: ``count`` evenly spaced ones and the primary's jump starts."""
    even = np.linspace(0, run.n_steps - 1, min(count, run.n_steps)).round().astype(int)
    jumps = {j.step for j in run.jumps if j.device == run.primary}
    return sorted({int(k) for k in even} | jumps)


def render_section(out_dir: str | Path | RunData, steps: list[int] | None = None) -> Path:
    """Write ``section.png``: the dome's cut with y = 0 at a few states, with the pillars.

    Args:
        out_dir: The run's directory, or its :class:`RunData`.
        steps: State indices; default :func:`section_steps` (6 evenly spaced states and the
            jump starts of the primary device).

    Returns:
        The path of the PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    run = _as_run(out_dir)
    steps = section_steps(run) if steps is None else sorted({int(k) for k in steps})
    cmap = plt.get_cmap("viridis")
    sections = {k: _section_polygons(run, k) for k in steps}
    xz = np.concatenate(
        [np.concatenate(p) for p in sections.values() if p]
        + [run.tip[:, [0, 2]]]
        + [run.pillar_base(k)[None, [0, 2]] for k in steps]
    )
    span_x, span_z = np.ptp(xz, axis=0) + 0.8
    ax_w = 6.4
    ax_h = float(np.clip(ax_w * span_z / span_x, 2.4, 6.0))
    fig, ax = plt.subplots(figsize=(ax_w + 3.9, ax_h + 1.2))
    ax.plot(run.tip[:, 0], run.tip[:, 2], ":", color="0.45", lw=1.0, label="pillar-tip path")
    for i, k in enumerate(steps):
        color = cmap(0.92 * i / max(len(steps) - 1, 1))
        polys = sections[k]
        ax.add_collection(
            PolyCollection(polys, facecolors=color, edgecolors=color, linewidths=0.3, zorder=3)
        )
        base, tip = run.pillar_base(k), run.tip[k]
        ax.plot(
            [base[0], tip[0]],
            [base[2], tip[2]],
            "-",
            color=color,
            lw=3.0,
            solid_capstyle="round",
            alpha=0.85,
            zorder=4,
        )
        ax.plot(tip[0], tip[2], "o", color=color, ms=4, zorder=5)
        jump = " (jump start)" if any(j.step == k for j in run.jumps) else ""
        ax.plot(
            [],
            [],
            "-",
            color=color,
            lw=3,
            label=f"state {k}: $V - V_0$ = {run.volume_change[k]:.1f} mm$^3$, "
            f"p = {run.pressure_mbar[k]:.2f} mbar{jump}",
        )
    ax.axhline(0.0, color="0.7", lw=0.6, zorder=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title("Section y = 0 (mirror plane): dome and rigid pillar along the path", fontsize=10)
    ax.grid(True, color="0.92", lw=0.6)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    lo, hi = xz.min(axis=0) - 0.4, xz.max(axis=0) + 0.4
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    fig.tight_layout()
    path = run.out_dir / "section.png"
    fig.savefig(path, dpi=150, bbox_inches="tight", pad_inches=0.12)
    plt.close(fig)
    return path


def render_all(out_dir: str | Path) -> list[Path]:
    """Frames, GIF and section of a run with the defaults; returns all written paths."""
    t0 = time.perf_counter()
    run = load_run(out_dir)
    paths = render_frames(run)
    paths.append(render_gif(run))
    paths.append(render_section(run))
    print(f"render_all: {len(paths)} files in {time.perf_counter() - t0:.1f} s")
    return paths


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Render frames, GIF and section of a run.")
    parser.add_argument("out_dir")
    render_all(parser.parse_args().out_dir)

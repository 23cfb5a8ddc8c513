"""Maps and line plots of a sweep, drawn from ``DIR/study.nc`` alone (``workbench post DIR``).

For a two-axis product study (e.g. eccentricity s x thickness t): one heat map per QoI with
contour lines, failed points marked with a red cross, invalid ones (scene rejected, e.g. an
offset too large for the thickness) with a grey dot, points solved by their refined second
attempt (``[study.refine]``) ringed, and the bistable region (pressure-control
snap-back pressure below zero: the everted dome stays everted at zero pressure) outlined; the
compression indicator (the shell's smallest principal stretch, where recorded) with the crease
threshold outlined; then
each QoI against the first axis, one line per value of the second. One-axis and zipped studies,
and product studies with a single-valued axis, get the line plots only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# The map's headline QoIs (if present in study.nc), then any others.
MAP_QOIS = (
    "snap_through_pressure_mbar",
    "snap_back_pressure_mbar",
    "hysteresis_ratio",
    "swept_area_mm2",
    "pressure_control_snap_through_pressure_mbar",
    "pressure_control_snap_back_pressure_mbar",
)
LABELS = {
    "snap_through_pressure_mbar": "snap-through pressure (mbar)",
    "snap_back_pressure_mbar": "snap-back pressure (mbar)",
    "hysteresis_ratio": "hysteresis H = (W_in - W_out) / W_in",
    "swept_area_mm2": "pillar swept area (mm$^2$)",
    "tip_extent_x_mm": "tip extent x (mm)",
    "tip_extent_y_mm": "tip extent z (mm)",
    "W_in_mJ": "W_in (mJ)",
    "W_out_mJ": "W_out (mJ)",
    "min_principal_stretch": "smallest principal stretch of the shell",
}


def _label(var: str) -> str:
    if var.startswith("pressure_control_"):
        return LABELS.get(var.removeprefix("pressure_control_"), var) + ", pressure control"
    return LABELS.get(var, var)


def qoi_variables(ds) -> list[str]:
    """The QoI variables of a study, headline ones first."""
    qois = [v for v in ds.data_vars if "qoi" in ds[v].attrs]
    return [v for v in MAP_QOIS if v in qois] + [v for v in qois if v not in MAP_QOIS]


def _bistable_field(ds):
    for var in ("pressure_control_snap_back_pressure_mbar", "snap_back_pressure_mbar"):
        if var in ds:
            return ds[var]
    return None


def _axis_label(ds, name: str) -> str:
    return f"{ds[name].attrs.get('setting', name)} (mm)"


def _crease_outline(ds, ax, x, y, xname, yname) -> None:
    """The crease threshold of the compression indicator as a dashed red contour."""
    lam = ds["min_principal_stretch"].transpose(yname, xname).values
    level = ds["min_principal_stretch"].attrs.get("crease_stretch")
    if level is None or np.isfinite(lam).sum() < 4 or not np.nanmin(lam) < level < np.nanmax(lam):
        return
    ax.contour(x, y, np.ma.masked_invalid(lam), levels=[level], colors="r", linestyles="--")
    ax.plot([], [], "r--", label=f"smallest stretch {level}: crease threshold")


def heat_map(ds, var: str, path: Path) -> Path:
    """One QoI over the two axes of a product study."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xname, yname = ds[var].dims
    x, y = ds[xname].values, ds[yname].values
    z = ds[var].transpose(yname, xname).values
    status = ds["status"].transpose(yname, xname).values
    fig, ax = plt.subplots(figsize=(6.4, 4.8), constrained_layout=True)
    if np.isfinite(z).any():
        mesh = ax.pcolormesh(x, y, np.ma.masked_invalid(z), shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=_label(var))
        if len(x) >= 2 and len(y) >= 2 and np.isfinite(z).sum() >= 4:
            levels = np.unique(np.nanpercentile(z, [10, 30, 50, 70, 90]))
            if len(levels) >= 2:
                cs = ax.contour(x, y, np.ma.masked_invalid(z), levels=levels, colors="w")
                ax.clabel(cs, fontsize=7, fmt="%.3g")
    bistable = _bistable_field(ds)
    if bistable is not None and len(x) >= 2 and len(y) >= 2:
        b = bistable.transpose(yname, xname).values
        if np.isfinite(b).sum() >= 4 and np.nanmin(b) < 0.0 < np.nanmax(b):
            ax.contour(x, y, np.ma.masked_invalid(b), levels=[0.0], colors="r", linewidths=2)
            ax.plot([], [], "r-", lw=2, label="bistable: snap-back pressure < 0")
    if var == "min_principal_stretch":
        _crease_outline(ds, ax, x, y, xname, yname)
    xx, yy = np.meshgrid(x, y)
    for state, style in (("failed", "rx"), ("invalid", "o"), ("pending", "k+")):
        mask = status == state
        if mask.any():
            kwargs = {"color": "0.6", "ms": 4} if state == "invalid" else {"ms": 9, "mew": 2}
            ax.plot(xx[mask], yy[mask], style, ls="none", label=state, **kwargs)
    if "refined" in ds:  # solved by the second, refined attempt (study.refine)
        mask = ds["refined"].transpose(yname, xname).values == 1
        if mask.any():
            ax.plot(xx[mask], yy[mask], "o", ls="none", mfc="none", mec="k", ms=11, mew=1.5,
                    label="refined (2nd attempt)")  # fmt: skip
    ax.set_xlabel(_axis_label(ds, xname))
    ax.set_ylabel(_axis_label(ds, yname))
    ax.set_title(_label(var))
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def line_plots(ds, var: str, path: Path) -> Path:
    """A QoI against the first axis, one line per value of the second (if any)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4), constrained_layout=True)
    dims = ds[var].dims
    if dims == ("point",):
        xname = next(iter(ds[var].coords))
        order = np.argsort(ds[xname].values)
        ax.plot(ds[xname].values[order], ds[var].values[order], "o-")
    elif len(dims) == 1:
        xname = dims[0]
        ax.plot(ds[xname].values, ds[var].values, "o-")
    else:  # along the first axis with more than one value, a line per value of the other
        xname, yname = dims[:2]
        if ds.sizes[xname] < 2 <= ds.sizes[yname]:
            xname, yname = yname, xname
        for yv in ds[yname].values:
            line = ds[var].sel({yname: yv})
            for extra in dims[2:]:
                line = line.isel({extra: 0})
            ax.plot(ds[xname].values, line.values, "o-", label=f"{yname} = {yv:g}")
        ax.legend(fontsize=8)
    ax.set_xlabel(_axis_label(ds, xname))
    ax.set_ylabel(_label(var))
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_study(folder: str | Path) -> list[Path]:
    """Every figure of a sweep, into ``DIR/figures``; returns their paths."""
    import xarray as xr

    folder = Path(folder)
    figures = folder / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    paths = []
    with xr.open_dataset(folder / "study.nc", engine="h5netcdf") as ds:
        ds = ds.load()
    dims = ds["status"].dims
    # A map needs two axes of at least two values each; a study with a single-valued axis (a
    # column or a row of a map) gets the line plots only.
    two_axes = len(dims) == 2 and "point" not in dims and min(ds.sizes[d] for d in dims) >= 2
    variables = qoi_variables(ds)
    if "min_principal_stretch" in ds and np.isfinite(ds["min_principal_stretch"].values).any():
        variables.append("min_principal_stretch")  # the compression indicator, where recorded
    for var in variables:
        if two_axes:
            paths.append(heat_map(ds, var, figures / f"map_{var}.png"))
        paths.append(line_plots(ds, var, figures / f"lines_{var}.png"))
    return paths

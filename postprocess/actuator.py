"""Plots of an actuator run, from ``results.nc`` and ``summary.json`` alone.

``pv.png``: the traced equilibrium path p(V), each device's loading/unloading with its jumps,
the loop of the primary device shaded. ``trajectory.png``: the pillar tip (x, z) over the
primary device's cycle with the swept area. ``tilt.png``: tilt and flank strains against V.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {"pressure": "C3", "volume": "C0", "gas": "C2"}


def _along(values, positions):
    return np.interp(positions, np.arange(len(values)), values)


def _retrace_breaks(ds, devices: dict) -> list[int]:
    """Records before which the traced path's line breaks (for ``np.insert``).

    An unloading that takes the loading's states (``cycle.retrace``, device method) goes on
    from the last one it took, so the state recorded next is not that state's neighbour on
    the path: the line breaks between two records that no cycle joins. Without a retrace
    the records are the path in order (the path method's unstable stretches included).
    """
    if not any(q.get("retraced_states") for q in devices.values()):
        return []
    joined = set()
    for device in devices:
        for phase in ("loading", "unloading"):
            pos = np.round(ds[f"{device}_{phase}_position"].values).astype(int)
            joined.update(zip(pos[:-1], pos[1:], strict=True))
    n = ds.sizes["step"]
    return [i for i in range(1, n) if (i - 1, i) not in joined and (i, i - 1) not in joined]


def plot_actuator(out: str | Path) -> list[Path]:
    """Write the three figures into ``out``; returns their paths."""
    import xarray as xr

    out = Path(out)
    ds = xr.load_dataset(out / "results.nc", engine="h5netcdf")
    summary = json.loads((out / "summary.json").read_text())
    primary = summary["primary_device"]
    dv = ds["volume_change"].values
    v0 = float(ds.attrs["rest_volume_mm3"])
    p = ds["pressure_mbar"].values
    paths = []

    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    breaks = _retrace_breaks(ds, summary["devices"])

    def along(*per_state):  # the per-state arrays in record order, broken at ``breaks``
        return [np.insert(np.asarray(a, float), breaks, np.nan) for a in per_state]

    ax.plot(*along(dv, p), "-", color="0.55", lw=1.2, label="equilibrium path (traced)")
    ax.plot(dv, p, ".", color="0.55", ms=3)
    for device, q in summary["devices"].items():
        c = COLORS.get(device, "k")
        lv = ds[f"{device}_loading_volume"].values - v0
        lp = ds[f"{device}_loading_pressure"].values / 1e-4
        uv = ds[f"{device}_unloading_volume"].values - v0
        up = ds[f"{device}_unloading_pressure"].values / 1e-4
        if device == primary:
            ax.fill(
                np.concatenate([lv, uv]),
                np.concatenate([lp, up]),
                color=c,
                alpha=0.15,
                label=f"{device} loop, H = {100 * q['hysteresis_ratio']:.1f} %",
            )
        ax.plot(lv, lp, "-", color=c, lw=1.0, alpha=0.8)
        ax.plot(uv, up, "--", color=c, lw=1.0, alpha=0.8)
        for j in q["jumps"]:
            if j["to_volume"] is None:
                continue
            ax.annotate(
                "",
                xy=(j["to_volume"] - v0, j["to_pressure"] / 1e-4),
                xytext=(j["from_volume"] - v0, j["from_pressure"] / 1e-4),
                arrowprops={"arrowstyle": "->", "color": c, "lw": 1.2},
            )
            ax.plot(j["from_volume"] - v0, j["from_pressure"] / 1e-4, "o", color=c, ms=5)
        st = q["snap_through_pressure_mbar"]
        sb = q["snap_back_pressure_mbar"]
        ax.plot(
            [],
            [],
            "-",
            color=c,
            label=f"{device}: snap-through "
            f"{'-' if st is None else f'{st:.1f}'} / snap-back "
            f"{'-' if sb is None else f'{sb:.1f}'} mbar",
        )
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("V - V0 (mm^3)")
    ax.set_ylabel("p (mbar)")
    ax.set_title(
        f"Pressure-volume: {summary['dofs']} dofs, {summary['steps']} states, "
        f"{summary['wall_time_s']:.0f} s",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    paths.append(out / "pv.png")
    fig.savefig(paths[-1], dpi=130)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.6, 5.0))
    x, z = ds["pillar_tip_x"].values, ds["pillar_tip_z"].values
    pos = np.concatenate(
        [ds[f"{primary}_loading_position"].values, ds[f"{primary}_unloading_position"].values]
    )
    lx, lz = _along(x, pos), _along(z, pos)
    ax.fill(
        lx,
        lz,
        color=COLORS.get(primary, "k"),
        alpha=0.2,
        label=f"swept area {summary['devices'][primary]['swept_area_mm2']:.2f} mm^2 ({primary})",
    )
    ax.plot(lx, lz, "-", color=COLORS.get(primary, "k"), lw=1)
    ax.plot(x, z, ".", color="0.4", ms=3, label="equilibrium states")
    ax.plot(x[0], z[0], "ks", label="rest")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("pillar tip x (mm)")
    ax.set_ylabel("pillar tip z (mm)")
    ax.set_title("Pillar-tip trajectory", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=130)
    plt.close(fig)

    compression = summary.get("compression")  # results written before it have none
    fig, axes = plt.subplots(
        3 if compression else 2, 1, figsize=(6.4, 7.6 if compression else 5.6), sharex=True
    )
    a1, a2 = axes[:2]
    a1.plot(*along(dv, ds["tilt_deg"].values), "-o", ms=2)
    a1.axhline(0, color="k", lw=0.5)
    a1.set_ylabel("tilt (deg)")
    a2.plot(*along(dv, ds["flank_strain_shallow"].values), "-", label="shallow flank (x < s/2)")
    a2.plot(*along(dv, ds["flank_strain_steep"].values), "-", label="steep flank (x > s/2)")
    a2.set_ylabel("mean equivalent strain")
    a2.legend(fontsize=7)
    if compression:
        a3 = axes[2]
        a3.plot(*along(dv, ds["min_principal_stretch"].values), "-o", ms=2, label="shell, smallest")
        a3.axhline(
            compression["crease_stretch"],
            color="r",
            lw=0.8,
            ls="--",
            label="crease threshold (plane strain)",
        )
        a3.set_ylabel("min. principal stretch")
        a3.legend(fontsize=7)
    axes[-1].set_xlabel("V - V0 (mm^3)")
    fig.tight_layout()
    paths.append(out / "tilt.png")
    fig.savefig(paths[-1], dpi=130)
    plt.close(fig)
    return paths

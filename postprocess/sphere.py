"""Plot of the thick-sphere verification: p(V) against the exact curve, and the error."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from workbench import exact  # noqa: E402


def plot_sphere(result: dict, path: Path) -> None:
    """Two panels: p/mu against V/V0 (computed points, exact line, maximum) and the error."""
    c = result["case"]
    v0 = 4.0 / 3.0 * np.pi * c["inner_radius"] ** 3
    volume = np.asarray(result["volume"])
    pressure = np.asarray(result["pressure"])
    fine = np.linspace(v0, max(volume.max(), c["volume_ratio"] * v0), 400)
    p_exact = exact.thick_sphere_pressure(fine, c["inner_radius"], c["outer_radius"], c["mu"])
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(6.4, 6.4), sharex=True, height_ratios=[3, 2])
    ax.plot(fine / v0, p_exact / c["mu"], "k-", lw=1, label="exact (incompressible)")
    ax.plot(volume / v0, pressure / c["mu"], "o", ms=4, mfc="none", label=f"{c['control']} control")
    ax.axvline(result["volume_at_maximum_exact"] / v0, color="0.6", ls=":", lw=1)
    ax.plot(
        result["volume_at_maximum_exact"] / v0,
        result["pressure_maximum_exact"] / c["mu"],
        "r*",
        ms=10,
        label="exact pressure maximum",
    )
    for ev in result.get("events", []):
        if ev.get("type") == "jump":
            ax.annotate(
                "",
                xy=(ev["to_volume"] / v0, ev["to_pressure"] / c["mu"]),
                xytext=(ev["from_volume"] / v0, ev["from_pressure"] / c["mu"]),
                arrowprops={"arrowstyle": "->", "color": "C3"},
            )
    ax.set_ylabel("p / mu")
    ax.set_title(
        f"Thick sphere B/A = {c['outer_radius'] / c['inner_radius']:.2f}: {c['formulation']} "
        f"P{c['order']}, h = {c['size']}, {result['dofs']} dofs, "
        f"kappa/mu = {c['kappa_over_mu']:.0e}",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    err = np.abs(np.asarray(result["relative_error"]))
    mask = pressure > 0
    ax_err.semilogy(volume[mask] / v0, err[mask], "o-", ms=3)
    ax_err.axhline(1e-3, color="C3", ls="--", lw=1, label="1e-3")
    ax_err.set_xlabel("V / V0")
    ax_err.set_ylabel("|p - p_exact| / p_exact")
    ax_err.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

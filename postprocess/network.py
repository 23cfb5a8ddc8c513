"""Plots of the robot-network scene (matplotlib, Agg).

Units on the axes: pressures in mbar (1 mbar = 1e-4 MPa), time in drive cycles or ms,
frequency in Hz, volumes in mm^3.

* ``network_pressures.png``: supply, hind and front pressures over the last cycles, per frequency;
* ``network_gait.png``: gait diagram, which group is everted (snapped) against time, per frequency;
* ``network_frequency.png``: delay / phase lag and snap fractions against frequency, cut-off;
* ``network_pv.png``: the groups' p-V paths of one cycle on the law's branches.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

MBAR = 1.0e-4
COLORS = {"supply": "0.6", "hind": "tab:red", "front": "tab:blue"}


def _window(res, net, cycles: int):
    f = res.frequency
    c1 = net.drive.cycles
    c0 = max(c1 - cycles, 0)
    sel = (res.time >= c0 / f - 1e-12) & (res.time <= c1 / f + 1e-12)
    return sel, res.time[sel] * f


def _group_rows(net, res):
    out = []
    for g in ("hind", "front"):
        for m in getattr(net.outputs, g):
            out.append((g, m, res.node_names.index(m)))
    return out


def _label(g: str, m: str) -> str:
    return g if g == m else f"{m} ({g})"


def plot_pressures(path: Path, net, results, summary) -> Path:
    """Pressure traces over the last ``plot_cycles`` cycles, and a zoom on the snap-through."""
    n = len(results)
    fig, axes = plt.subplots(
        n, 2, figsize=(12, 1.9 * n + 0.9), squeeze=False, gridspec_kw={"width_ratios": [1.6, 1]}
    )
    law = next((nd.law for nd in net.nodes if nd.law), None)
    for r, res in enumerate(results):
        ax, az = axes[r]
        sel, x = _window(res, net, net.outputs.plot_cycles)
        ax.plot(x, res.supply[sel] / MBAR, color=COLORS["supply"], lw=1.0, label="supply")
        for g, m, i in _group_rows(net, res):
            ax.plot(x, res.pressure[i, sel] / MBAR, color=COLORS[g], lw=1.4, label=_label(g, m))
        # zoom: the last cycle's snap-through, time relative to the hind group's onset
        f = res.frequency
        c_last = net.drive.cycles - 1
        onsets = [
            e.time
            for e in res.events
            if e.kind == "snap-through onset"
            and e.node in net.outputs.hind
            and e.time >= c_last / f
        ]
        ends = [
            e.time for e in res.events if e.kind == "snap-through complete" and e.time >= c_last / f
        ]
        t_ref = onsets[0] if onsets else (c_last + 0.5) / f
        t_hi = max(ends) if ends else t_ref + 0.2 / f
        span = t_hi - t_ref
        zs = (res.time >= t_ref - 0.25 * span) & (res.time <= t_hi + 0.35 * span)
        tz = 1e3 * (res.time[zs] - t_ref)
        az.plot(tz, res.supply[zs] / MBAR, color=COLORS["supply"], lw=1.0)
        for g, _m, i in _group_rows(net, res):
            az.plot(tz, res.pressure[i, zs] / MBAR, color=COLORS[g], lw=1.4)
        az.set_ylim(-30, 130)
        if law is not None:
            for a in (ax, az):
                for k in range(law.n_branches - 1):
                    a.axhline(law.p_hi[k] / MBAR, color="k", ls="--", lw=0.7)
                for k in range(1, law.n_branches):
                    a.axhline(law.p_lo[k] / MBAR, color="k", ls=":", lw=0.7)
        ax.set_ylabel("p (mbar)")
        ax.set_title(f"{f:g} Hz", fontsize=9, loc="left")
        az.set_title(
            f"{f:g} Hz, zoom on the snap-through (plateau = snapping)", fontsize=9, loc="left"
        )
        for a in (ax, az):
            a.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8, ncol=3)
    axes[-1, 0].set_xlabel("time (drive cycles); dashed: snap-through, dotted: snap-back threshold")
    axes[-1, 1].set_xlabel("time after the hind group's snap-through onset (ms)")
    fig.suptitle("Chamber pressures, sawtooth drive +-600 mbar", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_gait(path: Path, net, results, summary) -> Path:
    """Gait diagram: everted (snapped) state of each group against time, per frequency."""
    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.05 * n + 1.0), sharex=True, squeeze=False)
    for ax, res in zip(axes[:, 0], results, strict=True):
        sel, x = _window(res, net, net.outputs.plot_cycles)
        rows = _group_rows(net, res)
        labels = []
        for r, (g, m, i) in enumerate(rows):
            law = net.nodes[i].law
            top = (law.n_branches - 1) if law else 1
            pos = res.branch_position[i, sel] / max(top, 1)
            mode = res.snap_mode[i, sel]
            y0, y1 = r - 0.38, r + 0.38
            ax.fill_between(
                x, y0, y1, where=(pos >= 0.999) & (mode == 0), color=COLORS[g], step="post", lw=0
            )
            ax.fill_between(
                x, y0, y1, where=mode != 0, color=COLORS[g], alpha=0.35, step="post", lw=0
            )
            ax.plot(x, y0 + (y1 - y0) * pos, color="k", lw=0.6)
            labels.append(m)
        ax.set_yticks(range(len(rows)), labels)
        ax.set_ylim(-0.6, len(rows) - 0.4)
        ax.set_title(f"{res.frequency:g} Hz", fontsize=9, loc="left")
        for c in np.arange(np.round(x[0]), np.round(x[-1]) + 1):
            ax.axvline(c, color="0.7", lw=0.5)
    axes[-1, 0].set_xlabel(
        "time (drive cycles); dark: everted (snapped), light: snapping, line: branch position"
    )
    fig.suptitle("Gait diagram: which group is snapped", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_frequency(path: Path, net, results, summary) -> Path:
    """Delay, phase lag and snap fractions against frequency, with the cut-off."""
    rows = summary["per_frequency"]
    f = np.array([r["frequency_hz"] for r in rows])
    delay = np.array([np.nan if r["delay_s"] is None else 1e3 * r["delay_s"] for r in rows])
    done = np.array(
        [np.nan if r["delay_complete_s"] is None else 1e3 * r["delay_complete_s"] for r in rows]
    )
    phase = np.array([np.nan if r["phase_lag_deg"] is None else r["phase_lag_deg"] for r in rows])
    fig, ((a1, a2), (a3, a4)) = plt.subplots(2, 2, figsize=(12, 7.6))
    a1.plot(f, delay, "o-", color="k", label="onset to onset")
    a1.plot(f, done, "s--", color="0.5", label="completion to completion")
    a1.set_xlabel("frequency (Hz)")
    a1.set_ylabel("hind-to-front snap delay (ms)")
    a1.legend(fontsize=8, loc="upper right")
    a2.plot(f, phase, "o-", color="k", label="snap delay x 360 f")
    pp = [r["pressure_phase_lag_deg"] for r in rows]
    a2.plot(
        f,
        [np.nan if v is None else v for v in pp],
        "s--",
        color="0.5",
        label="pressure fundamental",
    )
    a2.set_xlabel("frequency (Hz)")
    a2.set_ylabel("front phase lag (deg)")
    a2.legend(fontsize=8, loc="upper left")
    for g, style in (
        ("hind", dict(marker="s", ms=9, ls="-", lw=3)),
        ("front", dict(marker="o", ms=5, ls="-", lw=1.5)),
    ):
        fr = [r["snap_fraction"].get(g, np.nan) for r in rows]
        a3.plot(f, fr, color=COLORS[g], label=f"{g} group", **style)
    cut = summary.get("cutoff") or {}
    fc = cut.get("fractions") or {}
    if fc:
        ff = np.array(sorted(float(k) for k in fc))
        a3.plot(
            ff,
            [fc[f"{v:.6g}"] for v in ff],
            "x",
            color=COLORS["front"],
            ms=5,
            label="front (cut-off search)",
        )
    for ax in (a1, a2, a3):
        ax.axvline(7.5, color="tab:green", ls=":", lw=1.0)
        ax.grid(alpha=0.3, which="both")
        ax.set_xscale("log")
    if cut.get("found"):
        for ax in (a1, a2, a3):
            ax.axvline(cut["cutoff_hz"], color=COLORS["front"], ls="--", lw=1.0)
        a3.text(
            cut["cutoff_hz"],
            0.5,
            f" model cut-off\n {cut['cutoff_hz']:.3g} Hz",
            fontsize=8,
            color=COLORS["front"],
        )
    a3.text(7.5, 0.75, " paper: front\n barely actuates\n at 7.5 Hz", fontsize=8, color="tab:green")
    a3.set_xlabel("frequency (Hz)")
    a3.set_ylabel("fraction of cycles with a complete snap")
    a3.set_ylim(-0.05, 1.1)
    a3.legend(fontsize=8, loc="lower left")
    # the cut-off of every sensitivity variant
    variants = [cut] + list(summary.get("sensitivity") or []) if cut else []
    labels = [v.get("label", "?") for v in variants]
    vals = [v["cutoff_hz"] if v.get("found") else np.nan for v in variants]
    if variants:
        yy = np.arange(len(variants))[::-1]
        a4.barh(yy, vals, color=["tab:blue"] + ["0.6"] * (len(variants) - 1))
        for y, v in zip(yy, vals, strict=True):
            if np.isfinite(v):
                a4.text(v, y, f" {v:.3g}", va="center", fontsize=8)
        a4.set_yticks(
            yy, [lab.replace(" on every edge", "\non every edge") for lab in labels], fontsize=8
        )
        a4.axvline(7.5, color="tab:green", ls=":", lw=1.0)
        a4.set_xscale("log")
        a4.set_xlabel("front-group cut-off frequency (Hz)")
        a4.set_title("sensitivity of the cut-off (dotted: 7.5 Hz)", fontsize=9)
        a4.grid(alpha=0.3, which="both", axis="x")
    else:
        a4.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_pv(path: Path, net, results, summary) -> Path:
    """p-V path of one actuator of each group over the last cycle, on the law's branches."""
    groups = _group_rows(net, results[0])
    fig, axes = plt.subplots(1, len(groups), figsize=(4.6 * len(groups), 3.8), squeeze=False)
    cmap = plt.get_cmap("viridis")
    for ax, (g, m, i) in zip(axes[0], groups, strict=True):
        law = net.nodes[i].law
        if law is not None:
            for k, b in enumerate(law.branches):
                pr = np.linspace(max(b.p_min, -0.065), min(b.p_max, 0.065), 400)
                ax.plot(
                    law.volume_array(k, pr),
                    pr / MBAR,
                    color="0.75",
                    lw=4,
                    zorder=1,
                    label="law branches" if k == 0 else None,
                )
        for c, res in enumerate(results):
            sel, _ = _window(res, net, 1)
            color = cmap(c / max(len(results) - 1, 1))
            ax.plot(
                res.volume[i, sel],
                res.pressure[i, sel] / MBAR,
                ".",
                ms=2.5,
                zorder=2,
                color=color,
                label=f"{res.frequency:g} Hz",
            )
        if law is not None and law.n_branches >= 2:
            lv, lp = law.main_loop(400)
            ax.plot(
                lv, lp / MBAR, color="k", lw=0.8, ls="--", zorder=3, label="pressure-control loop"
            )
        ax.set_ylim(-45, 95)
        ax.set_xlabel("cavity volume of one actuator (mm^3)")
        ax.set_ylabel("p (mbar)")
        ax.set_title(f"{_label(g, m)}: samples of the last cycle (snaps are plateaus)", fontsize=9)
        ax.text(
            0.02,
            0.03,
            "zoom: -45..95 mbar (the drive swings +-600)",
            transform=ax.transAxes,
            fontsize=7,
            color="0.4",
        )
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.12, 0.99))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_all(out: Path, net, results, summary) -> list[Path]:
    """Write every network plot into ``out``; returns the paths."""
    out = Path(out)
    return [
        plot_pressures(out / "network_pressures.png", net, results, summary),
        plot_gait(out / "network_gait.png", net, results, summary),
        plot_frequency(out / "network_frequency.png", net, results, summary),
        plot_pv(out / "network_pv.png", net, results, summary),
    ]

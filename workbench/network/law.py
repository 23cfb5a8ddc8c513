"""Hysteretic, branch-switching pressure-volume law of one snapping actuator.

Units: mm, MPa, s (volumes in mm^3, pressures in MPa gauge, 1 mbar = 1e-4 MPa, energies in
mJ = MPa mm^3, masses in tonnes).

A law is an ordered list of *stable branches* under pressure control, each a strictly increasing
table V_k(p) (the cavity volume of ONE actuator against its gauge pressure) valid on
[p_lo(k), p_hi(k)]. Branches are ordered by volume: branch 0 is ``rest`` (dome bulging into its
chamber), the last one is ``everted``; folded paths may have more in between (e.g. the small bump
before the main snap-through). The first branch extends down to -inf and the last up to +inf by
linear extrapolation with the end slope; every other end is a *jump point*:

* snap-through: on branch k at p = p_hi(k) the actuator jumps, at that pressure, to the next
  branch up whose range contains p_hi(k) (for two branches: rest -> everted at ~41 mbar);
* snap-back: on branch k at p = p_lo(k) it jumps, at that pressure, to the next branch down
  (everted -> rest at ~0 mbar).

Inside a branch the volume is a C2 cubic spline of the table when that spline is monotone
(checked interval by interval), else the monotone cubic Hermite (PCHIP) interpolant; either way
dV/dp > 0 and continuous. How the network integrates a jump (a gas-limited transfer at the
threshold pressure) is described in :mod:`workbench.network.simulate`.

File formats (both replaceable by the user):

* CSV, ``#`` comment lines allowed, header either ``branch,pressure,volume`` (a law: rows of one
  branch contiguous, pressure strictly increasing, branches in order of increasing volume) or
  ``pressure,volume`` (a traced equilibrium path, turned into a law by
  :func:`stable_branches_from_path`). ``pressure`` in MPa (gauge), ``volume`` in mm^3 of one
  actuator.
* netCDF (``.nc``, e.g. the FE scene's ``results.nc``): 1-D variables ``pressure`` (MPa) and
  ``cavity_volume`` (mm^3) along the traced path (names settable); treated as a traced path.
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator

from workbench.config import SettingsError


class LawError(SettingsError):
    """A p-V law (file or arrays) is invalid; the message names the file, branch and row."""


@dataclass
class Branch:
    """One stable branch: strictly increasing pressure (MPa) and volume (mm^3) tables."""

    name: str
    pressure: np.ndarray
    volume: np.ndarray
    _x: list[float] = field(init=False, repr=False)
    _c: list[tuple[float, float, float, float]] = field(init=False, repr=False)
    _pp: CubicSpline | PchipInterpolator = field(init=False, repr=False)
    interpolation: str = field(init=False, default="")

    def __post_init__(self) -> None:
        self.pressure = np.asarray(self.pressure, dtype=float)
        self.volume = np.asarray(self.volume, dtype=float)
        self._pp = _monotone_c2_or_pchip(self.pressure, self.volume)
        self.interpolation = "cubic spline" if isinstance(self._pp, CubicSpline) else "pchip"
        self._x = [float(v) for v in self.pressure]
        c = self._pp.c  # shape (4, m-1), highest power first
        self._c = [tuple(float(c[j, i]) for j in range(4)) for i in range(c.shape[1])]
        self.slope_lo = float(self._pp.derivative()(self.pressure[0]))
        self.slope_hi = float(self._pp.derivative()(self.pressure[-1]))

    @property
    def p_min(self) -> float:
        """Lowest tabulated pressure (MPa)."""
        return self._x[0]

    @property
    def p_max(self) -> float:
        """Highest tabulated pressure (MPa)."""
        return self._x[-1]

    def eval(self, p: float) -> tuple[float, float]:
        """Volume (mm^3) and dV/dp (mm^3/MPa) at pressure ``p``; linear outside the table."""
        x = self._x
        if p <= x[0]:
            return float(self.volume[0]) + self.slope_lo * (p - x[0]), self.slope_lo
        if p >= x[-1]:
            return float(self.volume[-1]) + self.slope_hi * (p - x[-1]), self.slope_hi
        i = bisect.bisect_right(x, p) - 1
        c0, c1, c2, c3 = self._c[i]
        d = p - x[i]
        return ((c0 * d + c1) * d + c2) * d + c3, (3.0 * c0 * d + 2.0 * c1) * d + c2

    def volume_array(self, p) -> np.ndarray:
        """Vectorised volume (mm^3) at pressures ``p`` (MPa), linear outside the table."""
        p = np.asarray(p, dtype=float)
        v = self._pp(np.clip(p, self._x[0], self._x[-1]))
        v = np.where(p < self._x[0], self.volume[0] + self.slope_lo * (p - self._x[0]), v)
        v = np.where(p > self._x[-1], self.volume[-1] + self.slope_hi * (p - self._x[-1]), v)
        return v


def _monotone_c2_or_pchip(p: np.ndarray, v: np.ndarray):
    """A C2 cubic spline through (p, V) if its slope is positive everywhere, else PCHIP.

    The C2 spline keeps the integrator's error estimates smooth across table points (a C1
    PCHIP makes the stiff solver shorten its steps at every knot); PCHIP is the monotone
    fallback for tables where the spline would overshoot.
    """
    if len(p) >= 4:
        cs = CubicSpline(p, v, bc_type="not-a-knot", extrapolate=False)
        c, h = cs.c, np.diff(p)
        a3, a2, a1 = 3 * c[0], 2 * c[1], c[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xv = np.where(a3 != 0, -a2 / (2 * a3), 0.0)
        xv = np.clip(np.nan_to_num(xv), 0.0, h)
        slopes = np.minimum(np.minimum(a1, a3 * h * h + a2 * h + a1), a3 * xv * xv + a2 * xv + a1)
        if np.all(slopes > 0):
            return cs
    return PchipInterpolator(p, v, extrapolate=False)


class PVLaw:
    """A hysteretic multi-branch p-V law (see the module docstring).

    Args:
        branches: ``[(name, pressure, volume), ...]`` in order of increasing volume.
        source: Description (file name) used in error messages and outputs.
    """

    def __init__(
        self, branches: list[tuple[str, np.ndarray, np.ndarray]], source: str = "<arrays>"
    ):
        self.source = source
        if not branches:
            raise LawError(f"{source}: the law has no branch")
        self.branches: list[Branch] = []
        for name, p, v in branches:
            p = np.asarray(p, dtype=float)
            v = np.asarray(v, dtype=float)
            _check_branch(source, name, p, v)
            self.branches.append(Branch(name, p, v))
        n = len(self.branches)
        self.names = [b.name for b in self.branches]
        if len(set(self.names)) != n:
            raise LawError(f"{source}: branch names must be unique, got {self.names}")
        inf = math.inf
        self.p_lo = [-inf] + [b.p_min for b in self.branches[1:]]
        self.p_hi = [b.p_max for b in self.branches[:-1]] + [inf]
        self.up_target: list[int | None] = [None] * n
        self.down_target: list[int | None] = [None] * n
        for k in range(n - 1):
            p = self.p_hi[k]
            j = next((j for j in range(k + 1, n) if self.p_lo[j] <= p <= self.p_hi[j]), None)
            if j is None:
                raise LawError(
                    f"{source}: branch {self.names[k]!r} ends at p = {p:.6g} MPa (snap-through), "
                    "but no branch of larger volume is defined at that pressure"
                )
            self._check_jump(k, j, p, "snap-through")
            self.up_target[k] = j
        for k in range(1, n):
            p = self.p_lo[k]
            j = next((j for j in range(k - 1, -1, -1) if self.p_lo[j] <= p <= self.p_hi[j]), None)
            if j is None:
                raise LawError(
                    f"{source}: branch {self.names[k]!r} starts at p = {p:.6g} MPa (snap-back), "
                    "but no branch of smaller volume is defined at that pressure"
                )
            self._check_jump(j, k, p, "snap-back")
            self.down_target[k] = j

    def _check_jump(self, lower: int, upper: int, p: float, what: str) -> None:
        v_lo = self.volume(lower, p)
        v_hi = self.volume(upper, p)
        if not v_hi > v_lo:
            raise LawError(
                f"{self.source}: {what} at p = {p:.6g} MPa between branches "
                f"{self.names[lower]!r} (V = {v_lo:.6g}) and {self.names[upper]!r} "
                f"(V = {v_hi:.6g}): the branches must be ordered by increasing volume"
            )

    @property
    def n_branches(self) -> int:
        """Number of stable branches."""
        return len(self.branches)

    def volume(self, k: int, p: float) -> float:
        """Cavity volume (mm^3) of one actuator on branch ``k`` at gauge pressure ``p`` (MPa)."""
        return self.branches[k].eval(p)[0]

    def eval(self, k: int, p: float) -> tuple[float, float]:
        """Volume (mm^3) and compliance dV/dp (mm^3/MPa) on branch ``k`` at ``p`` (MPa)."""
        return self.branches[k].eval(p)

    def volume_array(self, k: int, p) -> np.ndarray:
        """Vectorised :meth:`volume`."""
        return self.branches[k].volume_array(p)

    def scaled(self, volume_scale: float = 1.0, volume_offset: float = 0.0) -> PVLaw:
        """A copy with V -> volume_scale * V + volume_offset (e.g. add the support chamber)."""
        return PVLaw(
            [(b.name, b.pressure, volume_scale * b.volume + volume_offset) for b in self.branches],
            source=self.source,
        )

    def thresholds(self) -> dict[str, dict[str, float | None]]:
        """Jump pressures (MPa) per branch: ``{name: {"snap_back": .., "snap_through": ..}}``."""
        out = {}
        for k, name in enumerate(self.names):
            lo, hi = self.p_lo[k], self.p_hi[k]
            out[name] = {
                "snap_back": None if math.isinf(lo) else lo,
                "snap_through": None if math.isinf(hi) else hi,
            }
        return out

    def main_loop(self, n: int = 4001) -> tuple[np.ndarray, np.ndarray]:
        """Closed pressure-control loop between the first and last branch (V, p polygon).

        Up the rest branch from the everted branch's snap-back pressure to the rest branch's
        snap-through pressure, across at that pressure, down the everted branch, across back.
        Only meaningful for two-branch laws (returned for the first and last branch otherwise).
        """
        last = self.n_branches - 1
        p_back, p_thr = self.p_lo[last], self.p_hi[0]
        p = np.linspace(p_back, p_thr, n)
        v_up = self.volume_array(0, p)
        v_dn = self.volume_array(last, p[::-1])
        return np.concatenate([v_up, v_dn]), np.concatenate([p, p[::-1]])

    def to_dict(self) -> dict:
        """JSON-friendly description (thresholds, table sizes, source)."""
        return {
            "source": self.source,
            "branches": self.names,
            "thresholds_MPa": self.thresholds(),
            "points": {b.name: len(b.pressure) for b in self.branches},
        }


def _check_branch(source: str, name: str, p: np.ndarray, v: np.ndarray) -> None:
    where = f"{source}: branch {name!r}"
    if p.ndim != 1 or p.shape != v.shape:
        raise LawError(f"{where}: pressure and volume must be 1-D arrays of the same length")
    if len(p) < 2:
        raise LawError(f"{where}: needs at least 2 points, got {len(p)}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise LawError(f"{where}: non-finite pressure or volume")
    dp = np.diff(p)
    if np.any(dp <= 0):
        i = int(np.argmax(dp <= 0)) + 1
        raise LawError(
            f"{where}: pressure must be strictly increasing, but point {i} "
            f"(p = {p[i]:.6g}) does not exceed point {i - 1} (p = {p[i - 1]:.6g})"
        )
    dv = np.diff(v)
    if np.any(dv <= 0):
        i = int(np.argmax(dv <= 0)) + 1
        raise LawError(
            f"{where}: volume must increase monotonically with pressure (a stable branch under "
            f"pressure control), but at point {i} (p = {p[i]:.6g} MPa) V = {v[i]:.6g} mm^3 "
            f"does not exceed V = {v[i - 1]:.6g} of point {i - 1}"
        )
    if np.any(v < 0):
        raise LawError(f"{where}: negative volume (shift the table with law.volume_offset)")


def stable_branches_from_path(
    pressure, volume, fold_tolerance: float = 0.0, min_points: int = 2
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stable branches under pressure control of a traced equilibrium path (p_i, V_i).

    The path is cut at its pressure limit points (where p reverses, by more than
    ``fold_tolerance`` MPa, to ignore noise) and at its volume limit points; the pieces along
    which both p and V increase are stable under pressure control (positive compliance, on the
    loading side of every fold) and are returned in path order. Pieces with fewer than
    ``min_points`` points are dropped. With ``fold_tolerance > 0`` the points of an ascending
    piece that do not advance both p and V (noise) are dropped instead of splitting it.

    The path is assumed traced by continuation from the unloaded state with increasing pressure
    (as the FE scene does); a path whose first piece descends is read backwards (traced from
    the loaded end). Descending pieces lie between an odd number of pressure folds and are
    unstable under pressure control even where V also decreases (past a volume fold), so only
    ascending ones are kept.

    Args:
        pressure: Gauge pressures along the path (MPa).
        volume: Cavity volumes along the path (mm^3).
        fold_tolerance: Smallest pressure reversal (MPa) counted as a limit point.
        min_points: Smallest number of points kept as a branch.

    Returns:
        A list of ``(p, V)`` arrays, each strictly increasing in both.
    """
    p = np.asarray(pressure, dtype=float).ravel()
    v = np.asarray(volume, dtype=float).ravel()
    if p.shape != v.shape or p.size < 2:
        raise LawError("traced path: pressure and volume must be 1-D of equal length >= 2")
    ok = np.isfinite(p) & np.isfinite(v)
    p, v = p[ok], v[ok]
    keep = np.concatenate([[True], (np.diff(p) != 0) | (np.diff(v) != 0)])
    p, v = p[keep], v[keep]
    # pressure limit points, with a reversal tolerance (zig-zag turning points)
    turns = [0]
    direction = 0  # +1 rising, -1 falling, 0 not yet known
    i_ext = 0  # running extremum since the last turn
    for i in range(1, len(p)):
        if direction == 0:
            if abs(p[i] - p[0]) > fold_tolerance:
                direction = 1 if p[i] > p[0] else -1
                i_ext = i
        elif direction == 1:
            if p[i] >= p[i_ext]:
                i_ext = i
            elif p[i_ext] - p[i] > fold_tolerance:
                turns.append(i_ext)
                direction, i_ext = -1, i
        else:
            if p[i] <= p[i_ext]:
                i_ext = i
            elif p[i] - p[i_ext] > fold_tolerance:
                turns.append(i_ext)
                direction, i_ext = 1, i
    turns.append(len(p) - 1)
    if len(turns) > 1 and p[turns[1]] < p[turns[0]]:
        # traced from the loaded end (first piece descending): read it backwards
        p, v = p[::-1], v[::-1]
        turns = [len(p) - 1 - i for i in reversed(turns)]
    branches = []
    for a, b in zip(turns[:-1], turns[1:], strict=True):
        if p[b] <= p[a]:
            continue  # a descending piece: unstable under pressure control
        seg_p, seg_v = p[a : b + 1], v[a : b + 1]
        if fold_tolerance > 0:
            # noisy path: drop the points that do not advance both p and V (running maximum)
            sel = [0]
            for i in range(1, len(seg_p)):
                if seg_p[i] > seg_p[sel[-1]] and seg_v[i] > seg_v[sel[-1]]:
                    sel.append(i)
            seg_p, seg_v = seg_p[sel], seg_v[sel]
        # within an ascending piece keep the runs where both p and V strictly increase
        good = (np.diff(seg_p) > 0) & (np.diff(seg_v) > 0)
        start = None
        for i, g in enumerate(list(good) + [False]):
            if g and start is None:
                start = i
            elif not g and start is not None:
                if i + 1 - start >= min_points:
                    branches.append((seg_p[start : i + 1].copy(), seg_v[start : i + 1].copy()))
                start = None
    return branches


def law_from_path(
    pressure,
    volume,
    source: str = "<traced path>",
    fold_tolerance: float = 0.0,
    min_points: int = 2,
) -> PVLaw:
    """Build a :class:`PVLaw` from a traced path (see :func:`stable_branches_from_path`).

    The first stable piece is named ``rest``, the last ``everted``, those between ``b1``, ``b2``...
    """
    pieces = stable_branches_from_path(pressure, volume, fold_tolerance, min_points)
    if not pieces:
        raise LawError(f"{source}: the traced path has no stable (p and V increasing) piece")
    n = len(pieces)
    names = ["rest"] if n == 1 else ["rest"] + [f"b{i}" for i in range(1, n - 1)] + ["everted"]
    return PVLaw([(nm, pp, vv) for nm, (pp, vv) in zip(names, pieces, strict=True)], source=source)


def read_law_csv(path: str | Path, fold_tolerance: float = 0.0) -> PVLaw:
    """Read a law (``branch,pressure,volume``) or a traced path (``pressure,volume``) CSV."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError as exc:
        raise LawError(f"law file not found: {path}") from exc
    rows = [
        (n + 1, ln) for n, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not rows:
        raise LawError(f"{path}: empty law file")
    header = [h.strip().lower() for h in next(csv.reader([rows[0][1]]))]
    data = rows[1:]
    if header == ["pressure", "volume"]:
        p, v = [], []
        for lineno, ln in data:
            vals = next(csv.reader([ln]))
            try:
                p.append(float(vals[0]))
                v.append(float(vals[1]))
            except (ValueError, IndexError) as exc:
                raise LawError(f"{path}:{lineno}: expected two numbers, got {ln!r}") from exc
        return law_from_path(p, v, source=str(path), fold_tolerance=fold_tolerance)
    if header != ["branch", "pressure", "volume"]:
        raise LawError(
            f"{path}: header must be 'branch,pressure,volume' (a law) or 'pressure,volume' "
            f"(a traced path), got {','.join(header)!r}"
        )
    order: list[str] = []
    table: dict[str, tuple[list[float], list[float]]] = {}
    for lineno, ln in data:
        vals = [s.strip() for s in next(csv.reader([ln]))]
        if len(vals) != 3:
            raise LawError(f"{path}:{lineno}: expected 3 columns, got {ln!r}")
        name = vals[0]
        try:
            pv, vv = float(vals[1]), float(vals[2])
        except ValueError as exc:
            raise LawError(f"{path}:{lineno}: pressure and volume must be numbers: {ln!r}") from exc
        if name not in table:
            order.append(name)
            table[name] = ([], [])
        elif order[-1] != name:
            raise LawError(f"{path}:{lineno}: rows of branch {name!r} must be contiguous")
        table[name][0].append(pv)
        table[name][1].append(vv)
    return PVLaw(
        [(n, np.array(table[n][0]), np.array(table[n][1])) for n in order], source=str(path)
    )


def read_law_netcdf(
    path: str | Path,
    pressure_var: str = "pressure",
    volume_var: str = "cavity_volume",
    fold_tolerance: float = 0.0,
) -> PVLaw:
    """Build a law from a traced path in a netCDF file (e.g. the FE scene's ``results.nc``)."""
    import xarray as xr

    path = Path(path)
    if not path.exists():
        raise LawError(f"law file not found: {path}")
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        for var in (pressure_var, volume_var):
            if var not in ds:
                raise LawError(f"{path}: no variable {var!r}; variables: {sorted(ds.data_vars)}")
        p = np.asarray(ds[pressure_var].values, dtype=float).ravel()
        v = np.asarray(ds[volume_var].values, dtype=float).ravel()
    return law_from_path(p, v, source=str(path), fold_tolerance=fold_tolerance)


def read_law(path: str | Path, **kwargs) -> PVLaw:
    """Read a law from ``.csv`` or ``.nc`` (see the module docstring)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return read_law_csv(path, fold_tolerance=kwargs.get("fold_tolerance", 0.0))
    if path.suffix.lower() in (".nc", ".nc4", ".h5"):
        return read_law_netcdf(path, **kwargs)
    raise LawError(f"{path}: law files must be .csv or .nc, got {path.suffix!r}")


def linear_law(v0: float, compliance: float, source: str = "linear") -> PVLaw:
    """A single non-snapping branch V = v0 + compliance * p (exact linear capacitor tests)."""
    if compliance <= 0:
        raise LawError(f"{source}: compliance must be > 0, got {compliance}")
    p = np.array([0.0, 1.0e-3])  # two points define the line; it is extrapolated linearly
    return PVLaw([("rest", p, v0 + compliance * p)], source=source)


def write_law_csv(law: PVLaw, path: str | Path, header_comment: str = "") -> None:
    """Write ``law`` as a ``branch,pressure,volume`` CSV with an optional ``#`` comment block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for line in header_comment.strip("\n").splitlines():
            f.write(f"# {line}".rstrip() + "\n")
        f.write("branch,pressure,volume\n")
        for b in law.branches:
            for p, v in zip(b.pressure, b.volume, strict=True):
                f.write(f"{b.name},{p:.10e},{v:.10e}\n")

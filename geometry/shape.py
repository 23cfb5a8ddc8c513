r"""Exact mid-surface of the eccentric dome as a rational Bezier patch, and derived values.

Pure numpy (no gmsh): used for validation before any gmsh call, for the reference values
(material volume, cavity volume, areas) by high-order quadrature of the exact offset surfaces,
and by the gmsh builder for the control net.

Mid-surface (upper half y >= 0; the lower half is its mirror image in y = 0)::

    X(u, v) = sum_ij Bn_i(u) B3_j(v) w_ij P_ij / sum_ij Bn_i(u) B3_j(v) w_ij,   u, v in [0, 1]

with Bernstein polynomials Bn (degree n = 2 or 3, meridian direction u: 0 = tip, 1 = base
circle) and B3 (degree 3, hoop direction v: 0 = +x side, 1 = -x side). The hoop direction uses
the exact rational cubic semicircle (control points (1,0), (1,2), (-1,2), (-1,0), weights 1,
1/3, 1/3, 1), scaled by a radius rho_i and shifted by a centre c_i along x, so every u-row is
an exact half circle and the patch is a one-parameter family of horizontal circles (centre
c(u), radius rho(u), height z(u): rational functions with the row weights). The circles are
nested when the control values rho_i + c_i and rho_i - c_i are non-decreasing in i (then so
are rho(u) +- c(u), by the variation-diminishing property of rational Bezier curves with
positive weights): the mid-surface is a graph over the plane and never folds over.

Flank rule (both profiles): a flank of horizontal run l and drop h, tangent to the horizontal
at its lower end, is the conic with shoulder run lambda = kappa(l) l and weight w:

    l >= h : circular arc:  kappa = (l^2 + h^2) / (2 l^2),  w = l / sqrt(l^2 + h^2)
             (radius (l^2 + h^2) / (2 h), base angle 2 atan(h / l) <= 90 deg)
    l <  h : vertical base tangent: kappa = 1, w = sqrt(h / (2 l))
             (the weight that roughly maximises the smallest radius of curvature, which is
             then >= 0.49 l for any l / h)

Profile ``"tangent_torus"`` (degree 2 x 3)::

    row 0 (tip edge)  : centre (s, 0, -h), radius a = d/2, weight 1
    row 1 (shoulder)  : centre (c1, 0, -h), radius rho1, weight w
    row 2 (base)      : centre (0, 0, 0),  radius R = D/2, weight 1

Row 1 lies in the tip plane z = -h, so the shell is tangent to the flat tip disc along the
whole tip edge. In y = 0 the flanks run l+ = R - a - s (steep, +x) and l- = R - a + s
(shallow, -x); lambda+- from the flank rule fix c1 and rho1 (c1 + rho1 = s + a + lambda+,
c1 - rho1 = s - a - lambda-); w is the weight of the steeper flank. For s = 0 and l >= h it is
exactly a torus patch (circular meridian of radius (l^2 + h^2)/(2h), centred at (a, r - h)),
for which closed forms exist (:func:`concentric_bowl_volume`).

Profile ``"cap"`` (degree 3 x 3): the same rule with a = 0 (runs l+- = R -+ s), giving the
degree-2 rows (s, 0, -h, 1), (c1, rho1, -h, w), (0, R, 0, 1) -- row 0 a degenerate circle
(radius 0) at the apex -- which is then degree-elevated to 3 with one change::

    row 0 (apex)      : centre s,                 radius 0,                         z = -h,
                        weight 1
    row 1             : centre s,                 radius 2 w lambda_st / (1 + 2 w), z = -h,
                        weight (1 + 2 w) / 3
    row 2             : centre 2 w c1 / (1 + 2 w), radius (2 w rho1 + R) / (1 + 2 w),
                        z = -2 w h / (1 + 2 w),    weight (1 + 2 w) / 3
    row 3 (base)      : centre 0,                 radius R,                         z = 0,
                        weight 1

(lambda_st: the steeper flank's shoulder run). Exact elevation would put row 1's centre at
(s + 2 w c1)/(1 + 2 w); moving it onto the tip axis keeps the steep flank's profile in y = 0
unchanged (its control values c + rho are the elevated ones) and makes c(u) - s = O(u^2),
so the sections near the apex are concentric to first order: the apex (s, 0, -h) is an
umbilic with a horizontal tangent plane and the surface is curvature-continuous (C2) there;
everywhere else it is a regular rational patch (analytic). The shallow flank's first control
leg is shortened to the steep one's (so both have the same curvature at the apex). For s = 0
(and h <= R) the rows are the exact degree elevation of the circular arc of radius
R_s = (R^2 + h^2) / (2 h) through the base circle and the apex: the mid-surface is exactly
the spherical cap, with closed forms (:func:`concentric_cap_bowl_volume` and friends). The
tip region (cut by the cylinder r = a about the tip axis, in the gmsh builder) is the cap's
central part; it is curved, not flat.

Offsets: with N the unit normal pointing to the convex (lower, wetted, chamber) side, the
wetted surface is X + (t/2) N, the outer (upper, concave, atmosphere) surface is X - (t/2) N,
both trimmed by the clamp plane z = 0 (the offsets are continued analytically past u = 1).
At the cap's apex (u = 0, a pole of the parametrisation) N = (0, 0, -1).

No-fold margins (|s| <= (D - d)/2 - 2 t for both profiles): the concave-side offset (at t/2)
keeps a radius of curvature >= t/2 if the mid-surface's smallest radius is >= t. Torus: the
steep flank's smallest radius is about min(r_arc, 0.49 l+) with l+ = R - a - |s|, so
l+ >= 2 t. Cap: the steep flank runs l+ = R - |s| > R - a - |s|, so its radius (>= 0.49 l+)
is never the binding limit; the binding one is that the tip cylinder r = a must cut the steep
flank clear of the clamp: the horizontal run of the flank between the tip edge and the base
circle, R - a - |s|, must be >= 2 t (the outer face meets the clamp plane at radius >= R - t/2,
so the tip cut stays >= 1.5 t inside it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_E = np.array([(1.0, 0.0), (1.0, 2.0), (-1.0, 2.0), (-1.0, 0.0)])
_OM = np.array([1.0, 1.0 / 3.0, 1.0 / 3.0, 1.0])


def flank_rule(run: float, h: float) -> tuple[float, float]:
    """Shoulder fraction ``kappa`` and weight ``w`` of a flank with horizontal run and drop h."""
    if run >= h:
        return (run * run + h * h) / (2.0 * run * run), run / math.hypot(run, h)
    return 1.0, math.sqrt(h / (2.0 * run))


PROFILES = ("cap", "tangent_torus")
"""Mid-surface profiles: ``"cap"`` (spherical-cap-like, the default) and ``"tangent_torus"``
(tangent to a flat tip disc)."""


@dataclass(frozen=True)
class MidSurface:
    """The mid-surface patch (upper half, y >= 0) of an eccentric dome.

    Args:
        R: Base circle radius D/2.
        a: Tip radius d/2 (the tip edge of the torus profile; the tip region's radius of the
            cap, where it does not enter the mid-surface).
        h: Depth of the apex / tip plane below the base plane.
        s: Offset of the tip centre along +x.
        profile: ``"tangent_torus"`` or ``"cap"`` (see the module docstring).
    """

    R: float
    a: float
    h: float
    s: float
    profile: str = "cap"

    @property
    def degree_u(self) -> int:
        """Degree in the meridian direction u (2 for the torus, 3 for the cap)."""
        return len(self.rows) - 1

    @property
    def rows(self) -> list[tuple[float, float, float, float]]:
        """Per u-row (centre x, radius, z, weight)."""
        R, h, s = self.R, self.h, self.s
        a = self.a if self.profile == "tangent_torus" else 0.0
        lp, lm = R - a - s, R - a + s
        kp, wp = flank_rule(lp, h)
        km, wm = flank_rule(lm, h)
        lam_p, lam_m = kp * lp, km * lm
        rho1 = 0.5 * (lam_p + lam_m + 2.0 * a)
        c1 = 0.5 * (lam_p - lam_m + 2.0 * s)
        w = wp if lp <= lm else wm
        if self.profile == "tangent_torus":
            return [(s, a, -h, 1.0), (c1, rho1, -h, w), (0.0, R, 0.0, 1.0)]
        if self.profile != "cap":
            raise ValueError(f"unknown profile {self.profile!r}")
        # degree elevation 2 -> 3 of (s, 0, -h, 1), (c1, rho1, -h, w), (0, R, 0, 1), with
        # row 1's centre moved onto the tip axis (C2 umbilic apex), keeping the steep leg
        q = 1.0 + 2.0 * w
        leg = 2.0 * w * min(lam_p, lam_m) / q
        return [
            (s, 0.0, -h, 1.0),
            (s, leg, -h, q / 3.0),
            (2.0 * w * c1 / q, (2.0 * w * rho1 + R) / q, -2.0 * w * h / q, q / 3.0),
            (0.0, R, 0.0, 1.0),
        ]

    def control_net(self, u_end: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Control points ``P[i, j, :]``, weights ``w[i, j]`` (i: u-row 0..n, j: v-col 0..3).

        With ``u_end`` != 1, the net of the same (analytically continued) surface over
        u in [0, u_end], reparametrised to [0, 1] (:meth:`rows_until`).
        """
        rows = self.rows if u_end == 1.0 else self.rows_until(u_end)
        P = np.stack([np.c_[c + r * _E[:, 0], r * _E[:, 1], np.full(4, z)] for c, r, z, _ in rows])
        w = np.stack([ww * _OM for *_, ww in rows])
        return P, w

    def rows_until(self, u_end: float) -> list[tuple[float, float, float, float]]:
        """Rows of the surface restricted (or continued) to u in [0, u_end], as [0, 1].

        De Casteljau subdivision of the rows in homogeneous form (w c, w rho, w z, w): the
        hoop structure is linear in them, so the result is again a family of circles.
        """
        H = np.array([(w * c, w * r, w * z, w) for c, r, z, w in self.rows])
        out = [H[0]]
        for _ in range(len(H) - 1):
            H = (1.0 - u_end) * H[:-1] + u_end * H[1:]
            out.append(H[0])
        if min(h[3] for h in out) <= 0.0:
            raise ValueError(f"continuation to u = {u_end} gives non-positive weights")
        return [tuple(float(x) for x in (*(h[:3] / h[3]), h[3])) for h in out]

    def height_parameter(self, z: float) -> float:
        """U > 0 where the mid-surface (every row a horizontal circle) is at height z (Newton)."""
        u = 1.0
        for _ in range(60):
            eps = 1e-30
            zu = self.point(u + 1j * eps, 0.0)[..., 2]
            du = -(float(np.real(zu)) - z) / (float(np.imag(zu)) / eps)
            u += du
            if abs(du) < 1e-15:
                break
        return u

    # -- evaluation (complex-safe, so complex-step differentiation works) ---------------
    def _homog(self, u, v, du: int = 0, dv: int = 0):
        P, w = self.control_net()
        Pw = np.concatenate([P * w[..., None], w[..., None]], axis=-1)  # (n + 1, 4, 4)
        bu = _bern(P.shape[0] - 1, u, du)
        bv = _bern(3, v, dv)
        return np.einsum("...i,...j,ijk->...k", bu, bv, Pw)

    def point(self, u, v):
        """X(u, v) (u may exceed 1: analytic continuation past the base)."""
        H = self._homog(u, v)
        return H[..., :3] / H[..., 3:]

    def first_derivatives(self, u, v):
        """(X, X_u, X_v)."""
        H = self._homog(u, v)
        Hu = self._homog(u, v, 1, 0)
        Hv = self._homog(u, v, 0, 1)
        W = H[..., 3:]
        X = H[..., :3] / W
        Xu = (Hu[..., :3] - X * Hu[..., 3:]) / W
        Xv = (Hv[..., :3] - X * Hv[..., 3:]) / W
        return X, Xu, Xv

    def normal(self, u, v):
        """Unit normal pointing to the convex (lower, wetted) side ((0, 0, -1) at the apex)."""
        _, Xu, Xv = self.first_derivatives(u, v)
        n = -np.cross(Xu, Xv)
        nn = np.sqrt(np.sum(n * n, axis=-1))[..., None]
        # the cap's apex (u = 0, X_v = 0 up to round-off): the tangent plane is horizontal
        pole = np.abs(np.real(nn)) <= 1e-10 * np.real(np.sum(Xu * Xu, axis=-1))[..., None]
        if np.any(pole):
            n = np.where(pole, np.array([0.0, 0.0, -1.0]), n)
            nn = np.where(pole, 1.0, nn)
        return n / nn

    def offset_point(self, u, v, e: float):
        """X + e N: e > 0 towards the wetted side, e < 0 towards the outer side."""
        return self.point(u, v) + e * self.normal(u, v)

    def offset_derivatives(self, u, v, e: float, eps: float = 1e-30):
        """(Y, Y_u, Y_v) of the offset surface Y = X + e N, by complex-step differentiation."""
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        Y = self.offset_point(u, v, e)
        Yu = np.imag(self.offset_point(u + 1j * eps, v, e)) / eps
        Yv = np.imag(self.offset_point(u, v + 1j * eps, e)) / eps
        return Y, Yu, Yv

    def top_parameter(self, v, e: float) -> np.ndarray:
        """U where the offset surface at distance e crosses the clamp plane z = 0 (Newton)."""
        v = np.asarray(v, dtype=float)
        u = np.ones_like(v)
        for _ in range(50):
            Y, Yu, _ = self.offset_derivatives(u, v, e)
            du = -Y[..., 2] / Yu[..., 2]
            u = u + du
            if np.max(np.abs(du)) < 1e-15:
                break
        return u

    def radius_parameter(self, v, e: float, r: float) -> np.ndarray:
        """U where the offset surface at distance e is at distance r from the tip axis.

        For the cap (apex at u = 0 on the axis; the distance grows along every v-line):
        bisection to 1e-3, then Newton.
        """
        v = np.asarray(v, dtype=float)
        s = self.s

        def dist(u):
            Y = self.offset_point(u, v, e)
            return np.hypot(Y[..., 0] - s, Y[..., 1]) - r

        lo, hi = np.zeros_like(v), np.ones_like(v)
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            inside = dist(mid) < 0.0
            lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
        u = 0.5 * (lo + hi)
        for _ in range(50):
            Y, Yu, _ = self.offset_derivatives(u, v, e)
            dx, dy = Y[..., 0] - s, Y[..., 1]
            rr = np.hypot(dx, dy)
            du = -(rr - r) / ((dx * Yu[..., 0] + dy * Yu[..., 1]) / rr)
            u = u + du
            if np.max(np.abs(du)) < 1e-15:
                break
        return u

    def tip_edge_slope(self, u, v) -> np.ndarray:
        """du/dv along a curve of constant distance from the tip axis on the mid-surface."""
        X, X_u, X_v = self.first_derivatives(u, v)
        dx, dy = X[..., 0] - self.s, X[..., 1]
        rho_u = dx * X_u[..., 0] + dy * X_u[..., 1]
        rho_v = dx * X_v[..., 0] + dy * X_v[..., 1]
        return -rho_v / rho_u

    def _curvatures(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Gaussian and mean curvature (K, H) on an n x n parameter grid."""
        u = np.linspace(0.0, 1.0, n)
        if self.profile == "cap":
            u[0] = 1e-4  # the apex is a pole of the parametrisation (C2 there: sample next to it)
        U, V = np.meshgrid(u, np.linspace(0.0, 1.0, n), indexing="ij")
        eps = 1e-30
        _, Xu, Xv = self.first_derivatives(U, V)
        Xuu = np.imag(self.first_derivatives(U + 1j * eps, V)[1]) / eps
        Xuv = np.imag(self.first_derivatives(U, V + 1j * eps)[1]) / eps
        Xvv = np.imag(self.first_derivatives(U, V + 1j * eps)[2]) / eps
        N = self.normal(U, V)
        E_, F_, G_ = (Xu * Xu).sum(-1), (Xu * Xv).sum(-1), (Xv * Xv).sum(-1)
        L_, M_, N_ = (Xuu * N).sum(-1), (Xuv * N).sum(-1), (Xvv * N).sum(-1)
        det = E_ * G_ - F_ * F_
        K = (L_ * N_ - M_ * M_) / det
        H = (E_ * N_ - 2 * F_ * M_ + G_ * L_) / (2 * det)
        return K, H

    def min_curvature_radius(self, n: int = 161) -> float:
        """Smallest principal radius of curvature over the patch (grid sampling)."""
        K, H = self._curvatures(n)
        root = np.sqrt(np.maximum(H * H - K, 0.0))
        kmax = np.maximum(np.abs(H + root), np.abs(H - root))
        return float(1.0 / kmax.max())

    def gaussian_curvature_range(self, n: int = 161) -> tuple[float, float]:
        """(min, max) Gaussian curvature over the patch (grid sampling; > 0: doubly curved)."""
        K, _ = self._curvatures(n)
        return float(K.min()), float(K.max())


def _bern(n: int, t, deriv: int = 0):
    """Bernstein basis of degree n (or its first derivative) at t, stacked on the last axis."""
    t = np.asarray(t)
    if deriv == 0:
        return np.stack([math.comb(n, i) * t**i * (1 - t) ** (n - i) for i in range(n + 1)], -1)
    lower = _bern(n - 1, t)
    zero = np.zeros_like(t)
    cols = []
    for i in range(n + 1):
        left = lower[..., i - 1] if i >= 1 else zero
        right = lower[..., i] if i <= n - 1 else zero
        cols.append(n * (left - right))
    return np.stack(cols, -1)


def _gauss(panels: int, order: int, a=0.0, b=1.0):
    g, gw = np.polynomial.legendre.leggauss(order)
    x = np.concatenate([a + (b - a) * (k + (g + 1) / 2) / panels for k in range(panels)])
    w = np.concatenate([(b - a) * gw / 2 / panels for _ in range(panels)])
    return x, w


def _sheet_part(mid: MidSurface, e: float, v, wv, u_hi, panels: int, order: int):
    """(signed volume -int z dx^dy, area) of the offset sheet over u in [0, u_hi(v)] (one half)."""
    g, gw = _gauss(panels, order)
    U = g[:, None] * u_hi[None, :]
    WU = gw[:, None] * u_hi[None, :]
    V = np.broadcast_to(v[None, :], U.shape)
    Y, Yu, Yv = mid.offset_derivatives(U, V, e)
    jac_xy = Yu[..., 0] * Yv[..., 1] - Yu[..., 1] * Yv[..., 0]
    area_el = np.linalg.norm(np.cross(Yu, Yv), axis=-1)
    vol = np.sum(-Y[..., 2] * jac_xy * WU * wv[None, :])
    area = np.sum(area_el * WU * wv[None, :])
    return float(vol), float(area)


def _normal_strip_part(mid: MidSurface, e: float, v, wv, panels: int, order: int, u=None):
    """Signed (-int z dx^dy, (1/3) int Y . n dA) over the strip Y = X + e (1 - sigma) N.

    The strip of the mid-surface's normals along the curve u(v) (default u = 1, the base circle)
    between the offset sheet's edge (sigma = 0) and the mid-surface (sigma = 1), oriented as
    the sheet it continues (one half).
    """
    g, gw = _gauss(panels, order)
    S = np.broadcast_to(g[:, None], (len(g), len(v)))
    V = np.broadcast_to(v[None, :], S.shape)
    U = np.ones_like(S) if u is None else np.broadcast_to(np.asarray(u)[None, :], S.shape)
    u_v = 0.0 if u is None else mid.tip_edge_slope(U, V)[..., None]  # du/dv along the curve
    X, X_u, X_v = mid.first_derivatives(U, V)
    N = mid.normal(U, V)
    step = 1e-30  # complex step
    N_u = np.imag(mid.normal(U + 1j * step, V)) / step
    N_v = np.imag(mid.normal(U, V + 1j * step)) / step
    X_v, N_v = X_v + u_v * X_u, N_v + u_v * N_u  # derivatives along the curve
    Y = X + e * (1.0 - S)[..., None] * N
    Y_s = -e * N
    Y_v = X_v + e * (1.0 - S)[..., None] * N_v
    jac_xy = Y_s[..., 0] * Y_v[..., 1] - Y_s[..., 1] * Y_v[..., 0]
    w = gw[:, None] * wv[None, :]
    flux = np.einsum("...k,...k->...", Y, np.cross(Y_s, Y_v)) / 3.0
    return float(np.sum(-Y[..., 2] * jac_xy * w)), float(np.sum(flux * w))


def sheet_integrals(
    mid: MidSurface,
    e: float,
    panels: int = 4,
    order: int = 16,
    clamp: str = "plane",
    tip_cut: str = "vertical",
) -> dict:
    """Volume under z = 0 above the offset sheet X + e N (both halves) and its area.

    The sheet runs from u = 0 (the tip edge of the torus profile, the apex of the cap) to the
    clamp: ``"plane"``, the clamp plane (u = u_top(v)); ``"normal"`` (cap), the section by the
    base circle's normals (u = 1), the volume closed by the strip of those normals between the
    sheet's edge and the base circle (signed: the outer sheet's edge lies above z = 0). The
    volume is V = -int z dx^dy over the sheet (divergence theorem with F = (0, 0, z)); for the
    torus the flat disc part of the bowl is not included (it is pi a^2 (h + e)). Composite
    Gauss-Legendre in u (``panels`` x ``order`` points, scaled to [0, u_top(v)]) and in v (2
    ``panels`` x ``order``); the integrand is smooth (also at the cap's pole, where the Jacobian
    vanishes linearly), so this is accurate to round-off (checked against 16 x 24 panels and the
    torus / sphere closed forms).

    For the cap profile the same integrals over the part of the sheet inside the tip cylinder
    (distance < a from the tip axis; u < u_a(v), :meth:`MidSurface.radius_parameter`) are
    returned as ``tip_volume`` / ``tip_area`` (the tip region's share; 0 for the torus, whose
    sheet starts at the tip edge). ``tip_cut = "normal"``: over the part inside the
    mid-surface's curve at distance a, closed by the strip of its normals, and signed (only the
    difference of the two sheets' values, the tip's material volume, is meaningful).

    Returns:
        ``{"volume", "area", "tip_volume", "tip_area", "strip_flux", "edge_radius_max",
        "edge_radius_min"}`` where edge radius is the distance of the sheet's clamp edge from
        the z axis and strip_flux is (1/3) int Y . n dA over the normal clamp's strip, n
        pointing away from the bowl (0 for the plane clamp).
    """
    v, wv = _gauss(2 * panels, order)
    utop = np.ones_like(v) if clamp == "normal" else mid.top_parameter(v, e)
    vol, area = _sheet_part(mid, e, v, wv, utop, panels, order)
    strip_flux = 0.0
    if clamp == "normal":
        strip_vol, strip_flux = _normal_strip_part(mid, e, v, wv, panels, order)
        vol += strip_vol
        strip_flux *= -np.sign(vol)  # normal out of the side away from the bowl
    vol = abs(vol)
    tip_vol = tip_area = 0.0
    if mid.profile == "cap":
        normal = tip_cut == "normal"  # up to the mid-surface's tip edge (else the sheet's own)
        ua = mid.radius_parameter(v, 0.0 if normal else e, mid.a)
        tip_vol, tip_area = _sheet_part(mid, e, v, wv, ua, panels, order)
        if normal:  # closed by the strip of its normals; signed: only two sheets' difference
            tip_vol += _normal_strip_part(mid, e, v, wv, panels, order, u=ua)[0]
        else:
            tip_vol = abs(tip_vol)
    edge = mid.offset_point(utop, v, e)
    r_edge = np.hypot(edge[..., 0], edge[..., 1])
    return {
        "volume": 2.0 * vol,
        "area": 2.0 * area,
        "tip_volume": 2.0 * tip_vol,
        "tip_area": 2.0 * tip_area,
        "strip_flux": 2.0 * strip_flux,
        "edge_radius_max": float(r_edge.max()),
        "edge_radius_min": float(r_edge.min()),
    }


def tip_edge_heights(mid: MidSurface, e: float, n: int = 65) -> tuple[float, float]:
    """(min, max) z of the offset sheet (distance e) on the tip cylinder r = a (cap profile)."""
    v = np.linspace(0.0, 1.0, n)
    z = mid.offset_point(mid.radius_parameter(v, e, mid.a), v, e)[..., 2]
    return float(z.min()), float(z.max())


def cap_sphere_radius(R: float, h: float) -> float:
    """Radius (R^2 + h^2) / (2 h) of the sphere through the base circle and the apex."""
    return (R * R + h * h) / (2.0 * h)


def concentric_cap_bowl_volume(R: float, h: float, e: float) -> float:
    """Closed-form volume between z = 0 and the offset (distance e) of the concentric cap.

    The offset of the sphere (radius R_s, centre at height z_c = R_s - h) is the concentric
    sphere of radius q = R_s + e; below z = 0 it is a spherical segment of height
    H = q - z_c: V = pi H^2 (3 q - H) / 3. Valid for s = 0 and h <= R.
    """
    q = cap_sphere_radius(R, h) + e
    H = q - (cap_sphere_radius(R, h) - h)
    return math.pi * H * H * (3.0 * q - H) / 3.0


def concentric_cap_area(R: float, h: float, e: float) -> float:
    """Closed-form area 2 pi q H of the offset (distance e) cap below z = 0 (s = 0, h <= R)."""
    q = cap_sphere_radius(R, h) + e
    return 2.0 * math.pi * q * (q - (cap_sphere_radius(R, h) - h))


def concentric_cap_tip_volume(R: float, h: float, a: float, e: float) -> float:
    """Closed-form volume between z = 0 and the offset (distance e) cap over the disc r < a.

    int_0^a 2 pi r (sqrt(q^2 - r^2) - z_c) dr = (2 pi / 3)(q^3 - (q^2 - a^2)^(3/2)) - pi a^2 z_c.
    The tip region's material volume is this for e = +t/2 minus e = -t/2.
    """
    q = cap_sphere_radius(R, h) + e
    zc = cap_sphere_radius(R, h) - h
    return 2.0 * math.pi / 3.0 * (q**3 - (q * q - a * a) ** 1.5) - math.pi * a * a * zc


def concentric_cap_tip_area(R: float, h: float, a: float, e: float) -> float:
    """Closed-form area 2 pi q (q - sqrt(q^2 - a^2)) of the offset cap over the disc r < a."""
    q = cap_sphere_radius(R, h) + e
    return 2.0 * math.pi * q * (q - math.sqrt(q * q - a * a))


def concentric_bowl_volume(R: float, a: float, h: float, e: float) -> float:
    """Closed-form volume between z = 0 and the offset (distance e) of the concentric torus bowl.

    Valid for s = 0 and R - a >= h (circular meridian). Includes the flat disc part.
    """
    run = R - a
    r = (run * run + h * h) / (2.0 * h)
    q = r + e
    z1 = h - r
    integral = z1 * math.sqrt(q * q - z1 * z1) / 2.0 + q * q / 2.0 * (
        math.asin(z1 / q) + math.pi / 2
    )
    return math.pi * ((a * a + q * q) * (z1 + q) - (z1**3 + q**3) / 3.0 + 2.0 * a * integral)


def concentric_sheet_area(R: float, a: float, h: float, e: float) -> float:
    """Closed-form area of the offset (distance e) torus flank sheet, without the disc.

    Valid for s = 0 and R - a >= h.
    """
    run = R - a
    r = (run * run + h * h) / (2.0 * h)
    q = r + e
    zc = r - h  # centre height above z = 0 is -h + r
    # the sheet point at angle th: rho = a + q sin th, z = -h + r - q cos th; z = 0 at cos th = zc/q
    th1 = math.acos(zc / q)
    # area = int 2 pi rho q dth
    return 2.0 * math.pi * q * (a * th1 + q * (1.0 - math.cos(th1)))

r"""Exact mid-surface of the eccentric dome as a rational Bezier patch, and derived values.

Pure numpy (no gmsh): used for validation before any gmsh call, for the reference values
(material volume, cavity volume, areas) by high-order quadrature of the exact offset surfaces,
and by the gmsh builder for the control net.

Mid-surface (upper half y >= 0; the lower half is its mirror image in y = 0)::

    X(u, v) = sum_ij B2_i(u) B3_j(v) w_ij P_ij / sum_ij B2_i(u) B3_j(v) w_ij,   u, v in [0, 1]

with Bernstein polynomials B2 (degree 2, meridian direction u: 0 = tip edge, 1 = base circle)
and B3 (degree 3, hoop direction v: 0 = +x side, 1 = -x side). The hoop direction uses the
exact rational cubic semicircle (control points (1,0), (1,2), (-1,2), (-1,0), weights 1, 1/3,
1/3, 1), scaled by a radius rho_i and shifted by a centre c_i along x, so every u-row is an
exact half circle and the patch is a one-parameter family of horizontal circles:

    row 0 (tip edge)  : centre (s, 0, -h), radius a = d/2, weight 1
    row 1 (shoulder)  : centre (c1, 0, -h), radius rho1, weight w
    row 2 (base)      : centre (0, 0, 0),  radius R = D/2, weight 1

Row 1 lies in the tip plane z = -h, so the shell is tangent to the flat tip disc along the
whole tip edge. Each flank profile in the symmetry plane y = 0 is a conic (rational quadratic
Bezier) from the tip edge to the base with horizontal run l+ = R - a - s (steep flank, +x)
and l- = R - a + s (shallow flank, -x), both dropping h. The run of the shoulder control
point, lambda = kappa(l) l, and the weight w come from the flank rule:

    l >= h : circular arc tangent to the tip plane:  kappa = (l^2 + h^2) / (2 l^2),
             w = l / sqrt(l^2 + h^2)         (exact circle; base angle 2 atan(h / l) <= 90 deg)
    l <  h : vertical base tangent: kappa = 1, w = sqrt(h / (2 l))
             (the weight that roughly maximises the smallest radius of curvature, which is
             then >= 0.49 l for any l / h)

lambda+ and lambda- fix c1 and rho1 (c1 + rho1 = s + a + lambda+, c1 - rho1 = s - a -
lambda-); w is the weight of the steeper flank. Because the control values rho_i +- c_i are
monotone in i, the circles are nested (rho' >= |c'|): the surface is a graph over the plane,
it never folds over. For s = 0 and l >= h it is exactly a torus patch (circular meridian of
radius r = (l^2 + h^2)/(2h), centred at (a, r - h)), for which closed forms exist
(:func:`concentric_bowl_volume`).

Offsets: with N the unit normal pointing to the convex (lower, wetted, chamber) side, the
wetted surface is X + (t/2) N, the outer (upper, concave, atmosphere) surface is X - (t/2) N,
both trimmed by the clamp plane z = 0 (the offsets are continued analytically past u = 1).
The no-fold margin: the smallest radius of curvature of the mid-surface is about
min(r_arc, 0.5 l+) on the steep flank; requiring it to be >= t (so the concave offset keeps a
radius >= t/2) gives l+ >= 2 t, i.e. |s| <= (D - d)/2 - 2 t.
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


@dataclass(frozen=True)
class MidSurface:
    """The mid-surface patch (upper half, y >= 0) of an eccentric dome.

    Args:
        R: Base circle radius D/2.
        a: Tip disc radius d/2.
        h: Depth of the tip plane below the base plane.
        s: Offset of the tip centre along +x.
    """

    R: float
    a: float
    h: float
    s: float

    @property
    def rows(self) -> list[tuple[float, float, float, float]]:
        """Per u-row (centre x, radius, z, weight)."""
        R, a, h, s = self.R, self.a, self.h, self.s
        lp, lm = R - a - s, R - a + s
        kp, wp = flank_rule(lp, h)
        km, wm = flank_rule(lm, h)
        lam_p, lam_m = kp * lp, km * lm
        rho1 = 0.5 * (lam_p + lam_m + 2.0 * a)
        c1 = 0.5 * (lam_p - lam_m + 2.0 * s)
        w = wp if lp <= lm else wm
        return [(s, a, -h, 1.0), (c1, rho1, -h, w), (0.0, R, 0.0, 1.0)]

    def control_net(self) -> tuple[np.ndarray, np.ndarray]:
        """Control points ``P[i, j, :]``, weights ``w[i, j]`` (i: u-row 0..2, j: v-col 0..3)."""
        rows = self.rows
        P = np.stack([np.c_[c + r * _E[:, 0], r * _E[:, 1], np.full(4, z)] for c, r, z, _ in rows])
        w = np.stack([ww * _OM for *_, ww in rows])
        return P, w

    # -- evaluation (complex-safe, so complex-step differentiation works) ---------------
    def _homog(self, u, v, du: int = 0, dv: int = 0):
        P, w = self.control_net()
        Pw = np.concatenate([P * w[..., None], w[..., None]], axis=-1)  # (3, 4, 4)
        bu = _bern(2, u, du)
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
        """Unit normal pointing to the convex (lower, wetted) side."""
        _, Xu, Xv = self.first_derivatives(u, v)
        n = -np.cross(Xu, Xv)
        return n / np.sqrt(np.sum(n * n, axis=-1))[..., None]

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

    def min_curvature_radius(self, n: int = 161) -> float:
        """Smallest principal radius of curvature over the patch (grid sampling)."""
        u = np.linspace(0.0, 1.0, n)
        U, V = np.meshgrid(u, u, indexing="ij")
        eps = 1e-30
        X, Xu, Xv = self.first_derivatives(U, V)
        Xuu = np.imag(self.first_derivatives(U + 1j * eps, V)[1]) / eps
        Xuv = np.imag(self.first_derivatives(U, V + 1j * eps)[1]) / eps
        Xvv = np.imag(self.first_derivatives(U, V + 1j * eps)[2]) / eps
        N = self.normal(U, V)
        E_, F_, G_ = (Xu * Xu).sum(-1), (Xu * Xv).sum(-1), (Xv * Xv).sum(-1)
        L_, M_, N_ = (Xuu * N).sum(-1), (Xuv * N).sum(-1), (Xvv * N).sum(-1)
        det = E_ * G_ - F_ * F_
        K = (L_ * N_ - M_ * M_) / det
        H = (E_ * N_ - 2 * F_ * M_ + G_ * L_) / (2 * det)
        root = np.sqrt(np.maximum(H * H - K, 0.0))
        kmax = np.maximum(np.abs(H + root), np.abs(H - root))
        return float(1.0 / kmax.max())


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


def sheet_integrals(mid: MidSurface, e: float, panels: int = 4, order: int = 16) -> dict:
    """Volume under z = 0 above the offset sheet X + e N (flank part, both halves) and its area.

    The flank sheet runs from the tip edge (u = 0) to the clamp plane (u = u_top(v)). The
    volume is V = -int z dx^dy over the sheet (divergence theorem with F = (0, 0, z)); the
    disc part of the bowl is not included. Composite Gauss-Legendre in u (``panels`` x
    ``order`` points, scaled to [0, u_top(v)]) and in v (2 ``panels`` x ``order``); the
    integrand is smooth, so this is accurate to round-off (checked against 16 x 24 panels and
    the torus closed forms).

    Returns:
        ``{"volume": ..., "area": ..., "edge_radius_max": ..., "edge_radius_min": ...}`` where
        edge radius is the distance of the sheet's clamp-plane edge from the z axis.
    """
    v, wv = _gauss(2 * panels, order)
    utop = mid.top_parameter(v, e)
    g, gw = _gauss(panels, order)
    U = g[:, None] * utop[None, :]
    WU = gw[:, None] * utop[None, :]
    V = np.broadcast_to(v[None, :], U.shape)
    Y, Yu, Yv = mid.offset_derivatives(U, V, e)
    jac_xy = Yu[..., 0] * Yv[..., 1] - Yu[..., 1] * Yv[..., 0]
    area_el = np.linalg.norm(np.cross(Yu, Yv), axis=-1)
    vol = np.sum(-Y[..., 2] * jac_xy * WU * wv[None, :])
    area = np.sum(area_el * WU * wv[None, :])
    edge = mid.offset_point(utop, v, e)
    r_edge = np.hypot(edge[..., 0], edge[..., 1])
    return {
        "volume": 2.0 * abs(float(vol)),
        "area": 2.0 * float(area),
        "edge_radius_max": float(r_edge.max()),
        "edge_radius_min": float(r_edge.min()),
    }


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

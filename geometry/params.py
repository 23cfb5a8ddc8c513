"""Actuator parameters (paper Table 1) and mesh options, with validation and derived values.

Units mm, t (tonne), s. Every check runs before any gmsh call and raises
:class:`workbench.config.SettingsError` naming the parameter (``geometry.<name>`` /
``mesh.<name>``), its value and the admissible range.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from functools import cached_property
from typing import Any

from geometry.shape import (
    PROFILES,
    MidSurface,
    cap_sphere_radius,
    concentric_bowl_volume,
    concentric_cap_area,
    concentric_cap_bowl_volume,
    concentric_cap_tip_area,
    concentric_cap_tip_volume,
    concentric_sheet_area,
    sheet_integrals,
    tip_edge_heights,
)
from workbench.config import SettingsError, check_choice, check_keys, check_range

CLAMPS = ("plane", "normal")
"""Clamped sections of the wall at the base circle (:attr:`DomeGeometry.clamp`)."""
TIP_CUTS = ("vertical", "normal")
"""Sections bounding the tip region (:attr:`DomeGeometry.tip_cut`)."""
VARIANTS = ("full", "half", "axisymmetric")
"""Mesh variants: full 3D, half 3D (y >= 0, mirror plane y = 0), axisymmetric meridian (2D)."""

FOLD_MARGIN_PER_T = 2.0
"""|s| <= (D - d)/2 - FOLD_MARGIN_PER_T * t, both profiles (see :mod:`geometry.shape`): for the
torus it keeps the steep flank's smallest radius of curvature >= about t; for the cap it keeps
the tip cylinder's cut through the steep flank >= 1.5 t inside the clamp (the cap's radius of
curvature stays >= 7 t there)."""

SIZE_LIMIT_PER_T = {1: 1.0, 2: 2.5}
"""Largest admissible ``mesh.size / t`` by element order (in-plane size over thickness)."""

SMOOTH_SIL_950_DENSITY = 1.24e-9
"""Density of Smooth-Sil 950 in t/mm^3 (1.24 g/cm^3)."""


def _range(name: str, value: Any, low=None, high=None, why: str = "", **kw) -> float:
    """check_range with a reason appended to the message."""
    try:
        return check_range(name, value, low, high, **kw)
    except SettingsError as exc:
        raise SettingsError(f"{exc}{f' ({why})' if why else ''}") from None


@dataclass(frozen=True)
class DomeGeometry:
    """Eccentric snapping dome (paper Table 1), mm.

    Conventions: base (clamp) circle of the mid-surface in z = 0, centred at the origin; the
    dome bulges downwards into the support chamber; its lowest point (the cap's apex, the
    torus's flat tip disc mid-plane) is at z = -h, centred at (s, 0, -h), so the steep flank
    is on the +x side and the shallow (weaker) flank on the -x side; the chamber floor is at
    z = -chamber_depth; the pillar stands on the tip region's upper face and points to +z.

    Attributes:
        D: Base (clamp) circle diameter of the mid-surface.
        h: Depth of the lowest point (cap apex / torus tip disc mid-plane) below the base
            plane (shell height).
        d: Tip diameter: the tip region is the shell inside the cylinder of diameter d about
            the tip axis (for the torus: the flat tip disc of the mid-surface).
        t: Shell thickness (uniform, normal to the mid-surface).
        s: Offset of the tip centre along +x (negative: along -x).
        profile: Mid-surface profile: ``"cap"`` (default: spherical cap through the base circle
            and the apex (0, 0, -h) for s = 0, an eccentric cap with its apex at (s, 0, -h)
            otherwise) or ``"tangent_torus"`` (flanks tangent to a flat tip disc of diameter
            d; torus for s = 0). See :mod:`geometry.shape`.
        chamber_depth: Depth of the rigid support chamber below z = 0.
        chamber_clearance: Radial gap between the base circle and the rigid chamber wall
            (chamber radius D/2 + chamber_clearance); must clear the wetted surface's edge.
        H: Pillar (tip) length, from the tip disc's upper face.
        pillar_diameter: Pillar diameter (for a meshed soft pillar and the preview).
        pillar: ``"rigid"`` (not meshed: a reference point with axis, the paper's model) or
            ``"soft"`` (meshed cylinder, own volume group).
        tip_extra_thickness: Extra tip thickness added on its upper (pillar) side; the tip
            is t + tip_extra_thickness thick (cap: the tip's upper face translated by +z).
        density: Mass density (t/mm^3); Smooth-Sil 950 is 1.24e-9.
        clamp: The clamped section of the wall at the base circle: ``"plane"`` (default: its
            section by the clamp plane z = 0, a base bonded to a flat support) or ``"normal"``
            (cap profile: the section along the mid-surface's normals at the base circle, the
            clamped edge of a shell model such as the paper's S4R one; the mid-surface model's
            only clamp). The two differ by the wedges between them (t/2 cot of the flank's
            angle to the plane, each side); the plane one is the stiffer (README "The clamp and
            the tip edge").
        tip_cut: The section that bounds the (stiffened) tip region: ``"vertical"`` (default:
            the cylinder r = d/2 about the tip axis, under the vertical pillar) or ``"normal"``
            (cap, rigid pillar, no extra tip thickness: the section along the mid-surface's
            normals at its distance d/2 from the axis, the mid-surface model's tip edge).
        imperfection: Lateral offset of the apex out of the mirror plane (mm): the meshed
            dome is sheared, y -> y - imperfection z / h (the clamp plane z = 0 fixed, volumes
            kept, the apex moved to (s, imperfection, -h), a horizontal face moved sideways);
            a controlled break of the mirror symmetry for the full variant (0: none).
    """

    D: float = 10.0
    h: float = 3.0
    d: float = 3.0
    t: float = 0.2
    s: float = 2.0
    profile: str = "cap"
    chamber_depth: float = 3.5
    chamber_clearance: float = 0.25
    H: float = 5.0
    pillar_diameter: float = 2.0
    pillar: str = "rigid"
    tip_extra_thickness: float = 0.0
    clamp: str = "plane"
    tip_cut: str = "vertical"
    imperfection: float = 0.0
    density: float = SMOOTH_SIL_950_DENSITY

    # -- settings I/O ------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> DomeGeometry:
        """From a ``[geometry]`` table; unknown keys are rejected, missing keys default."""
        d = dict(d or {})
        check_keys("geometry", d, [f.name for f in fields(cls)])
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        """As a ``[geometry]`` table."""
        return asdict(self)

    # -- validation -----------------------------------------------------------------
    def validate(self) -> DomeGeometry:
        """Check every parameter; raise SettingsError naming the first bad one."""
        g = "geometry."
        check_choice(g + "profile", self.profile, PROFILES)
        D = _range(g + "D", self.D, 0.0, low_open=True)
        h = _range(g + "h", self.h, 0.0, low_open=True)
        t = _range(g + "t", self.t, 0.0, h, low_open=True, high_open=True, why="t < h")
        d = _range(
            g + "d",
            self.d,
            0.0,
            D - 2 * FOLD_MARGIN_PER_T * t,
            low_open=True,
            high_open=True,
            why="d < D - 4 t leaves room for the flanks",
        )
        smax = 0.5 * (D - d) - FOLD_MARGIN_PER_T * t
        why = (
            "|s| <= (D - d)/2 - 2 t keeps the steep flank's radius of curvature >= ~t, "
            "so its offsets do not fold"
            if self.profile == "tangent_torus"
            else "|s| <= (D - d)/2 - 2 t keeps the tip cylinder's cut through the steep flank "
            ">= 1.5 t inside the clamp (and the radius of curvature >= ~t), so the offsets do "
            "not fold and the tip stays clear of the clamp"
        )
        _range(g + "s", self.s, -smax, smax, why=why)
        depth = _range(g + "chamber_depth", self.chamber_depth, 0.0, low_open=True)
        _range(
            g + "h",
            self.h,
            t,
            depth - 0.5 * t,
            low_open=True,
            high_open=True,
            why="the tip's lower face (z = -h - t/2) must stay above the chamber floor",
        )
        _range(
            g + "tip_extra_thickness",
            self.tip_extra_thickness,
            0.0,
            (h - 0.5 * t)
            if self.profile == "tangent_torus"
            else math.floor(-self._tip_top_base_max * 1e4) / 1e4,
            high_open=True,
            why="the tip's upper face must stay below the clamp plane",
        )
        _range(g + "H", self.H, 0.0, low_open=True)
        _range(
            g + "pillar_diameter", self.pillar_diameter, 0.0, d, low_open=True, why="pillar <= tip"
        )
        check_choice(g + "pillar", self.pillar, ("rigid", "soft"))
        check_choice(g + "clamp", self.clamp, CLAMPS)
        if self.clamp == "normal" and self.profile != "cap":
            raise SettingsError(
                f"{g}clamp = 'normal' needs geometry.profile = 'cap' (the builder cuts the cap's "
                f"continued offsets by the base circle's normals), got {self.profile!r}"
            )
        check_choice(g + "tip_cut", self.tip_cut, TIP_CUTS)
        if self.tip_cut == "normal" and (
            self.profile != "cap" or self.pillar != "rigid" or self.tip_extra_thickness
        ):
            raise SettingsError(
                f"{g}tip_cut = 'normal' needs geometry.profile = 'cap', pillar = 'rigid' and "
                f"tip_extra_thickness = 0 (got {self.profile!r}, {self.pillar!r}, "
                f"{self.tip_extra_thickness!r})"
            )
        _range(g + "density", self.density, 0.0, low_open=True)
        _range(g + "imperfection", self.imperfection, -t, t, why="|imperfection| <= t")
        if self.imperfection and self.pillar != "rigid":
            raise SettingsError(
                f"{g}imperfection = {self.imperfection!r} needs geometry.pillar = 'rigid' (the "
                "shear would bend a meshed pillar)"
            )
        need = math.ceil((self._wetted["edge_radius_max"] - 0.5 * D) * 1e4) / 1e4
        _range(
            g + "chamber_clearance",
            self.chamber_clearance,
            need,
            why="the chamber wall must enclose the wetted surface's edge at the clamp plane",
        )
        return self

    # -- derived geometry --------------------------------------------------------------
    @property
    def R(self) -> float:
        """Base circle radius D/2."""
        return 0.5 * self.D

    @property
    def a(self) -> float:
        """Tip disc radius d/2."""
        return 0.5 * self.d

    @property
    def tip_thickness(self) -> float:
        """Tip disc thickness t + tip_extra_thickness."""
        return self.t + self.tip_extra_thickness

    @property
    def s_max(self) -> float:
        """Largest admissible |s|: (D - d)/2 - 2 t."""
        return 0.5 * (self.D - self.d) - FOLD_MARGIN_PER_T * self.t

    @property
    def chamber_radius(self) -> float:
        """Radius of the rigid chamber wall, D/2 + chamber_clearance."""
        return self.R + self.chamber_clearance

    @property
    def mid_surface(self) -> MidSurface:
        """The exact mid-surface patch (:class:`geometry.shape.MidSurface`)."""
        return MidSurface(self.R, self.a, self.h, self.s, self.profile)

    @property
    def tip_centre(self) -> tuple[float, float, float]:
        """Centre of the tip on the mid-surface, (s, 0, -h) (the cap's apex)."""
        return (self.s, 0.0, -self.h)

    @property
    def tip_top_z(self) -> float:
        """Z of the tip's upper face at the tip axis, -h + t/2 + tip_extra_thickness.

        The torus's tip disc is flat at this height; the cap's tip top is curved, this is its
        lowest point (the apex of the outer surface, raised by tip_extra_thickness).
        """
        return -self.h + 0.5 * self.t + self.tip_extra_thickness

    @property
    def tip_top_z_max(self) -> float:
        """Highest z of the tip's upper face (cap: on the tip edge of the steep flank)."""
        return self._tip_top_base_max + self.tip_extra_thickness

    @cached_property
    def _tip_top_base_max(self) -> float:
        """Highest z of the outer surface over the tip (without tip_extra_thickness)."""
        if self.profile == "tangent_torus":
            return -self.h + 0.5 * self.t
        return tip_edge_heights(self.mid_surface, -0.5 * self.t)[1]

    @property
    def pillar_base(self) -> tuple[float, float, float]:
        """Pillar base point: centre of the tip's upper face, (s, 0, tip_top_z) (reference).

        For the cap it is the apex of the outer surface, where the normal is (0, 0, 1).
        """
        return (self.s, self.sheared_y(self.tip_top_z), self.tip_top_z)

    @property
    def pillar_axis(self) -> tuple[float, float, float]:
        """Unit pillar axis in the reference configuration (+z: the tip's normal at its centre)."""
        return (0.0, 0.0, 1.0)

    @property
    def pillar_tip(self) -> tuple[float, float, float]:
        """Pillar tip point in the reference configuration: base + H axis."""
        return (self.s, self.sheared_y(self.tip_top_z), self.tip_top_z + self.H)

    def sheared_y(self, z, y=0.0):
        """The y of a dome point (y, z) after the imperfection's shear (pillar: z of its base)."""
        return y - self.imperfection * z / self.h

    @cached_property
    def _wetted(self) -> dict[str, float]:
        return sheet_integrals(
            self.mid_surface, +0.5 * self.t, clamp=self.clamp, tip_cut=self.tip_cut
        )

    @cached_property
    def _outer(self) -> dict[str, Any]:
        return sheet_integrals(
            self.mid_surface, -0.5 * self.t, clamp=self.clamp, tip_cut=self.tip_cut
        )

    def rigid_wall_volume_term(self) -> float:
        """V_walls = (1/3) int_walls X . n dA over the rigid chamber walls = pi Rc^2 depth.

        Clamp "normal": plus the same integral over the strip of the base circle's normals
        between the wetted edge and the clamp plane (the lower half of the clamped face,
        wetted by the air of the wedge between it and the plane; the strip is fixed).

        The walls are the cylinder side r = Rc (X . n = Rc, area 2 pi Rc depth) and the floor
        z = -depth (X . n = depth, area pi Rc^2), n pointing out of the air. Everything that
        closes the cavity at the top (clamp "plane": the clamp ring face and the rigid annulus
        between the wetted edge and the chamber rim) lies in the clamp plane z = 0, where
        X . n = 0, so V_walls is exact whatever the clamp ring looks like.
        """
        return self.chamber_cylinder_volume() - self._wetted["strip_flux"]

    def chamber_cylinder_volume(self) -> float:
        """Volume pi Rc^2 depth of the chamber cylinder below the clamp plane."""
        rc = self.chamber_radius
        return math.pi * rc * rc * self.chamber_depth

    @property
    def _disc(self) -> float:
        """Footprint area pi a^2 of the torus's flat tip disc (0 for the cap: in the sheet)."""
        return math.pi * self.a**2 if self.profile == "tangent_torus" else 0.0

    def wetted_bowl_volume(self) -> float:
        """Volume between the clamp plane and the wetted (lower) surface, tip included."""
        return self._wetted["volume"] + self._disc * (self.h + 0.5 * self.t)

    def outer_bowl_volume(self) -> float:
        """Volume between the clamp plane and the outer (upper) surface of flank and tip."""
        return self._outer["volume"] + self._disc * (self.h - 0.5 * self.t)

    def cavity_volume(self) -> float:
        """Reference cavity (air) volume: chamber cylinder minus the wetted bowl."""
        return self.chamber_cylinder_volume() - self.wetted_bowl_volume()

    def tip_volume(self) -> float:
        """Material volume of the tip (inside the cylinder r <= d/2, through the thickness).

        Torus: the flat disc, pi a^2 (t + tip_extra_thickness). Cap: the part of the shell
        inside the cylinder (between the offset sheets) plus pi a^2 tip_extra_thickness.
        """
        if self.profile == "tangent_torus":
            return math.pi * self.a**2 * self.tip_thickness
        between = self._wetted["tip_volume"] - self._outer["tip_volume"]
        return abs(between) + self.tip_extra_volume()

    def shell_volume(self) -> float:
        """Material volume of the dome: flank plus tip (pillar excluded)."""
        return self.wetted_bowl_volume() - self.outer_bowl_volume() + self.tip_extra_volume()

    def tip_extra_volume(self) -> float:
        """Material added by tip_extra_thickness (pi a^2 tip_extra_thickness, both profiles)."""
        return math.pi * self.a**2 * self.tip_extra_thickness

    def pillar_volume(self) -> float:
        """Pillar volume pi r_p^2 H (counts only for a soft, meshed pillar).

        Torus: the cylinder on the flat tip. Cap: the tip top within r_p extruded by H along
        +z (a vertical cylinder of length H everywhere, curved ends), the same volume.
        """
        return math.pi * (0.5 * self.pillar_diameter) ** 2 * self.H

    def mass(self) -> float:
        """Dome mass (t), density times shell volume; plus the pillar if it is soft."""
        vol = self.shell_volume() + (self.pillar_volume() if self.pillar == "soft" else 0.0)
        return self.density * vol

    def concentric_closed_form(self) -> dict[str, float] | None:
        """Closed forms of the concentric shape (s = 0), else None.

        Torus (needs R - a >= h: circular meridian) or spherical cap (needs h <= R: the sphere
        through the base circle and the apex is a graph; spherical shell segment); plane clamp.
        Keys: wetted/outer bowl volume, shell, cavity and tip volumes, wetted and outer area
        (the outer area incl. the tip's upper face, without a thicker tip's step side) and
        the tip's upper-face area.
        """
        if self.s != 0.0 or self.clamp != "plane" or self.tip_cut != "vertical":
            return None
        R, a, h, t = self.R, self.a, self.h, self.t
        if self.profile == "tangent_torus":
            if R - a < h:
                return None
            wet = concentric_bowl_volume(R, a, h, 0.5 * t)
            out = concentric_bowl_volume(R, a, h, -0.5 * t)
            tip = math.pi * a * a * self.tip_thickness
            wet_area = concentric_sheet_area(R, a, h, 0.5 * t) + math.pi * a * a
            out_area = concentric_sheet_area(R, a, h, -0.5 * t) + math.pi * a * a
            top_area = math.pi * a * a
        else:
            if h > R:
                return None
            wet = concentric_cap_bowl_volume(R, h, 0.5 * t)
            out = concentric_cap_bowl_volume(R, h, -0.5 * t)
            tip = (
                concentric_cap_tip_volume(R, h, a, 0.5 * t)
                - concentric_cap_tip_volume(R, h, a, -0.5 * t)
                + self.tip_extra_volume()
            )
            wet_area = concentric_cap_area(R, h, 0.5 * t)
            out_area = concentric_cap_area(R, h, -0.5 * t)
            top_area = concentric_cap_tip_area(R, h, a, -0.5 * t)
        return {
            "wetted_bowl_volume": wet,
            "outer_bowl_volume": out,
            "shell_volume": wet - out + self.tip_extra_volume(),
            "cavity_volume": self.chamber_cylinder_volume() - wet,
            "tip_volume": tip,
            "wetted_area": wet_area,
            "outer_area": out_area,
            "tip_top_area": top_area,
        }

    def cap_sphere_radius(self) -> float:
        """Radius (R^2 + h^2)/(2 h) of the sphere through the base circle and (0, 0, -h)."""
        return cap_sphere_radius(self.R, self.h)

    def derived(self) -> dict[str, Any]:
        """Derived values for the model (JSON-friendly)."""
        return {
            "R": self.R,
            "a": self.a,
            "s_max": self.s_max,
            "tip_thickness": self.tip_thickness,
            "chamber_radius": self.chamber_radius,
            "rigid_wall_volume_term": self.rigid_wall_volume_term(),
            "cavity_volume": self.cavity_volume(),
            "wetted_bowl_volume": self.wetted_bowl_volume(),
            "shell_volume": self.shell_volume(),
            "tip_volume": self.tip_volume(),
            "pillar_volume": self.pillar_volume(),
            "mass": self.mass(),
            "wetted_area": self._wetted["area"] + self._disc,
            "outer_area": self._outer["area"] + self._disc,
            "wetted_edge_radius": [
                self._wetted["edge_radius_min"],
                self._wetted["edge_radius_max"],
            ],
            "min_mid_curvature_radius": self.mid_surface.min_curvature_radius(),
            "tip_centre": list(self.tip_centre),
            "pillar": {
                "model": self.pillar,
                "base": list(self.pillar_base),
                "axis": list(self.pillar_axis),
                "length": self.H,
                "tip": list(self.pillar_tip),
                "diameter": self.pillar_diameter,
            },
        }


@dataclass(frozen=True)
class MeshOptions:
    """Mesh options.

    Attributes:
        size: Characteristic (in-plane) element size, mm.
        layers: Elements through the thickness, enforced by n - 1 embedded offset surfaces
            (>= 2 for order 1; 1 is enough for order 2).
        order: Element/geometry order: 1 (straight 4-node tets) or 2 (curved 10-node tets).
        refine_factor: Element size near the clamp edge and the tip edge, as a fraction of
            ``size`` (1 = no local refinement).
        refine_distance: Distance (mm, from those edges) over which the size grows back.
        optimize: Run gmsh's optimiser (Netgen for order 1, high-order optimiser if order 2
            has elements with a non-positive scaled Jacobian).
        mirror: Full variant: mesh the half model and add its mirror image in y = 0, so that
            the mesh is mirror-symmetric and the only asymmetry is the one the solution
            develops (false: the full solid meshed freely, whose unsymmetric mesh is an
            uncontrolled imperfection). Ignored by the other variants.
    """

    size: float = 0.4
    layers: int = 1
    order: int = 2
    refine_factor: float = 0.5
    refine_distance: float = 1.0
    optimize: bool = True
    mirror: bool = True

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> MeshOptions:
        """From a ``[mesh]`` table; unknown keys are rejected, missing keys default."""
        d = dict(d or {})
        check_keys("mesh", d, [f.name for f in fields(cls)])
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        """As a ``[mesh]`` table."""
        return asdict(self)

    def validate(self, geometry: DomeGeometry) -> MeshOptions:
        """Check the options against the geometry's thickness."""
        m = "mesh."
        order = check_choice(m + "order", self.order, (1, 2))
        if isinstance(self.layers, bool) or not isinstance(self.layers, int):
            raise SettingsError(f"{m}layers must be an integer, got {self.layers!r}")
        low = 2 if order == 1 else 1
        _range(m + "layers", self.layers, low, 16, why=f"order {order} needs >= {low} layers")
        t = float(geometry.t)
        limit = SIZE_LIMIT_PER_T[order] * t
        _range(
            m + "size",
            self.size,
            0.0,
            limit,
            low_open=True,
            why=f"at most {SIZE_LIMIT_PER_T[order]:g} t for order {order}",
        )
        _range(m + "size", self.size, t / 20.0, why="at least t/20 (a sane mesh)")
        _range(m + "refine_factor", self.refine_factor, 0.05, 1.0)
        _range(m + "refine_distance", self.refine_distance, 0.0, low_open=True)
        for flag in ("optimize", "mirror"):
            if not isinstance(getattr(self, flag), bool):
                raise SettingsError(f"{m}{flag} must be true or false, got {getattr(self, flag)!r}")
        return self

"""Parametric containers with exact capacity: cups, drinking glasses, stemmed glasses, boxes.

Every container lives in its own frame: the base rests on the plane ``z = 0``, the axis (or,
for a box, the vertical centre line) is the ``z`` axis, and a box's width runs along ``x`` and
its depth along ``y``. All lengths are metres, volumes cubic metres.

Round containers are solids of revolution of a piecewise-linear profile ``(r, z)``. The profile
*is* the shape: a curved wall is sampled into :data:`PROFILE_POINTS` segments and the closed
forms below are exact for that polyline (a sum of frustums). Their meshes revolve the profile
into ``segments`` flat facets, which scales every horizontal cross-section by the polygon factor
:func:`polygon_area_factor` (0.9996 at 128 segments); :meth:`RoundContainer.capacity` is the
capacity of the smooth solid, ``cavity_mesh(segments=n).volume`` is exactly
``polygon_area_factor(n) * capacity``.

Capacity is the volume of the inner cavity up to the rim (stemmed glasses: the bowl only; boxes:
the inner cavity). Filling levels are fractions of capacity by volume, as in CORSMAL.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal, Union

import numpy as np
import trimesh

# The generic solids live in recon.meshes: the reconstruction uses them too.
from ..meshes import cuboid_mesh, hollow_mesh, frustum_volume, open_box_mesh, polygon_area_factor, revolve_profile

__all__ = [
    "ContainerKind",
    "RoundContainer",
    "BoxContainer",
    "Container",
    "PROFILE_POINTS",
    "CCM_CONTAINERS",
    "ccm_container",
    "polygon_area_factor",
    "frustum_volume",
    "random_container",
]

ContainerKind = Literal["cup", "glass", "stemmed", "box"]

PROFILE_POINTS = 16
"""Segments used to sample a curved wall (flare != 0, stemmed bowls) into the profile polyline."""

Color = tuple[float, float, float]


def _volume_below(profile: np.ndarray, z: float) -> float:
    """Volume of the solid of revolution of a cavity polyline ``(k, 2)`` below height ``z``."""
    r, zz = profile[:, 0], profile[:, 1]
    z = float(np.clip(z, zz[0], zz[-1]))
    i = int(np.searchsorted(zz, z, side="right")) - 1
    i = min(max(i, 0), len(zz) - 2)
    full = float(np.sum(frustum_volume(r[:i], r[1 : i + 1], np.diff(zz[: i + 1]))))
    r_z = float(np.interp(z, zz, r))
    return full + float(frustum_volume(r[i], r_z, z - zz[i]))


def _height_for_volume(profile: np.ndarray, volume: float) -> float:
    """Height at which the cavity polyline holds ``volume`` (m^3): exact, one cubic per segment."""
    r, zz = profile[:, 0], profile[:, 1]
    dz = np.diff(zz)
    seg = frustum_volume(r[:-1], r[1:], dz)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if volume <= 0:
        return float(zz[0])
    if volume >= cum[-1]:
        return float(zz[-1])
    i = int(np.searchsorted(cum, volume, side="right")) - 1
    i = min(i, len(seg) - 1)
    target = volume - cum[i]
    h = dz[i]
    if h <= 0:
        return float(zz[i])
    a = (r[i + 1] - r[i]) / h  # r(s) = r_i + a s on this segment
    # V(s) = pi (r_i^2 s + r_i a s^2 + a^2 s^3 / 3), monotone in s on [0, h].
    coeffs = [np.pi * a * a / 3.0, np.pi * r[i] * a, np.pi * r[i] * r[i], -target]
    if abs(a) < 1e-12:
        s = target / (np.pi * r[i] * r[i])
    else:
        roots = np.roots(coeffs)
        real = roots[np.abs(roots.imag) < 1e-9 * max(1.0, h)].real
        real = real[(real >= -1e-9 * h) & (real <= h * (1 + 1e-9))]
        if real.size == 0:  # numerically at a segment end
            s = h if target > seg[i] / 2 else 0.0
        else:
            s = float(real[np.argmin(np.abs(real - h / 2))]) if real.size > 1 else float(real[0])
    return float(zz[i] + np.clip(s, 0.0, h))


def _truncate(profile: np.ndarray, z: float) -> np.ndarray:
    """The part of a cavity polyline below height ``z`` (adds the point at ``z``)."""
    keep = profile[profile[:, 1] < z]
    top = np.array([[np.interp(z, profile[:, 1], profile[:, 0]), z]])
    return np.vstack([keep, top])


def _close_cavity(profile: np.ndarray) -> np.ndarray:
    """Close a cavity wall polyline (bottom to top, r >= 0) along the axis into a loop."""
    pts = [profile]
    if profile[0, 0] > 0:
        pts.insert(0, np.array([[0.0, profile[0, 1]]]))
    pts.append(np.array([[0.0, profile[-1, 1]]]))
    loop = np.vstack(pts)
    return np.vstack([loop, loop[:1]])


def _check_positive(name: str, **values: float) -> None:
    for k, v in values.items():
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name}: {k} must be positive and finite, got {v}")


@dataclass(frozen=True)
class RoundContainer:
    """A cup, drinking glass or stemmed glass: a solid of revolution with real walls.

    Parameters
    ----------
    kind : {"cup", "glass", "stemmed"}
    width_top : float
        Outer diameter at the rim, m.
    width_bottom : float
        Outer diameter at the base, m (stemmed: the diameter of the foot).
    height : float
        Overall height, m (stemmed: foot to rim).
    wall : float
        Horizontal wall thickness, m.
    bottom : float
        Thickness of the bottom under the cavity, m (stemmed: of the bowl's bottom).
    flare : float
        Wall curvature of cups and glasses, in [-1, 1]: the outer radius at height fraction s is
        ``r_b + (r_t - r_b) * (s + flare * s * (1 - s))``; 0 is a straight frustum, positive
        bows the wall outward (a rounded cup), negative inward (a trumpet).
    bowl_height : float
        Stemmed only: outer height of the bowl, from where it meets the stem to the rim, m.
    bowl_width : float
        Stemmed only: widest outer diameter of the bowl, m (``>= width_top`` for a tulip).
    belly : float
        Stemmed only: height of the widest point as a fraction of the cavity height, in (0, 1].
        Below it the bowl is a quarter ellipse, above it a straight taper to the rim.
    stem_width : float
        Stemmed only: stem diameter, m.
    foot_thickness : float
        Stemmed only: thickness of the foot, m.
    transparent : bool
        Clear glass or plastic: the depth camera sees through it.
    color : (3,) float
        Linear RGB albedo in [0, 1] (the tint of a transparent container).
    name : str
    segments : int
        Angular sections of the meshes.
    """

    kind: Literal["cup", "glass", "stemmed"]
    width_top: float
    width_bottom: float
    height: float
    wall: float = 0.002
    bottom: float = 0.005
    flare: float = 0.0
    bowl_height: float = 0.0
    bowl_width: float = 0.0
    belly: float = 0.5
    stem_width: float = 0.008
    foot_thickness: float = 0.004
    transparent: bool = False
    color: Color = (0.8, 0.8, 0.8)
    name: str = ""
    segments: int = 128

    def __post_init__(self) -> None:
        label = f"{self.kind} {self.name!r}"
        if self.kind not in ("cup", "glass", "stemmed"):
            raise ValueError(f"RoundContainer kind must be cup, glass or stemmed, got {self.kind!r}")
        _check_positive(
            label,
            width_top=self.width_top,
            width_bottom=self.width_bottom,
            height=self.height,
            wall=self.wall,
            bottom=self.bottom,
        )
        if not -1.0 <= self.flare <= 1.0:
            raise ValueError(f"{label}: flare must be in [-1, 1], got {self.flare}")
        if self.segments < 8:
            raise ValueError(f"{label}: segments must be >= 8, got {self.segments}")
        if self.wall >= self.width_top / 2:
            raise ValueError(f"{label}: wall {self.wall} m leaves no cavity at the rim")
        if self.kind == "stemmed":
            _check_positive(
                label,
                bowl_height=self.bowl_height,
                bowl_width=self.bowl_width,
                stem_width=self.stem_width,
                foot_thickness=self.foot_thickness,
            )
            if not 0 < self.belly <= 1:
                raise ValueError(f"{label}: belly must be in (0, 1], got {self.belly}")
            if self.bowl_height + 2 * self.foot_thickness >= self.height:
                raise ValueError(f"{label}: bowl_height leaves no room for the stem and foot")
            if self.bottom >= self.bowl_height * 0.5:
                raise ValueError(f"{label}: bottom is thicker than half the bowl")
            if self.stem_width / 2 >= self.bowl_width / 2 or self.stem_width >= self.width_bottom:
                raise ValueError(f"{label}: stem is wider than the bowl or the foot")
            if self.bowl_width / 2 <= self.wall:
                raise ValueError(f"{label}: wall leaves no cavity in the bowl")
        else:
            if self.bottom >= self.height:
                raise ValueError(f"{label}: bottom {self.bottom} m >= height {self.height} m")
            inner = self._outer_radius(np.array([self.bottom]))[0] - self.wall
            if inner <= 0:
                raise ValueError(f"{label}: wall leaves no cavity at the bottom")
        object.__setattr__(self, "color", tuple(float(c) for c in self.color))

    # -- profile -------------------------------------------------------------------------------

    @property
    def depth(self) -> None:
        """Round containers have no depth (CORSMAL writes -1)."""
        return None

    def _outer_radius(self, z: np.ndarray) -> np.ndarray:
        """Outer radius of a cup or glass at heights ``z`` (m)."""
        rt, rb = self.width_top / 2, self.width_bottom / 2
        s = np.clip(np.asarray(z, float) / self.height, 0.0, 1.0)
        return rb + (rt - rb) * (s + self.flare * s * (1 - s))

    def _wall_heights(self, z0: float, z1: float) -> np.ndarray:
        n = 1 if self.flare == 0 else PROFILE_POINTS
        return np.linspace(z0, z1, n + 1)

    def _bowl(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Stemmed glass: (inner polyline, outer polyline from the stem joint, joint height)."""
        z_rim = self.height
        z_outer0 = self.height - self.bowl_height
        z_in0 = z_outer0 + self.bottom
        z_belly = z_in0 + self.belly * (z_rim - z_in0)
        rb_in = self.bowl_width / 2 - self.wall
        rt_in = self.width_top / 2 - self.wall
        b_in = z_belly - z_in0
        b_out = b_in + self.bottom
        a_out = rb_in + self.wall
        phi = np.linspace(0.0, np.pi / 2, PROFILE_POINTS + 1)
        inner = np.column_stack([rb_in * np.sin(phi), z_belly - b_in * np.cos(phi)])
        r_s = self.stem_width / 2
        phi_join = float(np.arcsin(min(r_s / a_out, 1.0)))
        z_join = z_belly - b_out * np.cos(phi_join)
        phi_o = phi[phi > phi_join + 1e-3]
        outer = np.column_stack([a_out * np.sin(phi_o), z_belly - b_out * np.cos(phi_o)])
        outer = np.vstack([[r_s, z_join], outer])
        if self.belly < 1:
            n_up = 1 if np.isclose(rb_in, rt_in) else 2
            zs = np.linspace(z_belly, z_rim, n_up + 1)[1:]
            r_in_up = np.interp(zs, [z_belly, z_rim], [rb_in, rt_in])
            inner = np.vstack([inner, np.column_stack([r_in_up, zs])])
            outer = np.vstack([outer, np.column_stack([r_in_up + self.wall, zs])])
        if z_join <= 2 * self.foot_thickness:
            raise ValueError(f"stemmed {self.name!r}: the bowl reaches down into the foot")
        return inner, outer, z_join

    def cavity_profile(self) -> np.ndarray:
        """(k, 2) float: the cavity wall ``(r, z)`` from its floor to the rim, m.

        Starts on the axis for a stemmed bowl (a rounded bottom), at the floor's edge otherwise.
        """
        if self.kind == "stemmed":
            return self._bowl()[0]
        z = self._wall_heights(self.bottom, self.height)
        return np.column_stack([self._outer_radius(z) - self.wall, z])

    def outer_profile(self) -> np.ndarray:
        """(k, 2) float: the outer surface ``(r, z)`` from the base to the rim, m."""
        if self.kind == "stemmed":
            _, bowl, z_join = self._bowl()
            rf, ft, rs = self.width_bottom / 2, self.foot_thickness, self.stem_width / 2
            foot = np.array([[rf, 0.0], [rf, ft], [rs, 2 * ft]])
            return np.vstack([foot, bowl])
        z = self._wall_heights(0.0, self.height)
        return np.column_stack([self._outer_radius(z), z])

    def solid_profile(self) -> np.ndarray:
        """(k, 2) float: the closed counter-clockwise ``(r, z)`` loop of the material, m."""
        outer = self.outer_profile()
        cavity = self.cavity_profile()
        loop = [np.array([[0.0, 0.0]]), outer, cavity[::-1]]
        if cavity[0, 0] > 0:
            loop.append(np.array([[0.0, cavity[0, 1]]]))
        loop.append(np.array([[0.0, 0.0]]))
        return np.vstack(loop)

    # -- volumes -------------------------------------------------------------------------------

    @property
    def capacity(self) -> float:
        """Volume of the cavity up to the rim, m^3 (smooth solid of the profile polyline)."""
        p = self.cavity_profile()
        return float(np.sum(frustum_volume(p[:-1, 0], p[1:, 0], np.diff(p[:, 1]))))

    @property
    def outer_volume(self) -> float:
        """Volume enclosed by the outer surface and the rim's plane, m^3 (what silhouettes see)."""
        p = self.outer_profile()
        return float(np.sum(frustum_volume(p[:-1, 0], p[1:, 0], np.diff(p[:, 1]))))

    @property
    def material_volume(self) -> float:
        """Volume of the material (walls, bottom, stem, foot), m^3."""
        return self.outer_volume - self.capacity

    @property
    def cavity_floor(self) -> float:
        """Height of the lowest point of the cavity, m."""
        return float(self.cavity_profile()[0, 1])

    def filling_height(self, fraction: float) -> float:
        """Height of the free surface (container frame, m) when filled to ``fraction`` of capacity.

        Exact for the profile polyline (one cubic per frustum segment).
        """
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"filling fraction must be in [0, 1], got {fraction}")
        return _height_for_volume(self.cavity_profile(), fraction * self.capacity)

    def volume_below(self, z: float) -> float:
        """Cavity volume below height ``z`` (container frame), m^3."""
        return _volume_below(self.cavity_profile(), z)

    # -- meshes --------------------------------------------------------------------------------

    def solid_mesh(self, *, segments: int | None = None) -> trimesh.Trimesh:
        """Watertight mesh of the material, revolved from one closed profile."""
        return revolve_profile(self.solid_profile(), segments or self.segments)

    def outer_mesh(self, *, segments: int | None = None) -> trimesh.Trimesh:
        """Watertight mesh of the outer envelope, closed by the rim's plane."""
        outer = self.outer_profile()
        loop = np.vstack([[[0.0, 0.0]], outer, [[0.0, outer[-1, 1]]], [[0.0, 0.0]]])
        return revolve_profile(loop, segments or self.segments)

    def cavity_mesh(self, *, segments: int | None = None) -> trimesh.Trimesh:
        """Watertight mesh of the cavity up to the rim."""
        return revolve_profile(_close_cavity(self.cavity_profile()), segments or self.segments)

    def filling_mesh(
        self, fraction: float, *, segments: int | None = None, inset: float = 0.0
    ) -> trimesh.Trimesh | None:
        """Watertight mesh of a filling at ``fraction`` of capacity by volume (None when empty).

        Parameters
        ----------
        fraction : float
            In [0, 1].
        inset : float
            Shrink the radii and lift the floor by this much (m); for rendering only, so that the
            filling does not share surfaces with the wall. 0 gives the exact filling.
        """
        if fraction <= 0:
            return None
        z = self.filling_height(fraction)
        prof = _truncate(self.cavity_profile(), z)
        if inset > 0:
            prof = prof.copy()
            prof[:, 0] = np.maximum(prof[:, 0] - inset, 0.0)
            prof[0, 1] += inset
            prof = prof[(prof[:, 1] < z - 1e-12) | (np.arange(len(prof)) == len(prof) - 1)]
            keep = np.concatenate([[True], prof[1:, 0] > 0]) | (np.arange(len(prof)) == len(prof) - 1)
            prof = prof[keep]
        return revolve_profile(_close_cavity(prof), segments or self.segments)


@dataclass(frozen=True)
class BoxContainer:
    """A food box: a cuboid with cardboard walls of uniform thickness.

    Parameters
    ----------
    width : float
        Outer size along x, m (CORSMAL's width at the top and at the bottom).
    depth : float
        Outer size along y, m.
    height : float
        Outer size along z, m.
    wall : float
        Thickness of every wall, the bottom and the lid, m.
    lid : bool
        Closed box (two nested shells) or open at the top (one shell with a rim).
    color : (3,) float
        Linear RGB albedo of the print's base colour.
    name : str
    """

    width: float
    depth: float
    height: float
    wall: float = 0.0004
    lid: bool = True
    color: Color = (0.8, 0.8, 0.8)
    name: str = ""
    transparent: bool = False
    kind: Literal["box"] = "box"

    def __post_init__(self) -> None:
        label = f"box {self.name!r}"
        _check_positive(label, width=self.width, depth=self.depth, height=self.height, wall=self.wall)
        if 2 * self.wall >= min(self.width, self.depth, self.height):
            raise ValueError(f"{label}: wall {self.wall} m leaves no cavity")
        if self.transparent:
            raise ValueError(f"{label}: transparent boxes are not modelled")
        if self.kind != "box":
            raise ValueError(f"{label}: kind must be 'box'")
        object.__setattr__(self, "color", tuple(float(c) for c in self.color))

    @property
    def width_top(self) -> float:
        return self.width

    @property
    def width_bottom(self) -> float:
        return self.width

    @property
    def bottom(self) -> float:
        return self.wall

    @property
    def cavity_floor(self) -> float:
        return self.wall

    @property
    def _inner(self) -> tuple[float, float, float]:
        top = self.height - (self.wall if self.lid else 0.0)
        return self.width - 2 * self.wall, self.depth - 2 * self.wall, top - self.wall

    @property
    def capacity(self) -> float:
        """Volume of the inner cavity, m^3 (CORSMAL annotates boxes by their outer w d h)."""
        w, d, h = self._inner
        return w * d * h

    @property
    def outer_volume(self) -> float:
        return self.width * self.depth * self.height

    @property
    def material_volume(self) -> float:
        return self.outer_volume - self.capacity

    def filling_height(self, fraction: float) -> float:
        """Height of the free surface (container frame, m) at ``fraction`` of capacity."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"filling fraction must be in [0, 1], got {fraction}")
        w, d, h = self._inner
        return self.wall + fraction * h

    def volume_below(self, z: float) -> float:
        w, d, h = self._inner
        return w * d * float(np.clip(z - self.wall, 0.0, h))

    def outer_mesh(self, *, segments: int | None = None) -> trimesh.Trimesh:
        """Watertight cuboid of the outer envelope."""
        return cuboid_mesh(self.width, self.depth, 0.0, self.height)

    def cavity_mesh(self, *, segments: int | None = None) -> trimesh.Trimesh:
        """Watertight cuboid of the inner cavity."""
        w, d, h = self._inner
        return cuboid_mesh(w, d, self.wall, self.wall + h)

    def solid_mesh(self, *, segments: int | None = None) -> trimesh.Trimesh:
        """Watertight mesh of the cardboard.

        Closed box: the outer cuboid plus the cavity cuboid with inward normals (two shells whose
        signed volumes subtract); open box: one shell with a rim, assembled face by face.
        """
        if self.lid:
            mesh = hollow_mesh(cuboid_mesh(self.width, self.depth, 0.0, self.height), self.cavity_mesh())
        else:
            mesh = open_box_mesh(self.width, self.depth, self.height, self.wall, self.wall)
        if not mesh.is_volume:
            raise RuntimeError(f"box {self.name!r}: solid mesh is not a watertight volume")
        return mesh

    def filling_mesh(
        self, fraction: float, *, segments: int | None = None, inset: float = 0.0
    ) -> trimesh.Trimesh | None:
        """Cuboid of a filling at ``fraction`` of capacity (None when empty); see RoundContainer."""
        if fraction <= 0:
            return None
        w, d, _ = self._inner
        z = self.filling_height(fraction)
        return cuboid_mesh(w - 2 * inset, d - 2 * inset, self.wall + inset, z)


Container = Union[RoundContainer, BoxContainer]
"""Any container of this module."""


CCM_CONTAINERS: dict[int, Container] = {
    1: RoundContainer(
        "cup", 0.098, 0.061, 0.119, wall=0.0015, bottom=0.013, flare=0.0,
        color=(0.65, 0.05, 0.05), name="red cup",
    ),
    2: RoundContainer(
        "cup", 0.069, 0.042, 0.072, wall=0.0005, bottom=0.003, flare=0.62,
        color=(0.85, 0.85, 0.82), name="small white cup",
    ),
    3: RoundContainer(
        "cup", 0.069, 0.039, 0.085, wall=0.0008, bottom=0.002, flare=0.45,
        transparent=True, color=(0.95, 0.95, 0.95), name="small transparent cup",
    ),
    4: RoundContainer(
        "glass", 0.088, 0.056, 0.091, wall=0.003, bottom=0.014, flare=0.18,
        transparent=True, color=(0.55, 0.85, 0.55), name="green glass",
    ),
    5: RoundContainer(
        "stemmed", 0.081, 0.067, 0.136, wall=0.0015, bottom=0.004, bowl_height=0.085,
        bowl_width=0.088, belly=0.5, stem_width=0.008, foot_thickness=0.003,
        transparent=True, color=(0.95, 0.95, 0.95), name="wine glass",
    ),
    6: RoundContainer(
        "stemmed", 0.049, 0.059, 0.175, wall=0.0015, bottom=0.004, bowl_height=0.092,
        bowl_width=0.050, belly=0.45, stem_width=0.007, foot_thickness=0.003,
        transparent=True, color=(0.95, 0.95, 0.95), name="champagne flute",
    ),
    7: BoxContainer(0.193, 0.069, 0.241, wall=0.0004, color=(0.85, 0.75, 0.2), name="cereal box"),
    8: BoxContainer(0.135, 0.056, 0.164, wall=0.0004, color=(0.2, 0.3, 0.7), name="biscuit box"),
    9: BoxContainer(0.080, 0.045, 0.131, wall=0.0003, color=(0.15, 0.5, 0.25), name="tea box"),
}
"""The CCM training containers 1..9 as parametric models (dimensions from the annotation)."""


def ccm_container(container_id: int) -> Container:
    """The parametric model of CCM training container ``container_id`` (1..9)."""
    try:
        return CCM_CONTAINERS[int(container_id)]
    except KeyError:
        raise KeyError(f"no CCM container preset {container_id} (have 1..9)") from None


def _random_color(rng: np.random.Generator) -> Color:
    hsv_h, s, v = rng.uniform(0, 1), rng.uniform(0.2, 0.9), rng.uniform(0.25, 0.95)
    import colorsys

    return tuple(float(c) for c in colorsys.hsv_to_rgb(hsv_h, s, v))  # type: ignore[return-value]


def _jitter(rng: np.random.Generator, c: Container, amount: float) -> Container:
    f = lambda: float(rng.uniform(1 - amount, 1 + amount))  # noqa: E731
    if isinstance(c, BoxContainer):
        return replace(c, width=c.width * f(), depth=c.depth * f(), height=c.height * f(),
                       color=_random_color(rng), name=f"{c.name} (varied)")
    kw = dict(width_top=c.width_top * f(), width_bottom=c.width_bottom * f(), height=c.height * f(),
              name=f"{c.name} (varied)")
    if c.kind == "stemmed":
        kw["bowl_height"] = c.bowl_height * kw["height"] / c.height
        kw["bowl_width"] = max(c.bowl_width * f(), 0.8 * kw["width_top"])
    if not c.transparent:
        kw["color"] = _random_color(rng)
    return replace(c, **kw)


def _random_shape(rng: np.random.Generator, kind: ContainerKind) -> Container:
    u = rng.uniform
    if kind == "box":
        return BoxContainer(
            width=u(0.06, 0.22), depth=u(0.035, 0.10), height=u(0.07, 0.30), wall=u(0.0003, 0.0008),
            lid=bool(rng.random() < 0.7), color=_random_color(rng), name="random box",
        )
    if kind == "cup":
        wt = u(0.05, 0.11)
        transparent = bool(rng.random() < 0.25)
        return RoundContainer(
            "cup", wt, wt * u(0.55, 1.0), u(0.06, 0.16), wall=u(0.0004, 0.003),
            bottom=u(0.001, 0.012), flare=u(-0.3, 0.8), transparent=transparent,
            color=(0.95, 0.95, 0.95) if transparent else _random_color(rng), name="random cup",
        )
    if kind == "glass":
        wt = u(0.05, 0.10)
        transparent = bool(rng.random() < 0.85)
        return RoundContainer(
            "glass", wt, wt * u(0.6, 1.08), u(0.07, 0.17), wall=u(0.0015, 0.004),
            bottom=u(0.004, 0.02), flare=u(-0.2, 0.3), transparent=transparent,
            color=(0.9, 0.95, 0.92) if transparent else _random_color(rng), name="random glass",
        )
    wt = u(0.045, 0.095)
    h = u(0.13, 0.24)
    return RoundContainer(
        "stemmed", wt, u(0.055, 0.085), h, wall=u(0.0012, 0.0025), bottom=u(0.002, 0.01),
        bowl_height=h * u(0.4, 0.65), bowl_width=wt * u(1.0, 1.25), belly=u(0.3, 0.8),
        stem_width=u(0.006, 0.012), foot_thickness=u(0.0025, 0.005),
        transparent=bool(rng.random() < 0.95), color=(0.95, 0.95, 0.95), name="random stemmed glass",
    )


def random_container(
    rng: np.random.Generator, *, kind: ContainerKind | None = None, preset_share: float = 0.5
) -> Container:
    """A random container: a varied CCM preset or a freely drawn shape of the same families.

    Parameters
    ----------
    rng : numpy Generator
    kind : {"cup", "glass", "stemmed", "box"}, optional
        Family to draw from; by default cups, glasses and boxes are equally likely (stemmed
        glasses count as glasses).
    preset_share : float
        Probability of varying a CCM preset (+-15 % per dimension) instead of drawing a new shape.

    Returns
    -------
    container : RoundContainer or BoxContainer
    """
    if kind is None:
        kind = str(rng.choice(["cup", "glass", "box"]))  # type: ignore[assignment]
        if kind == "glass" and rng.random() < 0.4:
            kind = "stemmed"
    if kind not in ("cup", "glass", "stemmed", "box"):
        raise ValueError(f"kind must be cup, glass, stemmed or box, got {kind!r}")
    presets = [c for c in CCM_CONTAINERS.values() if c.kind == kind]
    for _ in range(100):
        try:
            if presets and rng.random() < preset_share:
                return _jitter(rng, presets[int(rng.integers(len(presets)))], 0.15)
            return _random_shape(rng, kind)
        except ValueError:
            continue  # an invalid combination (e.g. stem wider than the foot): draw again
    raise RuntimeError(f"could not draw a valid {kind} in 100 tries")

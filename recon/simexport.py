"""Fitted containers as rigid bodies for simulators: solid-walled meshes, filling, inertia, files.

Units and frames
----------------
Everything is SI: lengths in metres, masses in kilograms, densities in kg/m^3, inertia tensors
in kg m^2. Meshes, centres of mass and inertia tensors are given in the **container frame**: the
origin is the centre of the base (the lowest point of the outer surface on the axis), ``z`` runs
up the axis, and a box's width runs along ``x`` and its depth along ``y`` (the frame of
:mod:`recon.primitives` and of the synthetic containers). Inertia tensors are taken **about the
body's centre of mass**, with the container frame's axes. The fitted pose (4, 4), container to
world (the CCM calibration frame), is carried along: mesh files may be written in the world frame
(``frame="world"``), and every export records it in ``export.json``; the URDF, MJCF and SDF place
the body upright with its base on ``z = 0`` so that it rests on a ground plane there.

An export is two bodies: the container's material (solid walls and bottom, a watertight mesh)
and the filling (the cavity below the free surface, its own watertight mesh, welded to the
container). Collision geometry of the concave container is a set of convex hulls found by
approximate convex decomposition (CoACD); the filling has none (it is inside the container).

The module takes plain inputs — an outer profile of revolution with wall and bottom thickness,
or a box — so that any fitted primitive can be exported (:func:`shell_from_primitive`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

import numpy as np
import trimesh

from .meshes import cuboid_mesh, hollow_mesh, frustum_volume, open_box_mesh, revolve_profile

__all__ = [
    "RevolvedShell",
    "BoxShell",
    "Shell",
    "BodyInertia",
    "SimContainer",
    "ExportFormat",
    "EXPORT_FORMATS",
    "shell_from_primitive",
    "primitive_to_dict",
    "primitive_from_dict",
    "shell_from_dict",
    "shell_to_dict",
    "body_inertia",
    "combine_inertia",
    "convex_decomposition",
    "build_sim_container",
    "write_sim_container",
    "ExportError",
]

ExportFormat = Literal["obj", "stl", "glb", "ply", "urdf", "mjcf", "sdf"]
EXPORT_FORMATS: tuple[str, ...] = ("obj", "stl", "glb", "ply", "urdf", "mjcf", "sdf")

EXPORT_VERSION = 1
"""Version of the ``export.json`` layout."""


class ExportError(ValueError):
    """A container that cannot be exported, with the reason."""


# -- shells ------------------------------------------------------------------------------------


def _as_profile(profile: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ExportError(f"{name} must be an (m, 2) array of (r, z) with m >= 2, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ExportError(f"{name} has non-finite values")
    if np.any(p[:, 0] < 0):
        raise ExportError(f"{name} has negative radii")
    if np.any(np.diff(p[:, 1]) < 0):
        raise ExportError(f"{name} must run from the bottom up (z non-decreasing)")
    if p[-1, 1] - p[0, 1] <= 0:
        raise ExportError(f"{name} has no height")
    return p


def _volume_below(profile: np.ndarray, z: float) -> float:
    """Volume of the smooth solid of revolution of a polyline ``(k, 2)`` below height ``z``."""
    r, zz = profile[:, 0], profile[:, 1]
    z = float(np.clip(z, zz[0], zz[-1]))
    keep = zz < z
    pr = np.vstack([profile[keep], [[np.interp(z, zz, r), z]]])
    return float(np.sum(frustum_volume(pr[:-1, 0], pr[1:, 0], np.diff(pr[:, 1]))))


def _close_along_axis(profile: np.ndarray) -> np.ndarray:
    """Close a wall polyline (bottom to top) along the axis into a counter-clockwise loop."""
    pts = [profile]
    if profile[0, 0] > 0:
        pts.insert(0, [[0.0, profile[0, 1]]])
    pts.append([[0.0, profile[-1, 1]]])
    return np.vstack(pts)


@dataclass(frozen=True)
class RevolvedShell:
    """A round container: a solid of revolution with real walls and a bottom.

    Parameters
    ----------
    outer : (m, 2) float
        Outer surface ``(r, z)`` from the base up to the rim, m, ``z`` non-decreasing.
    cavity : (k, 2) float
        Cavity wall ``(r, z)`` from its floor up to the rim, m (see :meth:`from_outer`).
    segments : int
        Angular sections of the meshes.
    """

    outer: np.ndarray
    cavity: np.ndarray
    segments: int = 96

    def __post_init__(self) -> None:
        outer = _as_profile(self.outer, "outer profile")
        cavity = _as_profile(self.cavity, "cavity profile")
        if outer[0, 1] != 0.0:
            raise ExportError(f"outer profile must start at z = 0 (the base), got z = {outer[0, 1]}")
        if cavity[0, 1] <= outer[0, 1]:
            raise ExportError("cavity floor must lie above the base (a bottom of positive thickness)")
        if not np.isclose(cavity[-1, 1], outer[-1, 1], atol=1e-9):
            raise ExportError("cavity and outer profile must end at the same rim height")
        r_out = np.interp(cavity[:, 1], outer[:, 1], outer[:, 0])
        if np.any(cavity[:, 0] >= r_out - 1e-6):
            raise ExportError("cavity reaches the outer surface: no wall left")
        if cavity[-1, 0] <= 0:
            raise ExportError("cavity has no opening at the rim")
        if self.segments < 8:
            raise ExportError(f"segments must be >= 8, got {self.segments}")
        object.__setattr__(self, "outer", outer)
        object.__setattr__(self, "cavity", cavity)

    @classmethod
    def from_outer(
        cls, outer: np.ndarray, *, wall: float, bottom: float, stem_height: float = 0.0,
        segments: int = 96,
    ) -> "RevolvedShell":
        """Shell of uniform horizontal wall thickness ``wall`` with a flat floor.

        The cavity wall is the outer profile moved inward by ``wall`` (horizontally, as CORSMAL
        and :mod:`recon.primitives` measure it) from ``z = stem_height + bottom`` up to the rim;
        where that leaves no radius (a narrow stem or a rounded base), the cavity starts on the
        axis where the offset radius reaches zero, as in ``Revolution.capacity``.
        """
        outer = _as_profile(outer, "outer profile")
        if not (np.isfinite(wall) and wall > 0 and np.isfinite(bottom) and bottom > 0):
            raise ExportError(f"wall and bottom must be positive, got wall={wall}, bottom={bottom}")
        outer = outer - [0.0, outer[0, 1]]
        z_rim = outer[-1, 1]
        z0 = float(stem_height) + float(bottom)
        if not 0 <= stem_height or z0 >= z_rim:
            raise ExportError(f"floor at {z0} m (stem {stem_height} + bottom {bottom}) is not below "
                              f"the rim at {z_rim} m")
        zs = np.concatenate([[z0], outer[outer[:, 1] > z0, 1]])
        r = np.interp(zs, outer[:, 1], outer[:, 0]) - wall
        if r[-1] <= 0:
            raise ExportError(f"wall {wall} m leaves no opening at the rim")
        if np.any(r <= 0):
            k = int(np.nonzero(r <= 0)[0][-1])  # the last point without cavity
            if np.any(r[:k] > 0):
                raise ExportError(f"wall {wall} m closes the cavity part way up (a neck narrower "
                                  "than the walls)")
            zc = zs[k] + (zs[k + 1] - zs[k]) * (-r[k]) / (r[k + 1] - r[k])
            zs, r = np.concatenate([[zc], zs[k + 1:]]), np.concatenate([[0.0], r[k + 1:]])
        return cls(outer=outer, cavity=np.column_stack([r, zs]), segments=segments)

    @property
    def height(self) -> float:
        return float(self.outer[-1, 1])

    @property
    def cavity_floor(self) -> float:
        return float(self.cavity[0, 1])

    @property
    def capacity(self) -> float:
        """Cavity volume up to the rim of the smooth solid, m^3."""
        return _volume_below(self.cavity, self.height)

    def solid_profile(self) -> np.ndarray:
        """Closed counter-clockwise ``(r, z)`` loop of the material."""
        loop = [[[0.0, 0.0]], self.outer, self.cavity[::-1]]
        if self.cavity[0, 0] > 0:
            loop.append([[0.0, self.cavity[0, 1]]])
        return np.vstack(loop)

    def solid_mesh(self, segments: int | None = None) -> trimesh.Trimesh:
        return revolve_profile(self.solid_profile(), segments or self.segments)

    def cavity_mesh(self, segments: int | None = None) -> trimesh.Trimesh:
        return revolve_profile(_close_along_axis(self.cavity), segments or self.segments)

    def filling_height(self, fraction: float) -> float:
        """Height of the free surface at ``fraction`` of the capacity by volume, m."""
        from scipy.optimize import brentq

        target = fraction * self.capacity
        if fraction <= 0:
            return self.cavity_floor
        if fraction >= 1:
            return self.height
        return float(brentq(lambda z: _volume_below(self.cavity, z) - target,
                            self.cavity_floor, self.height, xtol=1e-12))

    def filling_mesh(self, fraction: float, segments: int | None = None) -> trimesh.Trimesh | None:
        if fraction <= 0:
            return None
        z = self.filling_height(fraction)
        c = self.cavity
        prof = np.vstack([c[c[:, 1] < z], [[np.interp(z, c[:, 1], c[:, 0]), z]]])
        return revolve_profile(_close_along_axis(prof), segments or self.segments)


@dataclass(frozen=True)
class BoxShell:
    """A box: a cuboid with walls ``wall`` thick, a bottom ``bottom`` thick, open or with a lid.

    Parameters
    ----------
    width, depth, height : float
        Outer sizes along x, y, z, m.
    wall : float
        Side wall thickness (and the lid's), m.
    bottom : float
        Bottom thickness, m (defaults to ``wall``).
    lid : bool
        Closed box (the cavity is sealed) or open at the top.
    """

    width: float
    depth: float
    height: float
    wall: float
    bottom: float | None = None
    lid: bool = False

    def __post_init__(self) -> None:
        b = self.wall if self.bottom is None else self.bottom
        vals = dict(width=self.width, depth=self.depth, height=self.height, wall=self.wall, bottom=b)
        for k, v in vals.items():
            if not (np.isfinite(v) and v > 0):
                raise ExportError(f"box {k} must be positive and finite, got {v}")
        if 2 * self.wall >= min(self.width, self.depth) or b + (self.wall if self.lid else 0) >= self.height:
            raise ExportError("box walls leave no cavity")
        object.__setattr__(self, "bottom", float(b))

    @property
    def _inner(self) -> tuple[float, float, float, float]:
        top = self.height - (self.wall if self.lid else 0.0)
        return self.width - 2 * self.wall, self.depth - 2 * self.wall, float(self.bottom), top

    @property
    def cavity_floor(self) -> float:
        return float(self.bottom)

    @property
    def capacity(self) -> float:
        w, d, z0, z1 = self._inner
        return w * d * (z1 - z0)

    def solid_mesh(self, segments: int | None = None) -> trimesh.Trimesh:
        if self.lid:
            mesh = hollow_mesh(cuboid_mesh(self.width, self.depth, 0.0, self.height), self.cavity_mesh())
        else:
            mesh = open_box_mesh(self.width, self.depth, self.height, self.wall, float(self.bottom))
        if not mesh.is_volume:
            raise RuntimeError("box solid mesh is not a watertight volume")
        return mesh

    def cavity_mesh(self, segments: int | None = None) -> trimesh.Trimesh:
        w, d, z0, z1 = self._inner
        return cuboid_mesh(w, d, z0, z1)

    def filling_height(self, fraction: float) -> float:
        w, d, z0, z1 = self._inner
        return z0 + float(np.clip(fraction, 0.0, 1.0)) * (z1 - z0)

    def filling_mesh(self, fraction: float, segments: int | None = None) -> trimesh.Trimesh | None:
        if fraction <= 0:
            return None
        w, d, z0, _ = self._inner
        return cuboid_mesh(w, d, z0, self.filling_height(fraction))


Shell = Union[RevolvedShell, BoxShell]


def shell_to_dict(shell: Shell) -> dict[str, Any]:
    """JSON-able description of a shell (the ``shell`` entry of ``export.json``)."""
    if isinstance(shell, BoxShell):
        return {"kind": "box", "width": shell.width, "depth": shell.depth, "height": shell.height,
                "wall": shell.wall, "bottom": shell.bottom, "lid": shell.lid}
    return {"kind": "revolved", "outer": shell.outer.tolist(), "cavity": shell.cavity.tolist(),
            "segments": shell.segments}


def shell_from_dict(d: dict[str, Any]) -> Shell:
    """Inverse of :func:`shell_to_dict`; also takes ``{"kind": "revolved", "outer", "wall",
    "bottom"}`` (the cavity derived by :meth:`RevolvedShell.from_outer`)."""
    kind = d.get("kind")
    try:
        if kind == "box":
            return BoxShell(float(d["width"]), float(d["depth"]), float(d["height"]), float(d["wall"]),
                            None if d.get("bottom") is None else float(d["bottom"]), bool(d.get("lid", False)))
        if kind == "revolved":
            seg = int(d.get("segments", 96))
            if "cavity" in d:
                return RevolvedShell(np.asarray(d["outer"], float), np.asarray(d["cavity"], float), seg)
            return RevolvedShell.from_outer(np.asarray(d["outer"], float), wall=float(d["wall"]),
                                            bottom=float(d["bottom"]), segments=seg)
    except KeyError as e:
        raise ExportError(f"shell description lacks {e.args[0]!r}") from None
    raise ExportError(f"shell kind must be 'revolved' or 'box', got {kind!r}")


def shell_from_primitive(
    primitive: Any, *, wall: float, bottom: float, lid: bool = False, segments: int = 96
) -> Shell:
    """The solid-walled shell of a fitted primitive's outer surface (duck-typed).

    A primitive with a ``depth`` (``recon.primitives.Box``) gives a :class:`BoxShell`; one with
    ``profile() -> (z, r)`` (Cylinder, Frustum, Revolution) gives a :class:`RevolvedShell` of
    that outer profile, its floor at ``stem_height + bottom`` (the cavity its
    ``capacity(wall=..., bottom=...)`` measures).

    Parameters
    ----------
    primitive : recon.primitives.Cylinder, Frustum, Box or Revolution
        Only its outer dimensions are read; its pose is not (pass ``primitive.pose`` on).
    wall, bottom : float
        Horizontal wall and bottom thickness, m (the same as used for its capacity).
    lid : bool
        Boxes: closed by a lid ``wall`` thick.
    """
    depth = getattr(primitive, "depth", None)
    if isinstance(depth, (int, float)) and depth > 0:
        width = getattr(primitive, "width", None) or primitive.width_top
        return BoxShell(float(width), float(depth), float(primitive.height), wall, bottom, lid)
    prof = getattr(primitive, "profile", None)
    if callable(prof):
        z, r = prof()
        outer = np.column_stack([np.asarray(r, float), np.asarray(z, float)])
        return RevolvedShell.from_outer(outer, wall=wall, bottom=bottom,
                                        stem_height=float(getattr(primitive, "stem_height", 0.0)),
                                        segments=segments)
    raise ExportError(f"cannot export a {type(primitive).__name__}: neither a box (depth) nor a "
                      "profile of revolution (profile() -> (z, r))")


_PRIMITIVE_FIELDS = {
    "Cylinder": ("radius", "height"),
    "Frustum": ("radius_bottom", "radius_top", "height"),
    "Box": ("width", "depth", "height"),
    "Revolution": ("z", "radius", "stem_height"),
}


def primitive_to_dict(primitive: Any) -> dict[str, Any]:
    """JSON-able ``{"type": "Frustum", <dimensions>, "pose": (4, 4)}`` of a recon.primitives shape."""
    name = type(primitive).__name__
    if name not in _PRIMITIVE_FIELDS:
        raise ExportError(f"not a recon.primitives shape: {name}")
    d: dict[str, Any] = {"type": name}
    for k in _PRIMITIVE_FIELDS[name]:
        v = getattr(primitive, k)
        d[k] = np.asarray(v, float).tolist() if np.ndim(v) else float(v)
    d["pose"] = np.asarray(primitive.pose, float).tolist()
    return d


def primitive_from_dict(d: dict[str, Any]) -> Any:
    """Inverse of :func:`primitive_to_dict` (raises :class:`ExportError` naming what is wrong)."""
    from . import primitives

    name = d.get("type") if isinstance(d, dict) else None
    if name not in _PRIMITIVE_FIELDS:
        raise ExportError(f"primitive type must be one of {', '.join(_PRIMITIVE_FIELDS)}, got {name!r}")
    try:
        kw = {k: (np.asarray(d[k], float) if k in ("z", "radius") and name == "Revolution" else float(d[k]))
              for k in _PRIMITIVE_FIELDS[name] if k in d or k != "stem_height"}
        return getattr(primitives, name)(**kw, pose=np.asarray(d.get("pose", np.eye(4)), float))
    except KeyError as e:
        raise ExportError(f"{name} lacks {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise ExportError(f"bad {name}: {e}") from None


# -- mass properties ---------------------------------------------------------------------------


@dataclass(frozen=True)
class BodyInertia:
    """Mass properties of a rigid body.

    Attributes
    ----------
    mass : float
        kg.
    com : (3,) float
        Centre of mass, m, container frame.
    inertia : (3, 3) float
        Inertia tensor about the centre of mass, kg m^2, container-frame axes.
    """

    mass: float
    com: np.ndarray
    inertia: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {"mass": self.mass, "com": self.com.tolist(), "inertia": self.inertia.tolist()}


def body_inertia(mesh: trimesh.Trimesh, density: float) -> BodyInertia:
    """Mass, centre of mass and inertia about it of a watertight mesh of uniform ``density``."""
    if not mesh.is_volume:
        raise ExportError("mass properties need a watertight mesh")
    props = trimesh.triangles.mass_properties(mesh.triangles, density=float(density))
    return BodyInertia(float(props.mass), np.asarray(props.center_mass, float).copy(),
                       np.asarray(props.inertia, float).copy())


def combine_inertia(bodies: list[BodyInertia]) -> BodyInertia:
    """One rigid body of several (parallel-axis theorem)."""
    m = sum(b.mass for b in bodies)
    if m <= 0:
        return BodyInertia(0.0, np.zeros(3), np.zeros((3, 3)))
    com = sum(b.mass * b.com for b in bodies) / m
    inertia = np.zeros((3, 3))
    for b in bodies:
        dv = b.com - com
        inertia += b.inertia + b.mass * (dv @ dv * np.eye(3) - np.outer(dv, dv))
    return BodyInertia(float(m), com, inertia)


# -- collision ---------------------------------------------------------------------------------


def convex_decomposition(
    mesh: trimesh.Trimesh,
    *,
    threshold: float = 0.08,
    max_hulls: int = 16,
    resolution: int = 1000,
    seed: int = 0,
) -> list[trimesh.Trimesh]:
    """Convex hulls approximating a concave watertight mesh (CoACD).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    threshold : float
        CoACD's concavity threshold (smaller: more, tighter hulls, slower).
    max_hulls : int
        Upper bound on the number of hulls (CoACD merges beyond it).
    resolution : int
        Sampling resolution of CoACD's concavity metric.
    seed : int
        CoACD's random seed (the result depends only on it and the mesh).

    Returns
    -------
    hulls : list of trimesh.Trimesh
        Convex, watertight, in the mesh's frame.
    """
    import coacd

    coacd.set_log_level("error")
    # Short tree search: thin walls need many cuts, but the rest contact only needs the outline;
    # these settings take ~1-3 s for a cup on one core.
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32)),
        threshold=threshold, max_convex_hull=max_hulls, preprocess_mode="off", resolution=resolution,
        mcts_nodes=10, mcts_iterations=50, mcts_max_depth=2, seed=seed,
    )
    hulls = [trimesh.Trimesh(v, f).convex_hull for v, f in parts]
    return [h for h in hulls if h.volume > 0]


# -- the export model --------------------------------------------------------------------------


@dataclass(frozen=True)
class SimContainer:
    """A container ready to be written for a simulator (see the module docstring for frames).

    Attributes
    ----------
    shell : RevolvedShell or BoxShell
    name : str
    solid : trimesh.Trimesh
        Watertight mesh of the material, container frame.
    filling : trimesh.Trimesh or None
        Watertight mesh of the filling, container frame (None when empty).
    hulls : list of trimesh.Trimesh
        Convex collision hulls of the container, container frame.
    container : BodyInertia
    filling_inertia : BodyInertia or None
    pose : (4, 4) float
        Container to world.
    fill_fraction : float
        Filling volume / capacity.
    filling_density, material_density : float
        kg/m^3.
    filling_height : float
        Free surface height, m, container frame.
    seconds : dict
        Time spent per step.
    source : dict
        Provenance.
    rgba, filling_rgba : (4,) float
        Display colours in [0, 1].
    """

    shell: Shell
    name: str
    solid: trimesh.Trimesh
    filling: trimesh.Trimesh | None
    hulls: list[trimesh.Trimesh]
    container: BodyInertia
    filling_inertia: BodyInertia | None
    pose: np.ndarray
    fill_fraction: float
    filling_density: float
    material_density: float
    filling_height: float
    seconds: dict[str, float] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    rgba: tuple[float, float, float, float] = (0.75, 0.78, 0.85, 1.0)
    filling_rgba: tuple[float, float, float, float] = (0.25, 0.45, 0.9, 0.8)

    @property
    def total(self) -> BodyInertia:
        """Container and filling as one rigid body."""
        bodies = [self.container] + ([self.filling_inertia] if self.filling_inertia else [])
        return combine_inertia(bodies)

    @property
    def capacity(self) -> float:
        """Cavity volume of the mesh, m^3."""
        return float(self.shell.cavity_mesh().volume)

    def summary(self) -> dict[str, Any]:
        return {
            "version": EXPORT_VERSION,
            "name": self.name,
            "units": {"length": "m", "mass": "kg", "density": "kg/m^3", "inertia": "kg m^2"},
            "frame": ("container frame: origin at the centre of the base, z up the axis, a box's "
                      "width along x; inertia about each body's centre of mass, container axes"),
            "pose": np.asarray(self.pose).tolist(),
            "shell": shell_to_dict(self.shell),
            "capacity_m3": self.capacity,
            "fill_fraction": self.fill_fraction,
            "filling_height": self.filling_height,
            "material_density": self.material_density,
            "filling_density": self.filling_density,
            "container": self.container.to_dict(),
            "filling": self.filling_inertia.to_dict() if self.filling_inertia else None,
            "total": self.total.to_dict(),
            "collision_hulls": len(self.hulls),
            "seconds": self.seconds,
            "source": self.source,
        }


def build_sim_container(
    shell: Shell,
    *,
    pose: np.ndarray | None = None,
    fill_fraction: float = 0.0,
    filling_density: float = 0.0,
    material_density: float = 1000.0,
    container_mass: float | None = None,
    collision: Literal["coacd", "hull", "none"] = "coacd",
    collision_segments: int = 32,
    coacd_threshold: float = 0.08,
    max_hulls: int = 16,
    name: str = "container",
    source: dict[str, Any] | None = None,
    rgba: tuple[float, float, float, float] = (0.75, 0.78, 0.85, 1.0),
    filling_rgba: tuple[float, float, float, float] = (0.25, 0.45, 0.9, 0.8),
) -> SimContainer:
    """Meshes, mass properties and collision hulls of a container and its filling.

    Parameters
    ----------
    shell : RevolvedShell or BoxShell
    pose : (4, 4) float, optional
        Container to world (identity by default).
    fill_fraction : float
        Filling volume as a fraction of the capacity, in [0, 1] (CCM levels: 0, 0.5, 0.9).
    filling_density : float
        kg/m^3 (e.g. ``fusion.mass.FILLING_DENSITIES``); 0 with a positive fraction gives a
        massless filling body.
    material_density : float
        Density of the container's material, kg/m^3 (ignored when ``container_mass`` is given).
    container_mass : float, optional
        Mass of the empty container, kg; sets the material density.
    collision : {"coacd", "hull", "none"}
        Convex decomposition (CoACD), a single convex hull, or none (for mesh files only). A
        closed box is always its hull.
    collision_segments : int
        Angular sections of the round solid that is decomposed (coarser than the visual mesh:
        the hulls need its outline, not its facets).
    coacd_threshold, max_hulls : float, int
        See :func:`convex_decomposition`.
    name : str
    source : dict, optional
        Provenance written to ``export.json`` (recording, estimator, ...).
    rgba, filling_rgba : (4,) float
        Display colours of the container and the filling, in [0, 1].
    """
    if not 0.0 <= fill_fraction <= 1.0:
        raise ExportError(f"fill_fraction must be in [0, 1], got {fill_fraction}")
    if filling_density < 0 or material_density <= 0:
        raise ExportError("densities must be positive (filling: >= 0)")
    pose = np.eye(4) if pose is None else np.asarray(pose, float)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ExportError(f"pose must be a finite (4, 4) matrix, got shape {pose.shape}")
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    solid = shell.solid_mesh()
    filling = shell.filling_mesh(fill_fraction)
    seconds["meshes"] = time.perf_counter() - t
    if container_mass is not None:
        if not container_mass > 0:
            raise ExportError(f"container_mass must be positive, got {container_mass}")
        material_density = float(container_mass) / float(solid.volume)
    t = time.perf_counter()
    inertia = body_inertia(solid, material_density)
    f_inertia = body_inertia(filling, filling_density) if filling is not None else None
    seconds["inertia"] = time.perf_counter() - t
    t = time.perf_counter()
    if collision == "none":
        hulls = []
    elif (isinstance(shell, BoxShell) and shell.lid) or collision == "hull":
        hulls = [solid.convex_hull]
    else:
        coarse = shell.solid_mesh(collision_segments) if isinstance(shell, RevolvedShell) else solid
        hulls = convex_decomposition(coarse, threshold=coacd_threshold, max_hulls=max_hulls)
        if not hulls:
            raise ExportError("convex decomposition returned no hulls")
    seconds["collision"] = time.perf_counter() - t
    h = shell.filling_height(fill_fraction) if fill_fraction > 0 else shell.cavity_floor
    return SimContainer(shell=shell, name=name, solid=solid, filling=filling, hulls=hulls,
                        container=inertia, filling_inertia=f_inertia, pose=pose,
                        fill_fraction=float(fill_fraction), filling_density=float(filling_density),
                        material_density=float(material_density), filling_height=float(h),
                        seconds=seconds, source=dict(source or {}),
                        rgba=tuple(map(float, rgba)), filling_rgba=tuple(map(float, filling_rgba)))


# -- writers -----------------------------------------------------------------------------------

def _fmt(x: Any) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(x))


def _colored(mesh: trimesh.Trimesh, rgba: tuple[float, ...]) -> trimesh.Trimesh:
    m = mesh.copy()
    m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.array(rgba) * 255)
    return m


def _write_meshes(sc: SimContainer, d: Path, ext: str, frame: str) -> list[str]:
    T = np.asarray(sc.pose) if frame == "world" else np.eye(4)
    files = []
    parts = [("container", sc.solid, sc.rgba), ("filling", sc.filling, sc.filling_rgba)]
    if ext == "glb":
        scene = trimesh.Scene()
        for name, mesh, rgba in parts:
            if mesh is not None:
                scene.add_geometry(_colored(mesh, rgba), node_name=name, geom_name=name, transform=T)
        scene.export(d / f"{sc.name}.glb")
        return [f"{sc.name}.glb"]
    for name, mesh, rgba in parts:
        if mesh is None:
            continue
        m = _colored(mesh, rgba)
        m.apply_transform(T)
        fn = f"{name}.{ext}"
        m.export(d / fn)
        files.append(fn)
    return files


def _write_sim_meshes(sc: SimContainer, d: Path) -> tuple[list[str], str, str | None]:
    (d / "meshes").mkdir()
    files = []
    visual = "meshes/container.obj"
    sc.solid.export(d / visual)
    files.append(visual)
    filling = None
    if sc.filling is not None:
        filling = "meshes/filling.obj"
        sc.filling.export(d / filling)
        files.append(filling)
    for i, h in enumerate(sc.hulls):
        fn = f"meshes/collision_{i:02d}.obj"
        h.export(d / fn)
        files.append(fn)
    return files, visual, filling


def _indent(elem: ET.Element) -> str:
    ET.indent(elem, space="  ")
    return ET.tostring(elem, encoding="unicode")


def _urdf(sc: SimContainer, visual: str, filling: str | None) -> str:
    robot = ET.Element("robot", name=sc.name)
    robot.append(ET.Comment(" units: m, kg, kg m^2; link frame = container frame (base centre, z up); "
                            "inertial origin at the centre of mass "))

    def link(name: str, body: BodyInertia, mesh: str, rgba: tuple[float, ...], hulls: list[str]) -> None:
        ln = ET.SubElement(robot, "link", name=name)
        inert = ET.SubElement(ln, "inertial")
        ET.SubElement(inert, "origin", xyz=_fmt(body.com), rpy="0 0 0")
        ET.SubElement(inert, "mass", value=f"{body.mass:.9g}")
        I = body.inertia
        ET.SubElement(inert, "inertia", ixx=f"{I[0, 0]:.9g}", ixy=f"{I[0, 1]:.9g}", ixz=f"{I[0, 2]:.9g}",
                      iyy=f"{I[1, 1]:.9g}", iyz=f"{I[1, 2]:.9g}", izz=f"{I[2, 2]:.9g}")
        vis = ET.SubElement(ln, "visual")
        ET.SubElement(vis, "origin", xyz="0 0 0", rpy="0 0 0")
        ET.SubElement(ET.SubElement(vis, "geometry"), "mesh", filename=mesh)
        mat = ET.SubElement(vis, "material", name=f"{name}_material")
        ET.SubElement(mat, "color", rgba=_fmt(rgba))
        for h in hulls:
            col = ET.SubElement(ln, "collision")
            ET.SubElement(col, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(ET.SubElement(col, "geometry"), "mesh", filename=h)

    hulls = [f"meshes/collision_{i:02d}.obj" for i in range(len(sc.hulls))]
    link("container", sc.container, visual, sc.rgba, hulls)
    if filling is not None and sc.filling_inertia is not None:
        link("filling", sc.filling_inertia, filling, sc.filling_rgba, [])
        j = ET.SubElement(robot, "joint", name="filling_joint", type="fixed")
        ET.SubElement(j, "parent", link="container")
        ET.SubElement(j, "child", link="filling")
        ET.SubElement(j, "origin", xyz="0 0 0", rpy="0 0 0")
    return '<?xml version="1.0"?>\n' + _indent(robot) + "\n"


def _mjcf(sc: SimContainer, visual: str, filling: str | None) -> str:
    root = ET.Element("mujoco", model=sc.name)
    root.append(ET.Comment(" units: m, kg, kg m^2; body frame = container frame (base centre, z up); "
                           "explicit inertials about the centre of mass; collision = convex hulls (group 3) "))
    ET.SubElement(root, "compiler", angle="radian", meshdir=".", inertiafromgeom="false")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "mesh", name=f"{sc.name}_visual", file=visual)
    if filling is not None:
        ET.SubElement(asset, "mesh", name=f"{sc.name}_filling_visual", file=filling)
    for i in range(len(sc.hulls)):
        ET.SubElement(asset, "mesh", name=f"{sc.name}_collision_{i:02d}", file=f"meshes/collision_{i:02d}.obj")
    world = ET.SubElement(root, "worldbody")
    body = ET.SubElement(world, "body", name=sc.name, pos="0 0 0")
    ET.SubElement(body, "freejoint", name=f"{sc.name}_free")

    def inertial(parent: ET.Element, b: BodyInertia) -> None:
        I = b.inertia
        ET.SubElement(parent, "inertial", pos=_fmt(b.com), mass=f"{b.mass:.9g}",
                      fullinertia=_fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))

    inertial(body, sc.container)
    ET.SubElement(body, "geom", name=f"{sc.name}_visual", type="mesh", mesh=f"{sc.name}_visual",
                  contype="0", conaffinity="0", group="1", rgba=_fmt(sc.rgba))
    for i in range(len(sc.hulls)):
        ET.SubElement(body, "geom", name=f"{sc.name}_collision_{i:02d}", type="mesh",
                      mesh=f"{sc.name}_collision_{i:02d}", group="3", rgba="0.9 0.4 0.2 0.4")
    if filling is not None and sc.filling_inertia is not None:
        fb = ET.SubElement(body, "body", name=f"{sc.name}_filling", pos="0 0 0")
        # A massless filling would make MuJoCo reject the body; it is then left out.
        if sc.filling_inertia.mass > 0:
            inertial(fb, sc.filling_inertia)
            ET.SubElement(fb, "geom", name=f"{sc.name}_filling_visual", type="mesh",
                          mesh=f"{sc.name}_filling_visual", contype="0", conaffinity="0", group="1",
                          rgba=_fmt(sc.filling_rgba))
        else:
            body.remove(fb)
    return _indent(root) + "\n"


def _sdf(sc: SimContainer, visual: str, filling: str | None) -> str:
    sdf = ET.Element("sdf", version="1.9")
    model = ET.SubElement(sdf, "model", name=sc.name)
    model.append(ET.Comment(" units: m, kg, kg m^2; link frame = container frame (base centre, z up); "
                            "inertial pose at the centre of mass "))
    ET.SubElement(model, "pose").text = "0 0 0 0 0 0"

    def link(name: str, b: BodyInertia, mesh: str, rgba: tuple[float, ...], hulls: list[str]) -> None:
        ln = ET.SubElement(model, "link", name=name)
        inert = ET.SubElement(ln, "inertial")
        ET.SubElement(inert, "pose").text = _fmt(b.com) + " 0 0 0"
        ET.SubElement(inert, "mass").text = f"{b.mass:.9g}"
        it = ET.SubElement(inert, "inertia")
        I = b.inertia
        for k, (i, j) in {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2),
                          "izz": (2, 2)}.items():
            ET.SubElement(it, k).text = f"{I[i, j]:.9g}"
        vis = ET.SubElement(ln, "visual", name=f"{name}_visual")
        ET.SubElement(ET.SubElement(ET.SubElement(vis, "geometry"), "mesh"), "uri").text = mesh
        mat = ET.SubElement(vis, "material")
        ET.SubElement(mat, "diffuse").text = _fmt(rgba)
        for k, h in enumerate(hulls):
            col = ET.SubElement(ln, "collision", name=f"{name}_collision_{k:02d}")
            ET.SubElement(ET.SubElement(ET.SubElement(col, "geometry"), "mesh"), "uri").text = h

    hulls = [f"meshes/collision_{i:02d}.obj" for i in range(len(sc.hulls))]
    link("container", sc.container, visual, sc.rgba, hulls)
    if filling is not None and sc.filling_inertia is not None:
        link("filling", sc.filling_inertia, filling, sc.filling_rgba, [])
        j = ET.SubElement(model, "joint", name="filling_joint", type="fixed")
        ET.SubElement(j, "parent").text = "container"
        ET.SubElement(j, "child").text = "filling"
    return '<?xml version="1.0"?>\n' + _indent(sdf) + "\n"


def write_sim_container(
    sc: SimContainer,
    out: str | os.PathLike,
    *,
    format: ExportFormat,
    frame: Literal["container", "world"] = "container",
    overwrite: bool = False,
) -> list[Path]:
    """Write a container for a simulator into the folder ``out``, atomically.

    Everything goes into a temporary folder beside ``out`` that is renamed into place once
    complete: a failure leaves nothing behind.

    Parameters
    ----------
    sc : SimContainer
    out : path
        Folder to create (must not exist, or be empty, unless ``overwrite``).
    format : {"obj", "stl", "glb", "ply", "urdf", "mjcf", "sdf"}
        Mesh formats write ``container.<ext>`` and ``filling.<ext>`` (glb: one scene with both);
        ``urdf`` writes ``<name>.urdf``, ``mjcf`` ``<name>.xml``, ``sdf`` ``model.sdf`` and
        ``model.config``, each with ``meshes/`` (visual meshes and collision hulls, OBJ).
        All write ``export.json`` (units, frame, pose, masses, inertia, provenance).
    frame : {"container", "world"}
        Frame of the mesh formats' vertices (the simulator formats are always in the container
        frame, upright on ``z = 0``).
    overwrite : bool
        Replace an existing non-empty ``out``.

    Returns
    -------
    files : list of Path
        The files written, under ``out``.
    """
    if format not in EXPORT_FORMATS:
        raise ExportError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {format!r}")
    if frame not in ("container", "world"):
        raise ExportError(f"frame must be 'container' or 'world', got {frame!r}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not overwrite)):
        raise ExportError(f"{out} exists and is not an empty folder (pass overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        if format in ("urdf", "mjcf", "sdf"):
            if not sc.hulls:
                raise ExportError(f"{format} needs collision hulls: build with collision='coacd' or 'hull'")
            files, visual, filling = _write_sim_meshes(sc, tmp)
            if format == "urdf":
                main, text = f"{sc.name}.urdf", _urdf(sc, visual, filling)
            elif format == "mjcf":
                main, text = f"{sc.name}.xml", _mjcf(sc, visual, filling)
            else:
                main, text = "model.sdf", _sdf(sc, visual, filling)
                (tmp / "model.config").write_text(
                    f'<?xml version="1.0"?>\n<model>\n  <name>{sc.name}</name>\n  <version>1.0</version>\n'
                    f'  <sdf version="1.9">model.sdf</sdf>\n  <description>fillmass export</description>\n</model>\n')
                files.append("model.config")
            (tmp / main).write_text(text)
            files.insert(0, main)
        else:
            files = _write_meshes(sc, tmp, format, frame)
        summary = sc.summary()
        summary.update(format=format, mesh_frame=frame if format in ("obj", "stl", "glb", "ply") else "container",
                       files=files)
        summary["seconds"] = dict(summary["seconds"], write=time.perf_counter() - t)
        (tmp / "export.json").write_text(json.dumps(summary, indent=2))
        files.append("export.json")
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / f for f in files]

"""Closed-form solids shared by the forward model and the reconstruction: revolved profiles.

A solid of revolution here is a closed counter-clockwise polygon in the ``(r, z)`` half-plane
revolved about the ``z`` axis. Its mesh has ``segments`` flat facets, so every horizontal
cross-section is a regular polygon inscribed in the smooth circle: the mesh's volume is exactly
:func:`polygon_area_factor` times the smooth solid's (a sum of :func:`frustum_volume`).
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["polygon_area_factor", "frustum_volume", "revolve_profile", "cuboid_mesh", "open_box_mesh", "hollow_mesh"]


def polygon_area_factor(segments: int) -> float:
    """Area of a regular ``segments``-gon inscribed in the unit circle, divided by pi.

    A revolved polyline mesh with ``segments`` sections has exactly this fraction of the volume
    of the smooth solid of revolution (each ring is a regular polygon and each band between two
    rings is a frustum of similar polygons).
    """
    n = int(segments)
    return float(n * np.sin(2 * np.pi / n) / (2 * np.pi))


def frustum_volume(r0: np.ndarray, r1: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Volume of circular frustums with radii ``r0``, ``r1`` (m) and height ``h`` (m), m^3."""
    r0, r1, h = np.asarray(r0, float), np.asarray(r1, float), np.asarray(h, float)
    return np.pi * h / 3.0 * (r0 * r0 + r0 * r1 + r1 * r1)


def revolve_profile(profile: np.ndarray, segments: int) -> trimesh.Trimesh:
    """Revolve a closed counter-clockwise ``(r, z)`` polygon into a watertight solid.

    Parameters
    ----------
    profile : (k, 2) float
        ``(r, z)`` loop, metres; closed automatically when the last point is not the first.
    segments : int
        Angular sections.

    Returns
    -------
    mesh : trimesh.Trimesh
        Watertight, outward normals.
    """
    profile = np.asarray(profile, dtype=np.float64)
    if not np.allclose(profile[0], profile[-1]):
        profile = np.vstack([profile, profile[:1]])
    # Coincident neighbours (a joint landing on a sample) would leave zero-area slivers.
    keep = np.concatenate([[True], np.linalg.norm(np.diff(profile, axis=0), axis=1) > 1e-5])
    keep[-1] = True
    profile = profile[keep]
    # Shoelace sign: revolve keeps normals outward only for counter-clockwise loops.
    x, y = profile[:, 0], profile[:, 1]
    area2 = np.sum(x[:-1] * y[1:] - x[1:] * y[:-1])
    if area2 <= 0:
        raise ValueError("profile must be a counter-clockwise (r, z) loop")
    mesh = trimesh.creation.revolve(profile, sections=int(segments))
    if not mesh.is_volume:
        raise RuntimeError("revolved profile is not a watertight volume (degenerate profile?)")
    return mesh


def cuboid_mesh(w: float, d: float, z0: float, z1: float) -> trimesh.Trimesh:
    """Axis-aligned cuboid ``w x d`` (x, y) from ``z0`` to ``z1``, centred on the z axis."""
    T = np.eye(4)
    T[2, 3] = (z0 + z1) / 2
    return trimesh.creation.box(extents=(w, d, z1 - z0), transform=T)


def open_box_mesh(w: float, d: float, h: float, t: float, b: float) -> trimesh.Trimesh:
    """One-shell open box ``w x d x h`` with walls ``t`` and a bottom ``b`` thick: the outer cuboid
    minus a cavity open at the top, faces assembled (watertight, outward normals)."""
    def rect(hx: float, hy: float, z: float) -> np.ndarray:
        return np.array([[-hx, -hy, z], [hx, -hy, z], [hx, hy, z], [-hx, hy, z]])

    ob, ot = rect(w / 2, d / 2, 0.0), rect(w / 2, d / 2, h)
    it, ib = rect(w / 2 - t, d / 2 - t, h), rect(w / 2 - t, d / 2 - t, b)
    v = np.vstack([ob, ot, it, ib])  # indices 0-3, 4-7, 8-11, 12-15
    faces = [[0, 2, 1], [0, 3, 2], [12, 13, 14], [12, 14, 15]]
    for i in range(4):
        j = (i + 1) % 4
        faces += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
        faces += [[4 + i, 4 + j, 8 + j], [4 + i, 8 + j, 8 + i]]
        faces += [[8 + i, 8 + j, 12 + j], [8 + i, 12 + j, 12 + i]]
    mesh = trimesh.Trimesh(v, np.array(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def hollow_mesh(outer: trimesh.Trimesh, inner: trimesh.Trimesh) -> trimesh.Trimesh:
    """A closed solid with a closed cavity: ``outer`` plus ``inner`` with its faces turned
    inward, two shells whose signed volumes subtract (a lidded box: its cardboard)."""
    v = np.vstack([outer.vertices, inner.vertices])
    f = np.vstack([outer.faces, inner.faces[:, ::-1] + len(outer.vertices)])
    return trimesh.Trimesh(v, f, process=False)

"""Ray-cast rendering of synthetic scenes as a RealSense D435 rig records them (CPU, Open3D).

Per view: RGB from the rgb imager, IR from ir1 and ir2 (ambient light plus the projector's dot
pattern, which lands on the same world points in both), depth, and exact container masks per
imager: the visible one (first surface along the pixel's ray is the container or its filling)
and the amodal one (the ray meets the container at all).

Depth: registered to ``sensor.depth_registration``'s imager. It is measured as the device does,
by active stereo in the ir1 frame (noise, dropouts, flying pixels, stereo occlusion, glass: see
:mod:`recon.synthetic.sensor`); with ``"rgb"`` (the default, as in CCM) it is then aligned to the rgb
imager (:func:`~recon.synthetic.sensor.align_depth`): same shape and pixel grid as ``rgb``, z in the rgb
frame, holes where ir1 could not see what rgb sees.

Speed: the static part (room, table, person) is cast and shaded once per imager; each frame
re-casts only the pixels that the moving parts (container, filling, hand, arm) may cover,
against a small scene of those parts, and composites them over the static layer. Those pixels
are the projected hulls of the parts' bounding boxes on a view's first frame, then the previous
frame's silhouettes grown by the largest image motion of a box corner. Shading, depth
registration and the sensor model run as compiled per-pixel loops (``recon.synthetic._kernels``, numba).

Transparency: a ray meeting glass gets its Fresnel reflection and tint (front and back walls at
the front's incidence) and goes on without the glass; water likewise, then only opaque parts
remain. Refraction is ignored. Depth passes through both, except at grazing incidence and on the
rim's flat top, where the D435 does see glass (``SensorConfig.rim_cos``).

Shading: Lambert plus ambient under one directional light, no shadows; transparent surfaces add
a Blinn highlight. The projector's dots are not shadowed. Pixel centres are sampled once (no
anti-aliasing), so masks are exact pixel-centre coverage of the meshes.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import open3d as o3d
import trimesh

from calib.camera import Camera, Intrinsics, Rig, View

from .scene import D435_PROJECTOR_OFFSET, Scene, SceneObject, rig_for_scene
from .sensor import NoisePool, SensorConfig, align_depth, depth_from_range, draw_sensor_state

__all__ = [
    "RenderedFrame",
    "ViewRenderer",
    "render_view",
    "render_recording",
    "iter_recording",
    "set_ray_casting_threads",
    "container_visibility",
]

_ROLES = {"static": 0, "container": 1, "filling": 2, "hand": 3, "arm": 3}
_NEAR = 0.02  # m: parts closer than this to a camera are not rendered


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One frame of one view.

    Attributes
    ----------
    view : str
    frame : int
    rgb : (h, w, 3) uint8
    ir1, ir2 : (h, w) uint8
    depth : (h, w) uint16
        Millimetres (``SensorConfig.depth_unit``): z in the frame of, and on the pixel grid of,
        ``sensor.depth_registration``'s imager (rgb by default: the shape of ``rgb``, like CCM;
        or ir1); 0 = invalid.
    mask_rgb, mask_ir1, mask_ir2 : (h, w) bool
        Visible container (and its filling): the first surface along the pixel's ray.
    amodal_rgb, amodal_ir1, amodal_ir2 : (h, w) bool
        Full container silhouette, ignoring occluders.
    sensor_state : dict
        What the view's sensor drew for the recording (:meth:`SensorState.record
        <recon.synthetic.sensor.SensorState.record>`: depth scale, registration offset, ...).
    """

    view: str
    frame: int
    rgb: np.ndarray
    ir1: np.ndarray
    ir2: np.ndarray
    depth: np.ndarray
    mask_rgb: np.ndarray
    mask_ir1: np.ndarray
    mask_ir2: np.ndarray
    amodal_rgb: np.ndarray
    amodal_ir1: np.ndarray
    amodal_ir2: np.ndarray
    sensor_state: dict = field(default_factory=dict)

    def mask(self, imager: Literal["rgb", "ir1", "ir2"], *, amodal: bool = False) -> np.ndarray:
        """The visible (or amodal) container mask of one imager."""
        if imager not in ("rgb", "ir1", "ir2"):
            raise KeyError(f"no imager {imager!r} (have rgb, ir1, ir2)")
        return getattr(self, f"{'amodal' if amodal else 'mask'}_{imager}")


# -- geometry ------------------------------------------------------------------------------------


_CAST_THREADS = [0]  # Open3D's threads per cast (0: all cores)


def set_ray_casting_threads(n: int) -> None:
    """Threads of each Open3D ray cast in this process (0: all cores, the default). Processes
    that render side by side should take one each: two casts of two threads on two cores
    only contend."""
    if n < 0:
        raise ValueError(f"threads must be >= 0, got {n}")
    _CAST_THREADS[0] = int(n)


class _Hits:
    __slots__ = ("t", "obj", "prim", "uv", "normal")

    def __init__(self, t, obj, prim, uv, normal):
        self.t, self.obj, self.prim, self.uv, self.normal = t, obj, prim, uv, normal


def _axis_aligned_boxes(mesh) -> np.ndarray | None:
    """Corners ``(k, 2, 3)`` (low, high) of the axis-aligned boxes that ``mesh`` is made of, or
    None if it is anything else."""
    parts = mesh.split(only_watertight=False) if len(mesh.faces) > 12 else [mesh]
    boxes = []
    for p in parts:
        lo, hi = p.bounds
        corner = np.isclose(p.vertices, lo, rtol=0, atol=1e-9) | np.isclose(p.vertices, hi, rtol=0, atol=1e-9)
        if (len(p.faces) != 12 or not np.all(corner) or np.any(hi - lo <= 0)
                or not np.isclose(abs(p.volume), np.prod(hi - lo), rtol=1e-9)):
            return None
        boxes.append((lo, hi))
    return np.array(boxes, np.float64).reshape(-1, 2, 3)


class _Geometry:
    """A ray-casting scene of some objects (world-frame vertices).

    With ``analytic_boxes``, objects made of axis-aligned boxes (walls, floor, table) with flat
    shading are intersected in closed form instead of by Open3D: the room encloses the camera,
    so every ray meets its boxes, and in a BVH those big overlapping boxes cost twice the rest
    of the scene (a measured 134 ns a ray for the whole static scene, 55 without them).
    """

    def __init__(self, objects: Sequence[SceneObject], vertices: Sequence[np.ndarray],
                 to_world: Sequence[np.ndarray] | None = None, *, analytic_boxes: bool = False):
        self.objects = list(objects)
        # Object-to-world transform of each object (identity for the static, world-frame ones):
        # textures and smooth normals live in the object's frame.
        self.to_world = [np.eye(4)] * len(self.objects) if to_world is None else list(to_world)
        self.from_world = [np.linalg.inv(T) for T in self.to_world]
        self.scene = o3d.t.geometry.RaycastingScene()
        self.gid_to_obj = {}
        self.faces = []
        self.vertex_normals = []
        boxes, box_object = [], []
        for i, (obj, v) in enumerate(zip(objects, vertices)):
            self.faces.append(obj.mesh.faces)
            self.vertex_normals.append(None)
            b = None
            if analytic_boxes and not obj.surface.smooth and np.array_equal(self.to_world[i], np.eye(4)):
                b = _axis_aligned_boxes(trimesh.Trimesh(v, obj.mesh.faces, process=False))
            if b is not None:
                boxes.append(b)
                box_object += [i] * len(b)
                continue
            f = np.ascontiguousarray(obj.mesh.faces, dtype=np.uint32)
            gid = self.scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)), o3d.core.Tensor(f)
            )
            self.gid_to_obj[int(gid)] = i
        boxes = np.concatenate(boxes) if boxes else np.zeros((0, 2, 3))
        self.box_lo, self.box_hi = np.ascontiguousarray(boxes[:, 0]), np.ascontiguousarray(boxes[:, 1])
        self.box_object = np.array(box_object, np.intp)
        self.global_index = np.array(list(range(len(self.objects))) + [-1], np.intp)
        lut = np.full(max(self.gid_to_obj, default=0) + 2, -1, np.intp)  # intp: fast gathers
        for g, i in self.gid_to_obj.items():
            lut[g] = i
        self._lut = lut
        self._surface_table = None
        if self.gid_to_obj:  # Open3D builds the BVH on the first query: now, before any thread
            self.scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)))

    def smooth_normals(self, i: int) -> np.ndarray:
        """World vertex normals of object ``i`` per face corner, ``(n_faces, 9) float32``: one
        gather per hit (instead of one for the face and three for its corners)."""
        if self.vertex_normals[i] is None:
            vn = (np.asarray(self.objects[i].mesh.vertex_normals) @ self.to_world[i][:3, :3].T).astype(np.float32)
            self.vertex_normals[i] = np.ascontiguousarray(vn[np.asarray(self.faces[i])].reshape(-1, 9))
        return self.vertex_normals[i]

    def surface_table(self) -> "_SurfaceTable":
        if self._surface_table is None:
            self._surface_table = _SurfaceTable(self)
        return self._surface_table

    def mesh_pixels(self, cam: Camera) -> np.ndarray | None:
        """Pixels (flat, ``(h * w,) bool``) whose rays may meet an object cast by Open3D (not an
        analytic box): the projected hulls of their bounding boxes. None (all pixels) when a
        box is not wholly in front of the camera (e.g. the worn view inside the person's)."""
        mask = np.zeros((cam.height, cam.width), np.uint8)
        for i in set(self.gid_to_obj.values()):
            corners = _bounds_corners(self.objects[i].mesh.bounds)
            if not _in_front(cam, corners):
                return None
            uv = _projected_points(cam, corners)
            if uv is not None:
                _fill_hull(mask, uv, _hull_pad(cam))
        return mask.reshape(-1).astype(bool)

    def cast(self, origin: np.ndarray, dirs: np.ndarray, idx: np.ndarray, *,
             meshes: np.ndarray | None = None) -> _Hits:
        """Cast rays ``dirs[idx]`` ((n, 3) float32 unit directions, (m,) int) from ``origin``
        (3,) float32; ``meshes`` ((m,) bool): the rays that may meet an Open3D-cast object
        (:meth:`mesh_pixels`; default all)."""
        from . import _kernels

        idx = np.asarray(idx, np.int64)
        n = len(idx)
        sub = idx if meshes is None else idx[meshes]
        if len(sub) == n and n and self.gid_to_obj:
            hits = self._cast_meshes(origin, dirs, idx)
        else:
            hits = _Hits(np.full(n, np.inf, np.float32), np.full(n, -1, np.intp), np.zeros(n, np.uint32),
                         np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32))
            if len(sub) and self.gid_to_obj:
                h = self._cast_meshes(origin, dirs, sub)
                for name in _Hits.__slots__:
                    getattr(hits, name)[meshes] = getattr(h, name)
        if n and len(self.box_object):
            _kernels.hit_boxes(origin, dirs, idx, self.box_lo, self.box_hi, self.box_object,
                               hits.t, hits.obj, hits.prim, hits.uv, hits.normal)
        return hits

    def _cast_meshes(self, origin: np.ndarray, dirs: np.ndarray, idx: np.ndarray) -> _Hits:
        from . import _kernels

        rays = _kernels.rays_of(origin, dirs, idx)
        r = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=_CAST_THREADS[0])
        obj = _kernels.objects_of(r["geometry_ids"].numpy(), self._lut)
        return _Hits(r["t_hit"].numpy(), obj, r["primitive_ids"].numpy(), r["primitive_uvs"].numpy(),
                     r["primitive_normals"].numpy())


def _attached_corners(scene: Scene) -> dict[int, np.ndarray]:
    """Oriented bounding-box corners (8, 3) of each attached object, container frame (cached)."""
    cached = getattr(scene, "_fm_corners", None)
    if cached is None:
        cached = {i: _obb_corners(o) for i, o in enumerate(scene.attached_objects)}
        object.__setattr__(scene, "_fm_corners", cached)
    return cached


def _obb_corners(obj: SceneObject) -> np.ndarray:
    try:
        return np.asarray(obj.mesh.bounding_box_oriented.vertices)
    except Exception:  # degenerate hull: fall back to the axis-aligned box
        return _bounds_corners(obj.mesh.bounds)


def _bounds_corners(bounds: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned box ``bounds`` (2, 3), numbered as below."""
    lo, hi = bounds
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


# Box corners are numbered 4 x + 2 y + z (trimesh's box and _bounds_corners): an edge joins
# two corners one bit apart.
_BOX_EDGES = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6),
              (5, 7), (6, 7)]


def _projected_points(cam: Camera, corners: np.ndarray) -> np.ndarray | None:
    """Pixel coordinates (k, 2) of a box's corners, the box clipped to ``z >= _NEAR`` first
    (so that parts behind the camera do not blow its projection up); None if all behind.

    Unclipped boxes give their 8 corners in order; clipped ones any other number of points, or 8
    in no particular order: see :func:`_in_front`.
    """
    pc = cam.to_camera(corners)
    pts = [p for p in pc if p[2] >= _NEAR]
    for a, b in _BOX_EDGES:
        za, zb = pc[a, 2], pc[b, 2]
        if (za - _NEAR) * (zb - _NEAR) < 0:
            s = (_NEAR - za) / (zb - za)
            pts.append(pc[a] + s * (pc[b] - pc[a]))
    if not pts:
        return None
    pts = np.array(pts)
    return cam.intrinsics.normalised_to_pixels(pts[:, :2] / pts[:, 2:3])


def _in_front(cam: Camera, corners: np.ndarray) -> bool:
    return bool(np.all(cam.to_camera(corners)[:, 2] >= _NEAR))


def _flat_nonzero(mask: np.ndarray) -> np.ndarray:
    """Flat indices of the nonzero pixels of ``mask`` (h, w) uint8, searched only within the
    rows of their bounding box (a region of interest is a small part of the image)."""
    import cv2

    _, y, _, n = cv2.boundingRect(mask)
    return np.flatnonzero(mask[y : y + n].ravel()) + y * mask.shape[1]


def _hull_pad(cam: Camera) -> float:
    """Pixels to grow a projected hull by: 2, and 8 more under distortion (edges bow)."""
    return 2.0 + (8.0 if cam.intrinsics.has_distortion else 0.0)


def _fill_hull(mask: np.ndarray, uv: np.ndarray, pad: float) -> None:
    """Set the pixels of ``mask`` (h, w) uint8 inside the convex hull of ``uv`` grown by ``pad``."""
    import cv2

    h, w = mask.shape
    off = np.array([[-pad, -pad], [pad, -pad], [pad, pad], [-pad, pad]])
    pts = (uv[:, None, :] + off[None]).reshape(-1, 2)
    # Far outside the image the hull is clipped by OpenCV; keep coordinates in int range.
    pts = np.clip(pts, -4 * (w + h), 4 * (w + h))
    hull = cv2.convexHull(np.round(pts * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)


_CAM_DIRS: dict = {}


def _camera_dirs(intr) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit pixel-centre directions in the camera frame, (x, y, z) each (h * w,) float32 (cached:
    the calibrations repeat from recording to recording)."""
    key = (intr.K.tobytes(), intr.width, intr.height)
    hit = _CAM_DIRS.get(key)
    if hit is not None:
        return hit
    K = intr.K
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float32)
    y = (v - np.float32(K[1, 2])) / np.float32(K[1, 1])
    x = (u - np.float32(K[0, 2]) - np.float32(K[0, 1]) * y) / np.float32(K[0, 0])
    inv = 1.0 / np.sqrt(x * x + y * y + 1.0)
    out = ((x * inv).ravel(), (y * inv).ravel(), inv.ravel())
    for a in out:
        a.setflags(write=False)
    if len(_CAM_DIRS) > 32:
        _CAM_DIRS.clear()
    _CAM_DIRS[key] = out
    return out


def _pixel_dirs(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions through every pixel centre (row-major), float32.

    Returns
    -------
    dirs : (h * w, 3) float32
        World directions.
    dz : (h * w,) float32
        Their z component in the camera frame (depth = distance * dz).
    """
    intr = cam.intrinsics
    # Cached per pose too: half the recordings of a set share the base rig's poses.
    key = (intr.K.tobytes(), intr.dist.tobytes(), intr.width, intr.height, cam.R.tobytes())
    hit = _PIXEL_DIRS.get(key)
    if hit is not None:
        return hit
    if intr.has_distortion:
        _, d = cam.pixel_rays()
        out = d.astype(np.float32), (d @ cam.R[2]).astype(np.float32)
    else:
        x, y, z = _camera_dirs(intr)
        R = cam.R.astype(np.float32)
        d = np.empty((x.size, 3), np.float32)
        for k in range(3):  # world = R^T cam, component-wise (BLAS on (n, 3) is slower here)
            d[:, k] = R[0, k] * x + R[1, k] * y + R[2, k] * z
        out = d, z
    for a in out:
        a.setflags(write=False)
    with _PIXEL_DIRS_LOCK:  # views render in threads
        if len(_PIXEL_DIRS) >= 12:  # the 12 imagers of one rig
            _PIXEL_DIRS.pop(next(iter(_PIXEL_DIRS)))
        _PIXEL_DIRS[key] = out
    return out


_PIXEL_DIRS: dict = {}
_PIXEL_DIRS_LOCK = threading.Lock()


def _project_fast(cam: Camera, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates ``u, v`` and depth ``z`` of world points ``(n, 3)`` (float32)."""
    if cam.intrinsics.has_distortion:
        uv, z = cam.project(p)
        return uv[:, 0].astype(np.float32), uv[:, 1].astype(np.float32), z.astype(np.float32)
    R = cam.R.astype(np.float32)
    t = cam.t.astype(np.float32)
    c = [R[k, 0] * p[:, 0] + R[k, 1] * p[:, 1] + R[k, 2] * p[:, 2] + t[k] for k in range(3)]
    K = cam.K
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = c[0] / c[2], c[1] / c[2]
    u = np.float32(K[0, 0]) * x + np.float32(K[0, 1]) * y + np.float32(K[0, 2])
    v = np.float32(K[1, 1]) * y + np.float32(K[1, 2])
    return u, v, c[2]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (n, 3) arrays, or of (n, 3) with (3,)."""
    if b.ndim == 1:
        return a[:, 0] * b[0] + a[:, 1] * b[1] + a[:, 2] * b[2]
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points (n, 3) component-wise, keeping p's dtype."""
    R = T[:3, :3].astype(p.dtype)
    out = np.empty_like(p)
    for k in range(3):
        out[:, k] = R[k, 0] * p[:, 0] + R[k, 1] * p[:, 1] + R[k, 2] * p[:, 2]
        out[:, k] += p.dtype.type(T[k, 3])
    return out


class _Frame:
    """The moving parts at one frame: world-frame geometry, shared by all views."""

    def __init__(self, scene: Scene, frame: int, corners: dict[int, np.ndarray]):
        self.pose = scene.poses[frame]
        self.inv = np.linalg.inv(self.pose)
        objs = list(scene.attached_objects)
        # An arm follows the container's translation only (its shoulder does not spin with the
        # container's yaw): frame 0's pose, shifted.
        arm = scene.poses[0].copy()
        arm[:3, 3] += self.pose[:3, 3] - scene.poses[0][:3, 3]
        tw = [arm if o.role == "arm" else self.pose for o in objs]
        verts = [np.asarray(o.mesh.vertices) @ T[:3, :3].T + T[:3, 3] for o, T in zip(objs, tw)]

        def subset(keep):
            ii = [i for i, o in enumerate(objs) if keep(o)]
            g = _Geometry([objs[i] for i in ii], [verts[i] for i in ii], [tw[i] for i in ii])
            g.global_index = np.array(ii + [-1], np.intp)  # local object -> attached index
            return g

        # Stages of a ray through transparent parts: everything; without the glass; opaque only.
        self.geometry = subset(lambda o: True)
        self.stages = [self.geometry]
        if any(o.surface.kind == "glass" for o in objs):
            self.stages.append(subset(lambda o: o.surface.kind != "glass"))
        else:
            self.stages.append(self.geometry)
        if any(o.surface.kind == "water" for o in objs):
            self.stages.append(subset(lambda o: o.surface.kind == "opaque"))
        else:
            self.stages.append(self.stages[1])
        ci = [i for i, o in enumerate(objs) if o.role == "container"]
        self.container = _Geometry([objs[i] for i in ci], [verts[i] for i in ci], [tw[i] for i in ci])
        self.container_index = ci
        self.filling_index = [i for i, o in enumerate(objs) if o.role == "filling"]
        self.index = frame
        self.corners = {i: c @ tw[i][:3, :3].T + tw[i][:3, 3] for i, c in corners.items()}
        self.rim_height = scene.container.height


# -- shading ----------------------------------------------------------------------------------


class _SurfaceTable:
    """The surfaces of a geometry's objects as arrays, for ``_kernels.shade_hits``."""

    def __init__(self, geom: _Geometry):
        from . import _kernels

        objs = geom.objects
        k = len(objs)
        sf = [o.surface for o in objs]
        self.smooth = np.array([s.smooth for s in sf], bool)
        tables = [geom.smooth_normals(i) if s.smooth else np.zeros((0, 9), np.float32) for i, s in enumerate(sf)]
        self.face_offset = np.cumsum([0] + [len(t) for t in tables[:-1]]).astype(np.int64)
        self.corner_normals = np.ascontiguousarray(np.vstack(tables) if k else np.zeros((0, 9), np.float32))
        codes = {"grain": _kernels.GRAIN, "stripes": _kernels.STRIPES, "blobs": _kernels.BLOBS}
        self.tex = np.array([codes[s.texture] if s.texture != "plain" and s.texture_colors else _kernels.PLAIN
                             for s in sf], np.int8)
        self.tex_scale = np.array([s.texture_scale for s in sf], np.float32)
        self.color = np.array([s.color for s in sf], np.float32).reshape(k, 3)
        self.ir_albedo = np.array([s.ir_albedo for s in sf], np.float32)
        self.tex_colors = np.zeros((k, 2, 3), np.float32)
        self.n_colors = np.array([len(s.texture_colors) for s in sf], np.int64)
        for i, s in enumerate(sf):
            for j, c in enumerate(s.texture_colors[:2]):
                self.tex_colors[i, j] = c
        # Textures live in the object's frame (static objects: the world's).
        self.to_object = np.array([T[:3] for T in geom.from_world], np.float32).reshape(k, 3, 4)
        self.textured_frame = np.array([not np.array_equal(T, np.eye(4)) for T in geom.from_world], bool)

    def arrays(self) -> tuple:
        return (self.smooth, self.corner_normals, self.face_offset, self.tex, self.tex_scale, self.color,
                self.ir_albedo, self.tex_colors, self.n_colors, self.to_object, self.textured_frame)


_LUM = np.array([0.3, 0.55, 0.15], np.float32)  # rgb luminance weights


class _Shader:
    """Light of the scene and the view's IR projector, for ``_kernels.shade_hits``."""

    def __init__(self, scene: Scene, sensor: SensorConfig, projector_w2p: np.ndarray):
        from .sensor import _dot_table

        self.light = scene.light_direction.astype(np.float64)
        self.ambient = scene.ambient
        self.sensor = sensor
        # The projector's centre in the world, for its incidence on the surfaces.
        centre = -projector_w2p[:3, :3].T @ projector_w2p[:3, 3]
        img, x0, y0, res = _dot_table(sensor.dot_pattern)
        f32 = np.float32
        self.arrays = (_LUM, self.light.astype(np.float32), f32(self.ambient),
                       np.ascontiguousarray(projector_w2p[:3], np.float32), centre.astype(np.float32),
                       f32(sensor.projector_power), f32(sensor.ir_ambient), img, f32(x0), f32(y0), f32(1 / res))


_GAMMA_STEPS = 4096
_GAMMA_LUT = np.rint((np.arange(_GAMMA_STEPS + 1) / _GAMMA_STEPS) ** (1 / 2.2) * 255).astype(np.int16)


def _encode_rgb(c: np.ndarray, exposure: float) -> np.ndarray:
    """Linear rgb (m, 3) to 8-bit sRGB-like (gamma 2.2) as int16 (a 4096-step table)."""
    i = np.clip(c * np.float32(exposure * _GAMMA_STEPS) + np.float32(0.5), 0, _GAMMA_STEPS)
    return _GAMMA_LUT[i.astype(np.int32)]


def _encode_ir(c: np.ndarray, gain: float) -> np.ndarray:
    return np.rint(np.clip(c * gain, 0.0, 1.0) * 255).astype(np.int16)


# -- per imager ---------------------------------------------------------------------------------


_STATIC_BLOCK = 1 << 15  # rays per block of a static layer


class _Imager:
    """One imager of a view: cached rays and static layer, and per-frame compositing."""

    def __init__(self, name: str, cam: Camera, static: _Geometry, shader: _Shader, scene: Scene):
        self.name = name
        self.kind: Literal["rgb", "ir"] = "rgb" if name == "rgb" else "ir"
        self.cam = cam
        self.w, self.h = cam.width, cam.height
        self.n = self.w * self.h
        self.origin = cam.center
        self.dirs, self.dz = _pixel_dirs(cam)
        self.shader = shader
        self.scene = scene
        # In blocks whose rays and hits (60 bytes a ray) stay in the core's cache between the
        # cast and the shading.
        self.t_static = np.empty(self.n, np.float32)
        self.color_static = np.empty((self.n, 3) if self.kind == "rgb" else self.n, np.float32)
        origin32 = self.origin.astype(np.float32)
        meshes = static.mesh_pixels(cam)
        for a in range(0, self.n, _STATIC_BLOCK):
            b = min(a + _STATIC_BLOCK, self.n)
            block = np.arange(a, b)
            hits = static.cast(origin32, self.dirs, block, meshes=None if meshes is None else meshes[a:b])
            self.t_static[a:b] = hits.t
            self.color_static[a:b] = self._shade_hits(static, hits, block)
        self._prev = None
        self._prev_uv = None
        enc = _encode_rgb if self.kind == "rgb" else _encode_ir
        gain = shader.sensor.exposure if self.kind == "rgb" else shader.sensor.ir_gain
        self.base = enc(self.color_static, gain)
        self._enc, self._gain = enc, gain

    def _shade_hits(self, geom: _Geometry, hits: _Hits, idx) -> np.ndarray:
        """Shade the opaque hits of rays ``idx`` (pixel indices; hits aligned with them): (m, 3)
        linear rgb or (m,) IR, 0 where nothing was hit."""
        from . import _kernels

        rgb = self.kind == "rgb"
        out = np.empty((len(idx), 3 if rgb else 1), np.float32)
        _kernels.shade_hits(out, rgb, self.origin.astype(np.float32), self.dirs, np.asarray(idx, np.int64),
                            hits.t.astype(np.float32, copy=False), np.asarray(hits.obj, np.intp),
                            np.asarray(hits.prim, np.uint32), hits.uv, hits.normal,
                            *geom.surface_table().arrays(), *self.shader.arrays)
        return out if rgb else out[:, 0]

    def roi(self, fr: _Frame) -> np.ndarray:
        """Pixels (flat indices) whose rays may meet a moving part at this frame.

        The first frame (or one rendered out of order) takes the projected convex hulls of the
        parts' oriented bounding boxes, grown by 2 pixels. The next frame takes the previous
        frame's silhouette of each part (every pixel whose ray met it, in front of the static
        layer or behind it), moved by the mean image motion of its box's corners and grown by
        how far any corner of any part moved otherwise, plus a margin: under a rigid motion a
        point of a box moves by a convex combination of its corners' motions, so no farther
        from their mean than the farthest corner (up to perspective, which the margin covers).
        Taking every part's corners bounds what was hidden behind another part, too. A part
        that reaches out of the image also adds its hull within its largest motion of the
        border, where points come in from outside; one crossing the camera's near plane takes
        its whole hull.
        """
        uvs, whole = {}, {}
        for i, c in fr.corners.items():
            uvs[i] = _projected_points(self.cam, c)
            whole[i] = _in_front(self.cam, c)
        prev = self._prev
        self._prev_uv = {i: (uv if whole[i] else None) for i, uv in uvs.items()}
        if prev is None or prev[0] != fr.index - 1 or prev[2] is None:
            return self._hull_roi(uvs)
        import cv2

        mask = np.zeros((self.h, self.w), np.uint8)
        pad = _hull_pad(self.cam)
        moves = {}
        for i, uv in uvs.items():
            old = prev[2].get(i)
            if uv is None:
                continue  # behind the camera
            if old is None or not whole[i]:
                _fill_hull(mask, uv, pad)  # crossing the camera's near plane: its whole hull
                continue
            moves[i] = uv - old
            motion = float(np.max(np.linalg.norm(moves[i], axis=1)))
            r = int(np.ceil(motion * 1.3 + 2.0))
            both = np.vstack([uv, old])
            if np.any((both < -0.5) | (both > [self.w - 0.5, self.h - 0.5])):
                # Partly outside the image: what enters through the border comes from within r
                # of it, so add the part's hull near the border.
                hull = np.zeros_like(mask)
                _fill_hull(hull, uv, pad)
                hull[r:self.h - r, r:self.w - r] = 0
                mask |= hull
        every = np.vstack(list(moves.values())) if moves else None
        for i, mv in moves.items():
            sil = prev[1][prev[3] == i]
            if sil.size == 0:
                continue
            mean = mv.mean(axis=0)
            spread = float(np.max(np.linalg.norm(every - mean, axis=1)))
            r = int(np.ceil(spread * 1.3 + 0.3 * float(np.hypot(*mean)) + 3.0))
            du, dv = (int(round(x)) for x in mean)
            vv, uu = np.divmod(sil, self.w)
            vv, uu = vv + dv, uu + du  # may leave the image: its dilation may come back in
            near = (vv >= -r) & (vv < self.h + r) & (uu >= -r) & (uu < self.w + r)
            if not near.any():
                continue
            vv, uu = vv[near], uu[near]
            # The current hull always holds the part: take it where it is the smaller region
            # (large or wild corner motions, e.g. of an arm close to the camera).
            hu = np.clip(uvs[i], [0, 0], [self.w, self.h])
            hull_box = np.prod(hu.max(axis=0) - hu.min(axis=0) + 2 * pad)
            if (np.ptp(vv) + 2 * r) * (np.ptp(uu) + 2 * r) >= hull_box:
                _fill_hull(mask, uvs[i], pad)
                continue
            v0, u0 = vv.min() - r, uu.min() - r
            m = np.zeros((vv.max() + r + 1 - v0, uu.max() + r + 1 - u0), np.uint8)
            m[vv - v0, uu - u0] = 1
            # A square kernel is separable (fast) and covers the disc of radius r.
            m = cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
            a0, b0 = max(v0, 0), max(u0, 0)
            a1, b1 = min(v0 + m.shape[0], self.h), min(u0 + m.shape[1], self.w)
            if a0 < a1 and b0 < b1:
                mask[a0:a1, b0:b1] |= m[a0 - v0 : a1 - v0, b0 - u0 : b1 - u0]
        return _flat_nonzero(mask)

    def _hull_roi(self, uvs) -> np.ndarray:
        pad = _hull_pad(self.cam)
        allm = np.zeros((self.h, self.w), np.uint8)
        for uv in uvs.values():
            if uv is not None:
                _fill_hull(allm, uv, pad)
        return _flat_nonzero(allm)

    def trace(self, fr: _Frame, idx: np.ndarray, rim_cos: float):
        """Follow rays ``idx`` through the moving parts.

        A ray that meets glass first gets the glass's two front interfaces (Fresnel reflection,
        tint) and its two back ones (tint) at the front's incidence, then continues in the scene
        without the glass; one that meets water gets its interface and tint and continues in the
        opaque scene. Refraction is ignored: what lies behind is seen straight through.

        Returns
        -------
        sel : (m,) int
            The rays (indices into ``idx``) whose first surface is a moving part; the others
            see the static layer unchanged.
        color : (m, 3) or (m,) float32
            Linear colour or IR intensity of those rays.
        first_role : (m,) int8
            Role of their first surface.
        sensed : (m,) float
            Distance to the surface the depth camera locks onto.
        through : (m,) bool
            That surface was seen through a transparent one.
        """
        att = self.scene.attached_objects
        roles = np.array([_ROLES[o.role] for o in att] + [0], np.int8)
        kinds = np.array([{"opaque": 0, "glass": 1, "water": 2}[o.surface.kind] for o in att] + [-1], np.int8)
        tints = np.sqrt(np.array([o.surface.color for o in att] + [(1, 1, 1)], np.float32))
        origin32 = self.origin.astype(np.float32)
        geom = fr.geometry
        h0 = geom.cast(origin32, self.dirs, idx)
        met = h0.obj >= 0
        self._silhouette = idx[met]
        self._silhouette_obj = h0.obj[met]
        fo = h0.obj[met].copy()
        fo[np.isin(fo, fr.filling_index)] = -2
        self._first_moving = fo
        sel = np.flatnonzero(met & (h0.t < self.t_static[idx]))
        m = sel.size
        rgb = self.kind == "rgb"
        C = np.zeros((m, 3) if rgb else m, np.float32)
        T = np.ones((m, 3) if rgb else m, np.float32)
        sensed = np.full(m, np.nan)
        through = np.zeros(m, bool)
        if m == 0:
            return sel, C, np.zeros(0, np.int8), sensed, through
        pix = idx[sel]
        hits = _Hits(h0.t[sel], h0.obj[sel], h0.prim[sel], h0.uv[sel], h0.normal[sel])
        gobj0 = geom.global_index[hits.obj]
        first = roles[gobj0]
        if not np.any(kinds[gobj0] > 0):  # all opaque: one shading pass, no layers
            C = self._shade_hits(geom, hits, pix)
            return sel, C, first, hits.t.astype(np.float64), through
        d = self.dirs[pix].astype(np.float64)
        t_static = self.t_static[pix].astype(np.float64)
        term_static = np.zeros(m, bool)
        groups = [(0, np.arange(m), hits)]  # (stage, rays, their hits in that stage's scene)
        while groups:
            stage, active, hits = groups.pop(0)
            g = fr.stages[stage]
            t_abs = hits.t.astype(np.float64)
            gobj = g.global_index[hits.obj]
            hit = (hits.obj >= 0) & (t_abs < t_static[active])
            term_static[active[~hit]] = True
            k = np.where(hit, kinds[gobj], -1)
            opaque = np.flatnonzero(k == 0)
            if opaque.size:
                a = active[opaque]
                sub = _Hits(t_abs[opaque], hits.obj[opaque], hits.prim[opaque], hits.uv[opaque],
                            hits.normal[opaque])
                C[a] += T[a] * self._shade_hits(g, sub, pix[a])
                unset = np.isnan(sensed[a])
                sensed[a[unset]] = t_abs[opaque][unset]
            clear = np.flatnonzero(k > 0)
            if clear.size == 0:
                continue
            a = active[clear]
            n = hits.normal[clear].astype(np.float64)
            dd = d[a]
            dn = _dot(n, dd)
            cosi = np.abs(dn)
            n_f = np.where((dn > 0)[:, None], -n, n)
            glass = k[clear] == 1
            f0 = np.where(glass, 0.04, 0.02)
            F = (f0 + (1 - f0) * (1 - cosi) ** 5).astype(np.float32)
            half = self.shader.light - dd
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            spec = (np.clip(_dot(n_f, half), 0, 1) ** 80).astype(np.float32)
            oc = gobj[clear]
            # Glass: reflections of the two front interfaces; tint and loss of all four.
            n_front = np.where(glass, 2, 1).astype(np.float32)
            loss = (1 - F) ** np.where(glass, 4, 2).astype(np.float32)
            refl_share = 1 - (1 - F) ** n_front
            if rgb:
                env = np.float32(0.75 * (self.shader.ambient + (1 - self.shader.ambient) * 0.7))
                C[a] += T[a] * (refl_share * env + F * 1.5 * spec)[:, None]
                T[a] *= loss[:, None] * np.where(glass[:, None], tints[oc] ** 2, tints[oc])
            else:
                C[a] += T[a] * (refl_share * 0.2 + F * spec)
                T[a] *= loss * np.where(glass, np.float32(0.97), np.float32(0.7))
            # Depth: a transparent surface returns depth only at grazing incidence (its
            # silhouette) and on the rim's flat top; elsewhere the camera sees through it.
            tc = t_abs[clear]
            p_local = _apply(fr.inv, self.origin + dd * tc[:, None])
            n_local_z = _dot(n, fr.inv[2, :3])
            rim = (cosi < rim_cos) | ((n_local_z > 0.9) & (p_local[:, 2] > fr.rim_height - 1e-4)
                                      & (roles[oc] == _ROLES["container"]))
            unset = np.isnan(sensed[a])
            sensed[a[rim & unset]] = tc[rim & unset]
            through[a[~rim & unset]] = True
            for nxt, which in ((1, glass), (2, ~glass)):
                rays = a[which]
                if rays.size == 0:
                    continue
                if nxt <= stage:  # water behind water cannot happen; stop rather than loop
                    term_static[rays] = True
                    continue
                groups.append((nxt, rays, fr.stages[nxt].cast(origin32, self.dirs, pix[rays])))
        s = np.flatnonzero(term_static)
        if s.size:
            C[s] += T[s] * self.color_static[pix[s]]
            unset = np.isnan(sensed[s])
            sensed[s[unset]] = t_static[s[unset]]
        return sel, C, first, sensed, through

    def render(self, fr: _Frame, rim_cos: float):
        """Composite the frame; returns (image int16 flat, first-role image, amodal, sensed, through,
        moving pixel indices)."""
        idx = self.roi(fr)
        img = self.base.copy()
        role = np.zeros(self.n, np.int8)
        sensed = self.t_static.copy()
        through = np.zeros(self.n, bool)
        amodal = np.zeros(self.n, bool)
        self._silhouette = np.zeros(0, np.int64)
        self._silhouette_obj = np.zeros(0, np.int32)
        if idx.size:
            sel, C, first, s, th = self.trace(fr, idx, rim_cos)
            pix = idx[sel]
            img[pix] = self._enc(C, self._gain)
            role[pix] = first
            sensed[pix] = s
            through[pix] = th
            # Amodal: the container wherever it is the first moving surface, or the filling
            # (seen through the open top, the container is behind it); where the hand, the arm or
            # a static surface comes first, ask the container alone.
            fo = self._first_moving
            cont = np.isin(fo, fr.container_index) | (fo == -2)
            amodal[self._silhouette[cont]] = True
            ask = self._silhouette[~cont]
            if ask.size and fr.container.objects:
                # Only where the container's box projects (the arm covers much else).
                hull = np.zeros((self.h, self.w), np.uint8)
                for i in fr.container_index:
                    uv = _projected_points(self.cam, fr.corners[i])
                    if uv is not None:
                        _fill_hull(hull, uv, _hull_pad(self.cam))
                ask = ask[hull.reshape(-1)[ask] > 0]
            if ask.size and fr.container.objects:
                hc = fr.container.cast(self.origin.astype(np.float32), self.dirs, ask)
                amodal[ask[hc.obj >= 0]] = True
        self._prev = (fr.index, self._silhouette, self._prev_uv, self._silhouette_obj)
        return img, role, amodal, sensed, through, idx

# -- views ----------------------------------------------------------------------------------------


class ViewRenderer:
    """Renders the frames of one view of a scene, caching its static layer.

    Parameters
    ----------
    scene : Scene
    view : View
        Must have extrinsics (use :func:`~recon.synthetic.scene.rig_for_scene` for the worn view) and the
        imagers ``rgb``, ``ir1``, ``ir2``.
    sensor : SensorConfig
    rng : numpy Generator
        Seeds the noise pool.
    scale : float
        Render at this fraction of the calibrated resolution (``Intrinsics.scaled``).
    """

    def __init__(self, scene: Scene, view: View, *, sensor: SensorConfig = SensorConfig(),
                 rng: np.random.Generator, scale: float = 1.0, _frames: dict | None = None,
                 _pool: NoisePool | None = None):
        missing = {"rgb", "ir1", "ir2"} - set(view.imagers)
        if missing:
            raise ValueError(f"view {view.name} lacks imagers {sorted(missing)}")
        if not view.has_extrinsics:
            raise ValueError(f"view {view.name} has no extrinsics: pass it through rig_for_scene")
        self.scene, self.view, self.sensor = scene, view, sensor
        self.rng = rng
        cams = {}
        for k in ("rgb", "ir1", "ir2"):
            cam = view.camera(k)
            if scale != 1.0:
                cam = cam.with_intrinsics(cam.intrinsics.scaled(scale))
            cams[k] = cam
        self.cams = cams
        ir1 = cams["ir1"]
        p2w = ir1.camera_to_world.copy()
        p2w[:3, 3] += ir1.R.T @ np.asarray(D435_PROJECTOR_OFFSET)
        shader = _Shader(scene, sensor, np.linalg.inv(p2w))
        static = _StaticCache.get(scene)
        self.imagers = {k: _Imager(k, cams[k], static, shader, scene) for k in ("ir2", "ir1", "rgb")}
        self._frames = _frames if _frames is not None else {}
        self._corners = _attached_corners(scene)
        # The view's sensor errors for this recording, drawn before any noise.
        self.state = draw_sensor_state(sensor, rng, (ir1.height, ir1.width), focal=float(ir1.K[0, 0]))
        rgb = cams["rgb"]
        du, dv = self.state.registration_offset
        if du or dv:  # register to an rgb imager whose principal point is off by (du, dv)
            K = np.array(rgb.K)
            K[0, 2] += du
            K[1, 2] += dv
            self._register_to = rgb.with_intrinsics(Intrinsics(K=K, width=rgb.width, height=rgb.height,
                                                                 dist=rgb.intrinsics.dist))
        else:
            self._register_to = rgb
        n_max = max(im.n * (3 if im.kind == "rgb" else 1) for im in self.imagers.values())
        if _pool is not None and _pool.size >= n_max:
            self.pool = _pool.fork(rng)
        else:
            self.pool = NoisePool(rng, int(n_max * 1.5))
        self._stereo_init()

    def _frame(self, frame: int) -> _Frame:
        if not 0 <= frame < self.scene.n_frames:
            raise IndexError(f"frame {frame} out of range (scene has {self.scene.n_frames})")
        if frame not in self._frames:
            self._frames[frame] = _Frame(self.scene, frame, self._corners)
        return self._frames[frame]

    # Stereo occlusion: a point seen by ir1 must also be seen by ir2, i.e. not lie behind the
    # surface ir2 sees at its projection (checked against the 2x2 nearest ir2 pixels).
    def _ir2_lookup(self, points: np.ndarray):
        """Flat index of the top-left of the 2x2 ir2 pixels around each point's projection,
        whether it falls on ir2's image at all, and its depth in ir2."""
        cam2 = self.cams["ir2"]
        u, v, z = _project_fast(cam2, points.astype(np.float32, copy=False))
        w2, h2 = cam2.width, cam2.height
        with np.errstate(invalid="ignore"):
            inside = (u > -0.5) & (u < w2 - 0.5) & (v > -0.5) & (v < h2 - 0.5) & (z > 0)
            u0 = np.clip(np.where(inside, u, 0), 0, max(w2 - 2, 0)).astype(np.int32)
            v0 = np.clip(np.where(inside, v, 0), 0, max(h2 - 2, 0)).astype(np.int32)
        return v0 * np.int32(w2) + u0, inside, z

    def _visible_in_ir2(self, base, inside, z2, zmap2: np.ndarray) -> np.ndarray:
        w2 = self.cams["ir2"].width
        zmax = np.maximum(np.maximum(zmap2[base], zmap2[base + 1]),
                          np.maximum(zmap2[base + w2], zmap2[base + w2 + 1]))
        return inside & (z2 <= zmax * 1.01 + 0.003)

    def _stereo_init(self) -> None:
        im1, im2 = self.imagers["ir1"], self.imagers["ir2"]
        t = im1.t_static
        ok = np.isfinite(t)
        pts = im1.origin.astype(np.float32) + im1.dirs * np.where(ok, t, 0.0)[:, None]
        self._s_base, self._s_inside, self._s_z2 = self._ir2_lookup(pts)
        self._s_inside &= ok
        zmap2 = (im2.t_static * im2.dz).astype(np.float32)
        zmap2[~np.isfinite(zmap2)] = np.inf
        self._s_vis = self._visible_in_ir2(self._s_base, self._s_inside, self._s_z2, zmap2)
        # Range of ir2 rows (of the 2x2 blocks) that each ir1 row maps onto.
        rows2 = (self._s_base // im2.w).reshape(im1.h, im1.w)
        ins = self._s_inside.reshape(im1.h, im1.w)
        self._s_row_lo = np.where(ins, rows2, np.iinfo(np.int32).max).min(axis=1)
        self._s_row_hi = np.where(ins, rows2, -1).max(axis=1)

    def render(self, frame: int) -> RenderedFrame:
        """Render one frame of this view (fresh sensor noise each call)."""
        fr = self._frame(frame)
        cfg = self.sensor
        out = {}
        im2, im1, imc = self.imagers["ir2"], self.imagers["ir1"], self.imagers["rgb"]
        img2, role2, am2, sensed2, _, idx2 = im2.render(fr, cfg.rim_cos)
        img1, role1, am1, sensed1, through1, idx1 = im1.render(fr, cfg.rim_cos)
        imgc, rolec, amc, _, _, _ = imc.render(fr, cfg.rim_cos)

        # Depth in the ir1 frame.
        z1 = (sensed1 * im1.dz).astype(np.float32)
        invalid = np.zeros(im1.n, bool)
        if cfg.stereo_occlusion:
            zmap2 = (sensed2 * im2.dz).astype(np.float32)
            zmap2[~np.isfinite(zmap2)] = np.inf
            vis = self._s_vis.copy()
            # Static ir1 pixels whose ir2 neighbourhood changed, and ir1's moving pixels.
            if idx2.size:
                w2 = im2.w
                near = np.zeros(im2.n, bool)  # 2x2 blocks (by top-left) touching ir2's ROI
                for off in (0, 1, w2, w2 + 1):
                    near[np.maximum(idx2 - off, 0)] = True
                # Only ir1 rows that map onto ROI rows of ir2 can be affected.
                r0, r1 = idx2[0] // w2 - 1, idx2[-1] // w2
                rows = np.flatnonzero((self._s_row_hi >= r0) & (self._s_row_lo <= r1))
                if rows.size:
                    a, b = rows[0] * im1.w, (rows[-1] + 1) * im1.w
                    redo = a + np.flatnonzero(near[self._s_base[a:b]] & self._s_inside[a:b])
                    vis[redo] = self._visible_in_ir2(self._s_base[redo], self._s_inside[redo],
                                                     self._s_z2[redo], zmap2)
            if idx1.size:
                t = sensed1[idx1]
                ok = np.isfinite(t)
                # The arithmetic of _stereo_init, so that a static pixel gets the same answer
                # inside the region of interest as outside it.
                pts = im1.origin.astype(np.float32) + im1.dirs[idx1] * np.where(ok, t, 0.0)[:, None]
                b, ins, zz = self._ir2_lookup(pts)
                vis[idx1] = self._visible_in_ir2(b, ins & ok, zz, zmap2)
            invalid |= ~vis
        th = np.flatnonzero(through1)
        if th.size:
            cell = int(round(cfg.through_cell * self.state.px_scale))
            if cell > 1:  # in patches, as the D435 loses depth behind glass
                cw = im1.w // cell + 1
                u = self.pool.uniform(cw * (im1.h // cell + 1))
                r, c = np.divmod(th, im1.w)
                invalid[th[u[(r // cell) * cw + c // cell] < cfg.through_dropout]] = True
            else:
                invalid[th[self.pool.uniform(th.size) < cfg.through_dropout]] = True
        depth = depth_from_range(z1.reshape(im1.h, im1.w), focal=float(im1.cam.K[0, 0]), config=cfg,
                                 pool=self.pool, invalid=invalid.reshape(im1.h, im1.w), state=self.state)
        from . import _kernels

        if cfg.depth_registration == "rgb":
            depth = align_depth(depth, im1.cam, self._register_to, depth_unit=cfg.depth_unit,
                                same_surface=cfg.edge_jump)
            if cfg.lone_jump > 0:  # registering a ramp leaves lone in-between pixels: the same filter
                depth = _kernels.drop_isolated(depth, np.float32(cfg.lone_jump / cfg.depth_unit))

        def finish(img, im, sigma, coarse):
            ch = 3 if im.kind == "rgb" else 1
            white = self.pool.int_normal(img.size, sigma)
            vig = cfg.rgb_vignetting if im.kind == "rgb" else cfg.ir_vignetting
            if coarse <= 0 and vig <= 0:
                noisy = _kernels.add_noise_u8(img.reshape(-1), white)
            else:
                import cv2

                field = np.zeros(0, np.float32)
                if coarse > 0:  # a coarse grid of noise, bilinearly interpolated (cv2: fast)
                    cell = max(cfg.noise_cell * self.state.px_scale, 1.0)
                    cw, chh = max(int(round(im.w / cell)), 2), max(int(round(im.h / cell)), 2)
                    grid = (self.pool.normal(cw * chh) * np.float32(coarse)).reshape(chh, cw, 1)
                    if ch > 1:
                        # Mostly luma (the same in the three colours: video keeps chroma at low
                        # resolution), so that a pixel is sometimes identical in two frames.
                        chroma = self.pool.normal(cw * chh * ch).reshape(chh, cw, ch)
                        grid = np.ascontiguousarray(grid + chroma * np.float32(cfg.rgb_noise_chroma))
                    # Straight to the image size: cells of im.w / cw ~ cell px, no copy.
                    field = cv2.resize(grid, (im.w, im.h), interpolation=cv2.INTER_LINEAR).reshape(-1)
                noisy = _kernels.finish_u8(img.reshape(-1), white, _vignette(im.w, im.h, ch, vig), field)
            return noisy.reshape((im.h, im.w, 3) if im.kind == "rgb" else (im.h, im.w))

        for key, img, im, sigma, coarse in (("rgb", imgc, imc, cfg.rgb_noise, cfg.rgb_noise_coarse),
                                            ("ir1", img1, im1, cfg.ir_noise, cfg.ir_noise_coarse),
                                            ("ir2", img2, im2, cfg.ir_noise, cfg.ir_noise_coarse)):
            out[key] = finish(img, im, sigma, coarse)
        masks = {}
        for key, role, am, im in (("rgb", rolec, amc, imc), ("ir1", role1, am1, im1),
                                  ("ir2", role2, am2, im2)):
            visible = (role == _ROLES["container"]) | (role == _ROLES["filling"])
            masks[f"mask_{key}"] = visible.reshape(im.h, im.w)
            masks[f"amodal_{key}"] = am.reshape(im.h, im.w)
        return RenderedFrame(view=self.view.name, frame=frame, rgb=out["rgb"], ir1=out["ir1"],
                             ir2=out["ir2"], depth=depth, sensor_state=self.state.record(), **masks)


_VIGNETTES: dict = {}


def _vignette(w: int, h: int, channels: int, strength: float) -> np.ndarray:
    """(h * w * channels,) float32 gain, 1 at the centre and ``1 - strength`` in the corners
    (quadratic in the radius); empty (no vignetting) for strength 0. Cached."""
    if strength <= 0:
        return np.zeros(0, np.float32)
    key = (w, h, channels, strength)
    if key not in _VIGNETTES:
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((x - (w - 1) / 2) / (w / 2)) ** 2 + ((y - (h - 1) / 2) / (h / 2)) ** 2
        g = np.repeat((1 - strength * r2 / 2).astype(np.float32).reshape(-1), channels)
        g.setflags(write=False)
        if len(_VIGNETTES) > 8:
            _VIGNETTES.clear()
        _VIGNETTES[key] = g
    return _VIGNETTES[key]


class _StaticCache:
    """The static ray-casting scene of a Scene, built once (Scenes are immutable)."""

    @classmethod
    def get(cls, scene: Scene) -> _Geometry:
        geom = getattr(scene, "_fm_static", None)
        if geom is None:
            objs = scene.static_objects
            geom = _Geometry(objs, [np.asarray(o.mesh.vertices) for o in objs], analytic_boxes=True)
            object.__setattr__(scene, "_fm_static", geom)
        return geom


def render_view(scene: Scene, view: View, *, frame: int, rng: np.random.Generator,
                sensor: SensorConfig = SensorConfig(), scale: float = 1.0) -> RenderedFrame:
    """Render one frame of one view (builds the view's static layer: prefer
    :func:`render_recording` or :class:`ViewRenderer` for several frames)."""
    return ViewRenderer(scene, view, sensor=sensor, rng=rng, scale=scale).render(frame)


def _prepare(scene: Scene, rig: Rig, rng: np.random.Generator, views: Sequence[str] | None,
             sensor: SensorConfig, scale: float):
    rig = rig_for_scene(rig, scene)
    chosen = [v for v in rig if views is None or v.name in views]
    if views is not None:
        unknown = set(views) - {v.name for v in rig}
        if unknown:
            raise KeyError(f"rig has no views {sorted(unknown)} (has {list(rig.names)})")
    # One child generator per view of the rig: the noise of a view does not depend on which
    # other views are rendered, nor on their order or threads. One pool of noise for all.
    kids = rng.spawn(len(rig) + 1)
    children = dict(zip(rig.names, kids))
    n_max = max(v.intrinsics[k].width * v.intrinsics[k].height * 3 for v in chosen for k in v.imagers)
    n_max = int(np.ceil(n_max * scale * scale)) + 1
    pool = _shared_noise(int(n_max * 1.5)).fork(kids[-1])
    for sigma in (sensor.rgb_noise, sensor.ir_noise):
        pool.int_normal(1, sigma)  # build the integer tables before any thread reads them
    return chosen, children, pool


_NOISE: dict[int, NoisePool] = {}


def _shared_noise(size: int) -> NoisePool:
    """One block of noise numbers per size, from a fixed seed, shared by every recording: each
    reads it at offsets from its own generator (so its noise still depends on its seed only),
    and the block is drawn once per process instead of once per recording."""
    if size not in _NOISE:
        _NOISE.clear()
        _NOISE[size] = NoisePool(np.random.default_rng(0x5EED), size)
    return _NOISE[size]


def iter_recording(scene: Scene, rig: Rig, *, rng: np.random.Generator,
                   sensor: SensorConfig = SensorConfig(), scale: float = 1.0,
                   views: Sequence[str] | None = None) -> Iterator[RenderedFrame]:
    """Frames of every view, view after view (frame order within a view), one at a time.

    Views without extrinsics (CCM c4) are posed from the scene's ``head_pose`` (the worn
    device). Gives the same frames as :func:`render_recording` with the same ``rng`` state.
    """
    chosen, children, pool = _prepare(scene, rig, rng, views, sensor, scale)
    frames: dict = {}  # moving geometry per frame, shared by the views
    for v in chosen:
        r = ViewRenderer(scene, v, sensor=sensor, rng=children[v.name], scale=scale, _frames=frames,
                         _pool=pool)
        for f in range(scene.n_frames):
            yield r.render(f)


def render_recording(scene: Scene, rig: Rig, *, rng: np.random.Generator,
                     sensor: SensorConfig = SensorConfig(), scale: float = 1.0,
                     views: Sequence[str] | None = None, workers: int = 2) -> dict[str, list[RenderedFrame]]:
    """Render all frames of all views: ``{view name: [frame 0, frame 1, ...]}``.

    Parameters
    ----------
    scene : Scene
    rig : Rig
        E.g. the real CCM calibrations (``calib.read_ccm_calibration``) or :func:`random_rig`;
        views without extrinsics (CCM c4) are posed from the scene's ``head_pose``.
    rng : numpy Generator
    sensor : SensorConfig
    scale : float
        Fraction of the calibrated resolution.
    views : sequence of str, optional
        Only these views.
    workers : int
        Views rendered in parallel threads (Open3D and numpy release the GIL); the result does
        not depend on it.
    """
    chosen, children, pool = _prepare(scene, rig, rng, views, sensor, scale)
    frames = {f: _Frame(scene, f, _attached_corners(scene)) for f in range(scene.n_frames)}
    _StaticCache.get(scene)

    def one(v: View) -> list[RenderedFrame]:
        r = ViewRenderer(scene, v, sensor=sensor, rng=children[v.name], scale=scale, _frames=frames,
                         _pool=pool)
        return [r.render(f) for f in range(scene.n_frames)]

    if workers <= 1 or len(chosen) <= 1:
        results = [one(v) for v in chosen]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers) as ex:
            results = list(ex.map(one, chosen))
    return {v.name: res for v, res in zip(chosen, results)}


def container_visibility(scene: Scene, view: View, *, frame: int, scale: float = 0.25,
                         imager: Literal["rgb", "ir1", "ir2"] = "rgb") -> tuple[np.ndarray, np.ndarray]:
    """The exact visible container mask and depth of one imager at one frame, by ray casting
    alone (no shading, no sensor): a cheap check of what a view sees.

    Parameters
    ----------
    scene : Scene
    view : View
        With extrinsics (:func:`~recon.synthetic.scene.rig_for_scene` for the worn view).
    frame : int
    scale : float
        Fraction of the calibrated resolution.
    imager : {"rgb", "ir1", "ir2"}

    Returns
    -------
    visible : (h, w) bool
        The first surface along the pixel's ray is the container or its filling (the
        rendered ``mask_*`` of that imager).
    z : (h, w) float32
        Exact depth of the first surface (z in the imager's frame), m; inf where nothing.
    """
    cam = view.camera(imager)
    if scale != 1.0:
        cam = cam.with_intrinsics(cam.intrinsics.scaled(scale))
    dirs, dz = _pixel_dirs(cam)
    origin = cam.center.astype(np.float32)
    idx = np.arange(cam.width * cam.height)
    static = _StaticCache.get(scene)
    hs = static.cast(origin, dirs, idx, meshes=static.mesh_pixels(cam))
    fr = _Frame(scene, frame, _attached_corners(scene))
    hm = fr.geometry.cast(origin, dirs, idx)
    roles = np.array([_ROLES[o.role] for o in scene.attached_objects] + [0], np.int8)
    role = roles[fr.geometry.global_index[hm.obj]]
    front = (hm.obj >= 0) & (hm.t < hs.t)
    visible = front & ((role == _ROLES["container"]) | (role == _ROLES["filling"]))
    t = np.where(front, hm.t, hs.t)
    z = (t * dz).astype(np.float32)
    return visible.reshape(cam.height, cam.width), z.reshape(cam.height, cam.width)

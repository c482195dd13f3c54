"""Synthetic CCM-like scenes: a room, a table, a person whose hand holds a container.

A scene is built in the table's frame: ``z`` up, the table top at ``z = 0``. A real CCM
calibration's world (its board) is not that frame: the table is a few cm above the board's
``z = 0`` and tilted (:func:`random_board_frame`; ``fusion.synth`` renders through
:func:`rig_in_frame` and writes the ground truth in the board's frame). The fixed cameras look along ``-y`` from ``y > 0`` (views c1, c2 high on the sides,
c3 low in front, the robot's). The person stands at ``y ~ 0`` facing ``+y``, with the table in
front of them; the container is held above the table or picked up from it.

Objects attached to the container (its filling, the hand and the arm) are stored in the
container's frame and move with it; the others are static and stored in the world frame.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh

from calib.camera import Camera, Rig, View, look_at

from .containers import BoxContainer, Container, RoundContainer, random_container

__all__ = [
    "FillingType",
    "Surface",
    "SceneObject",
    "Scene",
    "FILLING_SURFACES",
    "D435_IMAGER_OFFSETS",
    "D435_PROJECTOR_OFFSET",
    "random_scene",
    "worn_view",
    "rig_for_scene",
    "random_rig",
    "rig_in_frame",
    "random_board_frame",
    "pose_matrix",
]

FillingType = Literal["none", "pasta", "rice", "water"]
Color = tuple[float, float, float]

D435_IMAGER_OFFSETS: dict[str, tuple[float, float, float]] = {
    "ir1": (0.0, 0.0, 0.0),
    "ir2": (0.0499, 0.0, 0.0),
    "rgb": (-0.0148, -0.0003, -0.0004),
}
"""Imager centres in the ir1 frame (m), as measured on the real CCM calibrations c1..c3 of
``ccm_id12_0000`` (ir2 at +49.8..50.0 mm, rgb at -14.7..-15.0 mm along x). All three imagers
are taken parallel (the real rgb imager is rotated by 0.5-0.7 degrees)."""

D435_PROJECTOR_OFFSET: tuple[float, float, float] = (0.025, 0.0, 0.0)
"""The IR dot projector in the ir1 frame (m): between the two IR imagers."""


@dataclass(frozen=True)
class Surface:
    """How a surface looks to the rgb and IR imagers.

    Parameters
    ----------
    color : (3,) float
        Linear RGB albedo in [0, 1] (for glass and water: the tint per crossing).
    ir_albedo : float
        Albedo at 850 nm, in [0, 1].
    kind : {"opaque", "glass", "water"}
        Transparent kinds let light and the depth camera through.
    texture : {"plain", "grain", "stripes", "blobs"}
        Procedural pattern on the albedo: grains (pasta, rice), stripes (a checked shirt), blobs
        (a printed table cloth or box).
    texture_scale : float
        Size of the pattern, m.
    texture_colors : tuple of (3,) float
        Second colours of stripes and blobs.
    smooth : bool
        Interpolate vertex normals (curved primitives) instead of flat facets.
    """

    color: Color = (0.7, 0.7, 0.7)
    ir_albedo: float = 0.6
    kind: Literal["opaque", "glass", "water"] = "opaque"
    texture: Literal["plain", "grain", "stripes", "blobs"] = "plain"
    texture_scale: float = 0.02
    texture_colors: tuple[Color, ...] = ()
    smooth: bool = False

    @property
    def transparent(self) -> bool:
        return self.kind != "opaque"


@dataclass(frozen=True, eq=False)
class SceneObject:
    """A mesh with its surface.

    Parameters
    ----------
    name : str
    mesh : trimesh.Trimesh
        In the world frame for ``role="static"``, in the container frame otherwise.
    surface : Surface
    role : {"static", "container", "filling", "hand", "arm"}
        ``hand`` moves rigidly with the container; ``arm`` (the forearm) follows its translation
        only, so that it does not swing with the container's small yaw.
    """

    name: str
    mesh: trimesh.Trimesh
    surface: Surface
    role: Literal["static", "container", "filling", "hand", "arm"] = "static"

    @property
    def attached(self) -> bool:
        return self.role != "static"


FILLING_SURFACES: dict[str, Surface] = {
    "pasta": Surface((0.85, 0.62, 0.25), 0.75, texture="grain", texture_scale=0.008,
                     texture_colors=((0.65, 0.42, 0.12),)),
    "rice": Surface((0.9, 0.88, 0.8), 0.85, texture="grain", texture_scale=0.002,
                    texture_colors=((0.7, 0.68, 0.6),)),
    "water": Surface((0.9, 0.95, 1.0), 0.5, kind="water"),
}
"""Surfaces of the three CCM fillings."""

# Inset of the rendered filling from the container's inner wall: keeps the two from sharing
# surfaces (which a ray caster cannot order); the ground-truth filling mesh is exact.
_FILLING_INSET = 1e-4


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a rotation ``(3, 3)`` and translation ``(3,)``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _transform(mesh: trimesh.Trimesh, T: np.ndarray) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_transform(T)
    return m


@dataclass(frozen=True, eq=False)
class Scene:
    """One synthetic recording's world: container trajectory, filling, person, room.

    Parameters
    ----------
    container : RoundContainer or BoxContainer
    poses : (n_frames, 4, 4) float
        Container-to-world transform per frame (upright: rotations about z only, so that a
        liquid's surface stays level).
    filling_type : {"none", "pasta", "rice", "water"}
    filling_fraction : float
        Fraction of capacity by volume, in [0, 1].
    objects : tuple of SceneObject
        Static objects (world frame) and attached ones (container frame): the container solid,
        its filling (rendered with a tiny inset), the hand and arm.
    head_pose : (4, 4) float
        Camera-to-world pose of the worn device's ir1 imager (view c4, strapped to the chest):
        x right, y down, z forward.
    light_direction : (3,) float
        Unit vector towards the (directional) light.
    ambient : float
        Ambient share of the lighting, in [0, 1].
    held : bool
        Held in the air (True) or picked up from the table (False).
    """

    container: Container
    poses: np.ndarray
    filling_type: FillingType
    filling_fraction: float
    objects: tuple[SceneObject, ...]
    head_pose: np.ndarray
    light_direction: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.4, 0.9]))
    ambient: float = 0.4
    held: bool = True

    def __post_init__(self) -> None:
        poses = np.array(self.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
            raise ValueError(f"poses must have shape (n_frames, 4, 4), got {poses.shape}")
        if not np.allclose(poses[:, :3, 2], [0, 0, 1], atol=1e-9):
            raise ValueError("container poses must be upright (rotations about z only)")
        poses.setflags(write=False)
        object.__setattr__(self, "poses", poses)
        if self.filling_type not in ("none", "pasta", "rice", "water"):
            raise ValueError(f"unknown filling type {self.filling_type!r}")
        if not 0.0 <= self.filling_fraction <= 1.0:
            raise ValueError(f"filling fraction must be in [0, 1], got {self.filling_fraction}")
        if (self.filling_type == "none") != (self.filling_fraction == 0.0):
            raise ValueError(
                f"filling type {self.filling_type!r} with fraction {self.filling_fraction}: "
                "'none' goes with 0 and only with 0"
            )
        light = np.asarray(self.light_direction, dtype=np.float64)
        object.__setattr__(self, "light_direction", light / np.linalg.norm(light))
        head = np.array(self.head_pose, dtype=np.float64)
        if head.shape != (4, 4):
            raise ValueError(f"head_pose must be (4, 4), got {head.shape}")
        object.__setattr__(self, "head_pose", head)

    @property
    def n_frames(self) -> int:
        return len(self.poses)

    @property
    def static_objects(self) -> tuple[SceneObject, ...]:
        return tuple(o for o in self.objects if not o.attached)

    @property
    def attached_objects(self) -> tuple[SceneObject, ...]:
        return tuple(o for o in self.objects if o.attached)

    @property
    def filling_height(self) -> float:
        """Height of the filling's surface in the container frame, m (the floor when empty)."""
        return self.container.filling_height(self.filling_fraction)

    @property
    def filling_volume(self) -> float:
        """m^3."""
        return self.filling_fraction * self.container.capacity

    def container_mesh(self, frame: int, *, kind: Literal["solid", "outer", "cavity"] = "solid"):
        """Ground-truth container mesh in the world frame at ``frame``."""
        mesh = getattr(self.container, f"{kind}_mesh")()
        return _transform(mesh, self.poses[frame])

    def filling_mesh(self, frame: int) -> trimesh.Trimesh | None:
        """Exact ground-truth filling mesh in the world frame at ``frame`` (None when empty)."""
        mesh = self.container.filling_mesh(self.filling_fraction)
        return None if mesh is None else _transform(mesh, self.poses[frame])


# -- builders ----------------------------------------------------------------------------------


def _capsule(a: np.ndarray, b: np.ndarray, radius: float, *, count: int = 10) -> trimesh.Trimesh:
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    cap = trimesh.creation.capsule(height=max(length, 1e-6), radius=radius, count=[count, count])
    z = axis / length if length > 1e-9 else np.array([0, 0, 1.0])
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    # trimesh 5.2 centres the capsule on the origin (whatever its docstring says).
    T = pose_matrix(np.column_stack([x, y, z]), (a + b) / 2)
    cap.apply_transform(T)
    return cap


def _ellipsoid(center: np.ndarray, axes: np.ndarray, radii: np.ndarray, *, subdiv: int = 2):
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    m.vertices = m.vertices * np.asarray(radii)[None, :]
    m.apply_transform(pose_matrix(np.asarray(axes, float), center))
    return m


def _superellipsoid(center: np.ndarray, radii: np.ndarray, *, power: float = 0.6, subdiv: int = 3):
    """A boxy ellipsoid: unit-sphere coordinates raised to ``power`` (< 1 flattens the sides)."""
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    v = np.asarray(m.vertices)
    m.vertices = np.sign(v) * np.abs(v) ** power * np.asarray(radii)[None, :] + np.asarray(center)
    return m


def _elbow(shoulder: np.ndarray, wrist: np.ndarray, *, upper: float, fore: float, out: np.ndarray):
    """Elbow position of a two-link arm, bent down and towards ``out`` (unit vector)."""
    d_vec = wrist - shoulder
    d = float(np.linalg.norm(d_vec))
    if d >= upper + fore:  # out of reach: a straight arm (the links stretch)
        return shoulder + d_vec * upper / (upper + fore)
    u = d_vec / d
    a = (upper**2 - fore**2 + d**2) / (2 * d)
    h = np.sqrt(max(upper**2 - a**2, 0.0))
    bend = np.array([0, 0, -1.0]) + 0.6 * out
    bend -= u * np.dot(bend, u)
    bend /= max(np.linalg.norm(bend), 1e-9)
    return shoulder + a * u + h * bend


def _slab(lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    T = np.eye(4)
    T[:3, 3] = (lo + hi) / 2
    return trimesh.creation.box(extents=hi - lo, transform=T)


def _outer_radius_at(container: Container, z: float, theta: np.ndarray) -> np.ndarray:
    """Distance from the axis to the outer surface at height ``z`` towards angles ``theta``."""
    theta = np.asarray(theta, float)
    if isinstance(container, BoxContainer):
        hx, hy = container.width / 2, container.depth / 2
        c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
        with np.errstate(divide="ignore"):
            return np.minimum(np.where(c > 1e-9, hx / c, np.inf), np.where(s > 1e-9, hy / s, np.inf))
    prof = container.outer_profile()
    # Largest radius of the outer profile around z (the bowl, not the stem, for a grip there).
    r = float(np.interp(z, prof[:, 1], prof[:, 0]))
    return np.full(theta.shape, r)


def _hand(
    container: Container,
    rng: np.random.Generator,
    *,
    grip_angle: float,
    grip_height: float,
    skin: Surface,
) -> list[SceneObject]:
    """Palm, four fingers and a thumb around the container, in the container frame.

    The palm sits on the side ``grip_angle`` (radians about z); the fingers wrap round towards
    the front, the thumb the other way, so that the hand hides part of the container from
    cameras on either side.
    """
    gap = 0.0015
    r_f = float(rng.uniform(0.0075, 0.0095))
    palm_t = 0.028
    meshes = []
    r_palm = float(_outer_radius_at(container, grip_height, np.array([grip_angle]))[0])
    radial = np.array([np.cos(grip_angle), np.sin(grip_angle), 0.0])
    tangent = np.array([-np.sin(grip_angle), np.cos(grip_angle), 0.0])
    palm_c = radial * (r_palm + gap + palm_t / 2) + np.array([0, 0, grip_height])
    axes = np.column_stack([radial, tangent, [0, 0, 1.0]])
    meshes.append(_ellipsoid(palm_c, axes, np.array([palm_t / 2, 0.04, 0.05])))
    wrap = float(rng.uniform(1.4, 2.1))  # radians the fingers reach round
    for k, dz in enumerate((0.03, 0.01, -0.01, -0.029)):
        z = grip_height + dz
        span = wrap * (1.0 - 0.08 * abs(k - 1.5))
        th = grip_angle + np.linspace(0.35, span, 6)
        rr = _outer_radius_at(container, z, th) + gap + r_f
        pts = np.column_stack([rr * np.cos(th), rr * np.sin(th), np.full(th.shape, z)])
        # Knuckle: from the palm's edge to the first finger point.
        start = palm_c + tangent * 0.035 + np.array([0, 0, dz]) + radial * 0.004
        pts = np.vstack([start, pts])
        for a, b in zip(pts[:-1], pts[1:]):
            meshes.append(_capsule(a, b, r_f, count=8))
    th = grip_angle - np.linspace(0.35, 1.2, 4)
    zt = grip_height + 0.035
    rr = _outer_radius_at(container, zt, th) + gap + r_f * 1.15
    pts = np.column_stack([rr * np.cos(th), rr * np.sin(th), np.full(th.shape, zt)])
    pts = np.vstack([palm_c - tangent * 0.03 + np.array([0, 0, 0.01]), pts])
    for a, b in zip(pts[:-1], pts[1:]):
        meshes.append(_capsule(a, b, r_f * 1.15, count=8))
    hand = trimesh.util.concatenate(meshes)
    return [SceneObject("hand", hand, skin, role="hand")]


def _texture_colors(rng: np.random.Generator, n: int) -> tuple[Color, ...]:
    out = []
    for _ in range(n):
        out.append(tuple(float(c) for c in colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.3, 0.9),
                                                              rng.uniform(0.2, 0.9))))
    return tuple(out)  # type: ignore[return-value]


def _container_surface(container: Container, rng: np.random.Generator) -> Surface:
    if container.transparent:
        return Surface(container.color, 0.6, kind="glass")
    lum = float(np.dot(container.color, [0.3, 0.5, 0.2]))
    ir = float(np.clip(0.35 + 0.5 * lum + rng.uniform(-0.1, 0.1), 0.1, 0.95))
    if isinstance(container, BoxContainer):
        return Surface(container.color, ir, texture="blobs", texture_scale=float(rng.uniform(0.01, 0.03)),
                       texture_colors=_texture_colors(rng, 2))
    return Surface(container.color, ir)


def _trajectory(
    rng: np.random.Generator,
    start: np.ndarray,
    n_frames: int,
    *,
    motion: float,
    lift: float,
    yaw0: float,
    floor: float | None = None,
) -> np.ndarray:
    """Smooth small motion: a few random sinusoids in x, y, z and yaw, plus a lift; never below
    ``floor`` (the table top under a container picked up from it)."""
    s = np.linspace(0.0, 1.0, n_frames)
    poses = np.empty((n_frames, 4, 4))
    offs = np.zeros((n_frames, 4))
    for k in range(4):
        for harmonic in (1, 2):
            amp = rng.normal() / harmonic
            freq, phase = rng.uniform(0.3, 0.8), rng.uniform(0, 2 * np.pi)
            offs[:, k] += amp * np.sin(2 * np.pi * harmonic * s * freq + phase)
    offs -= offs[:1]
    scale = max(np.abs(offs[:, :3]).max(), 1e-9)
    offs[:, :3] *= motion / scale
    offs[:, 3] *= np.radians(5.0) / max(np.abs(offs[:, 3]).max(), 1e-9)
    for i in range(n_frames):
        t = start + offs[i, :3] + np.array([0, 0, lift * s[i]])
        if floor is not None:
            t[2] = max(t[2], floor)
        poses[i] = pose_matrix(_rot_z(yaw0 + offs[i, 3]), t)
    return poses


def random_scene(
    rng: np.random.Generator,
    *,
    container: Container | None = None,
    filling_type: FillingType = "none",
    filling_fraction: float = 0.0,
    n_frames: int = 10,
    held: bool | None = None,
    hand: bool = True,
    motion: float = 0.02,
) -> Scene:
    """A random CCM-like scene.

    Parameters
    ----------
    rng : numpy Generator
    container : RoundContainer or BoxContainer, optional
        Drawn with :func:`~recon.synthetic.containers.random_container` when omitted.
    filling_type : {"none", "pasta", "rice", "water"}
    filling_fraction : float
        Fraction of capacity by volume (CCM: 0, 0.5, 0.9).
    n_frames : int
    held : bool, optional
        Held in the air (True) or picked up from the table (False); random (70 % held) if None.
    hand : bool
        Add the hand and arm (False: a container floating in the air, for tests).
    motion : float
        Largest displacement of the container over the recording, m.

    Returns
    -------
    scene : Scene
    """
    if container is None:
        container = random_container(rng)
    if filling_type == "water" and isinstance(container, BoxContainer):
        raise ValueError("water in a cardboard box: CCM fills boxes with pasta or rice only")
    if held is None:
        held = bool(rng.random() < 0.7)
    u = rng.uniform

    # Person and room.
    # The container is held in front of the robot's camera (c3, at x ~ 0.3), by the right hand
    # of a person facing +y (their right is +x): the person stands a little to its left.
    cx = u(0.17, 0.37)
    px, py = cx - u(0.0, 0.2), u(-0.15, 0.02)
    shirt = Surface(_texture_colors(rng, 1)[0], float(u(0.3, 0.7)), texture="stripes",
                    texture_scale=float(u(0.015, 0.04)), texture_colors=_texture_colors(rng, 2))
    skin_c = colorsys.hsv_to_rgb(u(0.03, 0.09), u(0.3, 0.6), u(0.35, 0.85))
    skin_rgb: Color = (float(skin_c[0]), float(skin_c[1]), float(skin_c[2]))
    skin = Surface(skin_rgb, float(u(0.5, 0.75)), smooth=True)
    shirt_smooth = Surface(shirt.color, shirt.ir_albedo, texture="stripes",
                           texture_scale=shirt.texture_scale, texture_colors=shirt.texture_colors,
                           smooth=True)
    torso_top = u(0.55, 0.7)
    half_w = u(0.16, 0.2)
    hip = -0.3
    torso_c = np.array([px, py, (torso_top + hip) / 2])
    half_d = u(0.1, 0.13)
    torso = _superellipsoid(torso_c, np.array([half_w, half_d, (torso_top - hip) / 2]), power=0.55)
    trousers = Surface(_texture_colors(rng, 1)[0], float(u(0.1, 0.35)), smooth=True)
    legs = trimesh.util.concatenate([_capsule([px + sx * 0.085, py, hip + 0.05], [px + sx * 0.085, py, -0.7],
                                              0.075) for sx in (-1, 1)])
    head_c = np.array([px, py + 0.01, torso_top + u(0.14, 0.17)])
    head = _ellipsoid(head_c, np.eye(3), np.array([0.075, 0.09, 0.11]), subdiv=3)
    neck = _capsule(head_c - [0, 0, 0.12], head_c - [0, 0, 0.02], 0.05)
    objects: list[SceneObject] = [
        SceneObject("torso", torso, shirt_smooth),
        SceneObject("head", trimesh.util.concatenate([head, neck]), skin),
        SceneObject("legs", legs, trousers),
    ]
    grey = u(0.7, 0.85)
    wall = Surface((grey, grey, grey * u(0.95, 1.0)), float(u(0.6, 0.8)))  # plain paint
    floor = Surface((0.3, 0.28, 0.26), 0.15, texture="grain", texture_scale=0.01,
                    texture_colors=((0.22, 0.2, 0.19),))
    y_back = py - u(0.45, 0.75)
    x_lo, x_hi, y_hi, z_lo, z_hi = -u(0.8, 1.0), u(1.2, 1.4), 2.3, -0.76, u(1.6, 1.9)
    th = 0.05
    room = [
        _slab([x_lo, y_back - th, z_lo], [x_hi, y_back, z_hi]),
        _slab([x_lo, y_hi, z_lo], [x_hi, y_hi + th, z_hi]),
        _slab([x_lo - th, y_back, z_lo], [x_lo, y_hi, z_hi]),
        _slab([x_hi, y_back, z_lo], [x_hi + th, y_hi, z_hi]),
        _slab([x_lo, y_back, z_hi], [x_hi, y_hi, z_hi + th]),
    ]
    objects.append(SceneObject("walls", trimesh.util.concatenate(room), wall))
    objects.append(SceneObject("floor", _slab([x_lo, y_back, z_lo - th], [x_hi, y_hi, z_lo]), floor))
    table_lo = np.array([u(-0.35, -0.15), py + u(0.2, 0.28), -0.75])
    table_hi = np.array([u(0.6, 0.8), py + u(0.75, 0.95), 0.0])
    cloth = Surface((0.5, 0.75, 0.85), 0.65, texture="blobs", texture_scale=float(u(0.04, 0.1)),
                    texture_colors=_texture_colors(rng, 2))
    objects.append(SceneObject("table", _slab(table_lo, table_hi), cloth))

    # Container and filling.
    c_surface = _container_surface(container, rng)
    objects.append(SceneObject("container", container.solid_mesh(), c_surface, role="container"))
    if filling_fraction > 0:
        fmesh = container.filling_mesh(filling_fraction, inset=_FILLING_INSET)
        if fmesh is not None:
            objects.append(SceneObject("filling", fmesh, FILLING_SURFACES[filling_type], role="filling"))

    # Where the container is: in front of the person, above the table or on it.
    if held:
        start = np.array([cx, py + u(0.3, 0.42), u(0.04, 0.22)])
        lift = 0.0
    else:
        start = np.array([cx, max(py + u(0.32, 0.45), table_lo[1] + 0.08), 0.0])
        lift = float(u(0.0, 0.04))
    # The hand grips from the person's side (-y in the world), turned a little either way.
    grip_world = -np.pi / 2 + u(-0.6, 0.6)
    yaw0 = float(u(-np.pi, np.pi))
    poses = _trajectory(rng, start, n_frames, motion=motion if held else motion * 0.25, lift=lift,
                        yaw0=yaw0, floor=None if held else 0.0)

    if hand:
        H = container.height
        if isinstance(container, RoundContainer) and container.kind == "stemmed":
            grip_h = container.height - container.bowl_height * u(0.7, 0.85)
        else:
            grip_h = H * u(0.35, 0.55)
        grip_local = grip_world - yaw0
        objects += _hand(container, rng, grip_angle=grip_local, grip_height=grip_h, skin=skin)
        # Arm: wrist behind the palm, elbow beside the torso, shoulder on it. The forearm moves
        # with the hand (stored in the container frame); the upper arm stays, its elbow end
        # covered by a joint that hides the forearm's few millimetres of play.
        T0 = poses[0]
        radial_w = np.array([np.cos(grip_world), np.sin(grip_world), 0.0])
        r_out = float(_outer_radius_at(container, grip_h, np.array([grip_local]))[0])
        wrist = T0[:3, 3] + radial_w * (r_out + 0.05) + np.array([0, 0, grip_h - 0.045])
        side = 1.0 if wrist[0] >= px else -1.0
        shoulder = np.array([px + side * (half_w - 0.04), py, torso_top - 0.06])
        elbow = _elbow(shoulder, wrist, upper=u(0.27, 0.31), fore=u(0.24, 0.28),
                       out=np.array([side, -0.3, 0.0]) / np.hypot(1, 0.3))
        inv = np.linalg.inv(T0)
        to_local = lambda p: inv[:3, :3] @ p + inv[:3, 3]  # noqa: E731
        forearm = _capsule(to_local(wrist), to_local(elbow), 0.035)
        upper = trimesh.util.concatenate([_capsule(elbow, shoulder, 0.045),
                                          _ellipsoid(elbow, np.eye(3), np.full(3, 0.05))])
        objects.append(SceneObject("forearm", forearm, shirt_smooth, role="arm"))
        objects.append(SceneObject("upper arm", upper, shirt_smooth))
        # The other arm hangs by the side, still.
        s2 = np.array([px - side * (half_w - 0.04), py, torso_top - 0.06])
        e2 = s2 + np.array([-side * 0.05, 0.02, -0.29])
        w2 = e2 + np.array([-side * 0.02, 0.06, -0.25])
        objects.append(SceneObject("other arm", trimesh.util.concatenate(
            [_capsule(s2, e2, 0.045), _capsule(e2, w2, 0.035)]), shirt_smooth))
        objects.append(SceneObject("other hand", _ellipsoid(w2 + [0, 0.01, -0.07], np.eye(3),
                                                            np.array([0.02, 0.04, 0.07])), skin))

    # The worn camera (c4): strapped to the chest (as on the CCM recordings), looking at the
    # container's start position.
    eye = np.array([px + u(-0.03, 0.03), py + half_d + 0.04, torso_top - u(0.1, 0.16)])
    target = poses[0, :3, 3] + np.array([u(-0.05, 0.05), u(-0.05, 0.05), container.height / 2])
    R, t = look_at(eye, target)
    head_pose = np.linalg.inv(pose_matrix(R, t))

    light = np.array([u(-0.4, 0.4), u(0.1, 0.6), 1.0])
    return Scene(
        container=container,
        poses=poses,
        filling_type=filling_type,
        filling_fraction=float(filling_fraction),
        objects=tuple(objects),
        head_pose=head_pose,
        light_direction=light,
        ambient=float(u(0.3, 0.5)),
        held=held,
    )


# -- rigs --------------------------------------------------------------------------------------


def _device_view(name: str, intrinsics, ir1_to_world: np.ndarray) -> View:
    extr = {}
    for imager in intrinsics:
        off = np.asarray(D435_IMAGER_OFFSETS.get(imager, (0.0, 0.0, 0.0)))
        cam_to_world = ir1_to_world @ pose_matrix(np.eye(3), off)
        world_to_cam = np.linalg.inv(cam_to_world)
        extr[imager] = (world_to_cam[:3, :3], world_to_cam[:3, 3])
    return View(name=name, intrinsics=intrinsics, extrinsics=extr)


def worn_view(view: View, scene: Scene) -> View:
    """The worn view (CCM c4) with extrinsics synthesised from the scene's ``head_pose``.

    The imagers keep their intrinsics and sit at :data:`D435_IMAGER_OFFSETS` from ir1.
    """
    return _device_view(view.name, view.intrinsics, scene.head_pose)


def rig_for_scene(rig: Rig, scene: Scene) -> Rig:
    """The rig with every view that lacks extrinsics replaced by :func:`worn_view`."""
    return Rig({v.name: (v if v.has_extrinsics else worn_view(v, scene)) for v in rig})


def _random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = rng.uniform(-max_angle, max_angle)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def random_rig(
    rng: np.random.Generator, base: Rig, *, max_angle_deg: float = 3.0, max_shift: float = 0.05
) -> Rig:
    """A rig around ``base``: each posed device moved rigidly by a random small rotation about
    its ir1 centre and a shift (m); views without extrinsics are kept as they are."""
    views = {}
    for v in base:
        if not v.has_extrinsics:
            views[v.name] = v
            continue
        ref = v.camera("ir1") if "ir1" in v.intrinsics else v.camera(v.imagers[0])
        c = ref.center
        dR = _random_rotation(rng, np.radians(max_angle_deg))
        shift = rng.uniform(-max_shift, max_shift, size=3)
        extr = {}
        for imager in v.imagers:
            cam: Camera = v.camera(imager)
            C = dR @ (cam.center - c) + c + shift
            R = cam.R @ dR.T
            extr[imager] = (R, -R @ C)
        views[v.name] = View(name=v.name, intrinsics=v.intrinsics, extrinsics=extr)
    return Rig(views)


def rig_in_frame(rig: Rig, to_rig_world: np.ndarray) -> Rig:
    """The same cameras described in another world frame: ``to_rig_world`` (4, 4) maps that
    frame's points into the rig's world (``x_cam = R (T p) + t``). Views without extrinsics
    are kept."""
    T = np.asarray(to_rig_world, float)
    views = {}
    for v in rig:
        if not v.has_extrinsics:
            views[v.name] = v
            continue
        extr = {}
        for imager in v.imagers:
            cam = v.camera(imager)
            extr[imager] = (cam.R @ T[:3, :3], cam.R @ T[:3, 3] + cam.t)
        views[v.name] = View(name=v.name, intrinsics=v.intrinsics, extrinsics=extr)
    return Rig(views)


def random_board_frame(rng: np.random.Generator, *, height: tuple[float, float] = (0.04, 0.06),
                       tilt_deg: tuple[float, float] = (1.0, 2.2), shift: float = 0.02,
                       yaw_deg: float = 1.0, about: tuple[float, float] = (0.25, 0.25)) -> np.ndarray:
    """Board-from-table transform (4, 4): where a calibration's world frame (the board's) puts
    a scene built with its table top at z = 0.

    The real CCM calibrations put the table 3-6 cm above their z = 0 and tilted by ~2-3
    degrees (the board was not on the table top, or the extrinsics carry that error): here the
    table top, at the point ``about`` (x, y), lies ``height`` above the board's z = 0, tilted by
    ``tilt_deg`` about a random horizontal axis, shifted by up to ``shift`` in x and y and
    turned by up to ``yaw_deg`` about z.
    """
    a = float(rng.uniform(0, 2 * np.pi))
    axis = np.array([np.cos(a), np.sin(a), 0.0])
    tilt = np.radians(float(rng.uniform(*tilt_deg)))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(tilt) * Kx + (1 - np.cos(tilt)) * Kx @ Kx
    R = R @ _rot_z(np.radians(float(rng.uniform(-yaw_deg, yaw_deg))))
    c = np.array([about[0], about[1], 0.0])
    off = np.array([*rng.uniform(-shift, shift, 2), float(rng.uniform(*height))])
    return pose_matrix(R, c + off - R @ c)

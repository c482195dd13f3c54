"""Geometry from views: clouds, masks, primitives, fits, LoDE, capacity, meshes and export.

The forward model (parametric containers, scenes, rendering, sensor noise) is
:mod:`recon.synthetic`; importing :mod:`recon` does not load it."""

from .capacity import (
    DEFAULT_WALLS,
    ESTIMATORS,
    CapacityEstimate,
    CapacityObservation,
    FrameObservation,
    estimate_capacity,
)
from .fit_points import PointFit, fit_box_points, fit_revolution_points, fit_round_points
from .fit_silhouettes import SilhouetteFit, fit_silhouettes, revolution_profile
from .lode import LodeConfig, LodeResult, lode
from .primitives import Box, Cylinder, Frustum, Primitive, Revolution, pose_from_axis, render_silhouette
from .clouds import ContainerPoints, Plane, ViewCloud, ViewFrame, fit_table_plane, view_cloud
from .masks import MaskResult, segment_container

__all__ = [
    "ContainerPoints",
    "MaskResult",
    "Plane",
    "ViewCloud",
    "ViewFrame",
    "fit_table_plane",
    "segment_container",
    "view_cloud",
    "DEFAULT_WALLS",
    "ESTIMATORS",
    "Box",
    "CapacityEstimate",
    "CapacityObservation",
    "Cylinder",
    "FrameObservation",
    "Frustum",
    "LodeConfig",
    "LodeResult",
    "PointFit",
    "Primitive",
    "Revolution",
    "SilhouetteFit",
    "estimate_capacity",
    "fit_box_points",
    "fit_revolution_points",
    "fit_round_points",
    "fit_silhouettes",
    "lode",
    "pose_from_axis",
    "render_silhouette",
    "revolution_profile",
]
